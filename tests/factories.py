"""Shared test helpers (imported by tests, never from conftest): paths, the admin token, the CLI
as a user runs it, fresh databases, study configs and a participant that talks HTTP like the web page."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

#: A 3x3 grid whose wall makes the shortest path to goal 0 longer than the Manhattan distance.
WALLED = {
    "name": "walled",
    "rows": 3,
    "cols": 3,
    "start": [2, 0],
    "goals": [[0, 0], [2, 2]],
    "walls": [[1, 0]],
}


def run_cli(
    *args: str, check: bool = True, env: dict[str, str] | None = None, timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    """Run the ``legibility`` command the way a user does: a separate process."""
    proc = subprocess.run(
        [sys.executable, "-m", "cli.main", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"legibility {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


ADMIN_TOKEN = "test-admin-token-0123456789"
POSTGRES_URL = os.environ.get("LEGIBILITY_TEST_POSTGRES_URL")


def fresh_postgres_database() -> tuple[str, Callable[[], None]]:
    """A new, empty database on the configured PostgreSQL server, and the function that drops it."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    assert POSTGRES_URL
    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(POSTGRES_URL).set(database=name).render_as_string(hide_password=False), drop


ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


#: A 5x6 grid with three goals, an uneven prior and walls across the straight lines (learner tests).
WALLED_GRID: dict[str, Any] = {
    "name": "walled",
    "rows": 5,
    "cols": 6,
    "start": [4, 0],
    "goals": [[0, 5], [0, 0], [2, 3]],
    "walls": [[2, 1], [2, 2], [3, 4]],
    "prior": [1, 2, 1],
}


_ids = itertools.count()


def learning_config(slug: str = "study", **overrides: Any) -> dict[str, Any]:
    config: dict[str, Any] = {
        "kind": "learning",
        "slug": slug,
        "environment": "env1",
        "episodes": 2,
        "seed": 1,
        "conditions": [{"observer": "human", "runs": 2}, {"observer": "Q-OBS-P", "runs": 2}],
        "human_feedback": {"judged_episodes": [0]},
        "tasks_per_participant": 4,
    }
    config.update(overrides)
    return config


def create(client: Any, config: dict[str, Any]) -> dict[str, Any]:
    response = client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert response.status_code == 201, response.text
    created: dict[str, Any] = response.json()
    return created


class Participant:
    def __init__(self, client: Any, slug: str, pid: str | None = None, session_id: str | None = None) -> None:
        self.client = client
        self.pid = pid or f"pid-{next(_ids)}"
        body = {"consent": True, "PROLIFIC_PID": self.pid}
        if session_id:
            body["SESSION_ID"] = session_id
        response = client.post(f"/api/v1/studies/{slug}/participants", json=body)
        assert response.status_code == 200, response.text
        self.joined = response.json()
        self.headers = {"Authorization": f"Bearer {self.joined['token']}"}

    def task(self) -> dict[str, Any]:
        response = self.client.get("/api/v1/participant/task", headers=self.headers)
        assert response.status_code == 200, response.text
        task: dict[str, Any] = response.json()
        return task

    def answer(
        self, task: dict[str, Any], goal: int = 0, response_id: str | None = None, **extra: Any
    ) -> Any:
        body = {
            "response_id": response_id or uuid.uuid4().hex,
            "task_id": task["task"]["id"],
            "goal": goal,
            **extra,
        }
        return self.client.post("/api/v1/participant/responses", json=body, headers=self.headers)

    def answer_target(self, task: dict[str, Any]) -> Any:
        """Name the right goal (tests know it; participants do not)."""
        return self.answer(task, goal=self.shown_index_of(task, [2, 7]))

    @staticmethod
    def shown_index_of(task: dict[str, Any], cell: list[int]) -> int:
        index: int = next(g["index"] for g in task["task"]["goals"] if g["cell"] == cell)
        return index


def preview_ids(http: Any, slug: str) -> dict[str, str]:
    """The URL parameters of a fresh preview link of ``slug`` (what the page sends when it joins),
    asked of ``http`` (an httpx client on the server's base URL)."""
    from urllib.parse import parse_qs, urlsplit

    got = http.post(f"/api/v1/admin/studies/{slug}/preview", headers=ADMIN)
    assert got.status_code == 200, got.text
    return {k: v[0] for k, v in parse_qs(urlsplit(got.json()["url"]).query).items()}
