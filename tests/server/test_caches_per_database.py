"""Per-process caches of the participant hot path (issue 13's independent review): a process may open several
databases (the test suite does; server.studies.configs_schema.cached_config keys its cache by slug and
creation time for this reason), whose studies share ids and slugs."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from server.app import create_app
from server.migrate import upgrade
from server.settings import Settings
from tests.factories import ADMIN_TOKEN, Participant, create

PATHS = [
    [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]],
    [[8, 4], [8, 3], [8, 2], [7, 2], [6, 2], [5, 2], [4, 2], [3, 2], [2, 2], [2, 1]],
    [[8, 4], [7, 4], [7, 5], [6, 5], [5, 5], [4, 5], [3, 5], [2, 5], [2, 6], [2, 7]],
]


def first_task_total(tmp_path: Path, name: str, trajectories: int) -> int:
    url = f"sqlite:///{tmp_path / name}"
    upgrade(url)
    settings = Settings(database_url=url, admin_token=ADMIN_TOKEN, background_worker=False)
    with TestClient(create_app(settings)) as client:
        create(client, {"kind": "judgement", "slug": "judged", "environment": "env1", "tasks_per_participant": 6,
                        "trajectories": [{"path": p} for p in PATHS[:trajectories]]})  # fmt: skip
        task = Participant(client, "judged").task()
        assert task["status"] == "task", task
        total: int = task["progress"]["total"]
        return total


def test_a_judgement_studys_task_total_is_its_own_databases(tmp_path):
    """Study 1 "judged" of one database has one trajectory, study 1 "judged" of another three:
    a person judges one prefix of each, so the totals are 1 and 3 (the count is cached per
    study id, slug and creation time)."""
    assert first_task_total(tmp_path, "one.sqlite", 1) == 1
    assert first_task_total(tmp_path, "three.sqlite", 3) == 3
