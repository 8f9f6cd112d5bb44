"""Small helpers for the API tests: a participant that talks HTTP like the web page."""

from __future__ import annotations

import itertools
import uuid
from typing import Any

from tests.conftest import ADMIN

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


def create(client, config: dict[str, Any]) -> dict[str, Any]:
    response = client.post("/api/v1/admin/studies", json=config, headers=ADMIN)
    assert response.status_code == 201, response.text
    return response.json()


class Participant:
    def __init__(self, client, slug: str, pid: str | None = None, session_id: str | None = None) -> None:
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
        return response.json()

    def answer(self, task: dict[str, Any], goal: int = 0, response_id: str | None = None, **extra: Any):
        body = {
            "response_id": response_id or uuid.uuid4().hex,
            "task_id": task["task"]["id"],
            "goal": goal,
            **extra,
        }
        return self.client.post("/api/v1/participant/responses", json=body, headers=self.headers)

    def answer_target(self, task: dict[str, Any]):
        """Name the right goal (tests know it; participants do not)."""
        return self.answer(task, goal=self.shown_index_of(task, [2, 7]))

    @staticmethod
    def shown_index_of(task: dict[str, Any], cell: list[int]) -> int:
        return next(g["index"] for g in task["task"]["goals"] if g["cell"] == cell)
