"""The durability study of tests/e2e/test_e2e.py on PostgreSQL with four uvicorn workers
(issue 13 review: the participant loop's group commit on the event loop of each worker):
SIGKILL mid-study, restart, and every acknowledged answer is stored exactly once and every
run replays to its stored state."""

from __future__ import annotations

import json
import os
import time

import httpx
import pytest
from sqlalchemy import func, select

from server.db import Database
from server.models import Response
from tests.e2e.test_e2e import STUDY, check_database, start_bots
from tests.factories import ADMIN, POSTGRES_URL, fresh_postgres_database
from tests.servers import Server, free_port, wait_for_runs


@pytest.fixture
def postgres_url():
    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail("CI must run this on PostgreSQL: set LEGIBILITY_TEST_POSTGRES_URL")
        pytest.skip("no PostgreSQL configured (LEGIBILITY_TEST_POSTGRES_URL)")
    url, drop = fresh_postgres_database()
    yield url
    drop()


def test_sigkill_of_four_postgres_workers_mid_study_loses_nothing(postgres_url, tmp_path):
    srv = Server(postgres_url, free_port(), workers=4)
    srv.start()
    try:
        created = httpx.post(f"{srv.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN, timeout=30)
        assert created.status_code == 201, created.text
        record = tmp_path / "bots.json"
        bots = start_bots(srv.base, record, participants=6)
        db = Database(postgres_url)
        deadline, at_kill = time.monotonic() + 60, 0
        while time.monotonic() < deadline and at_kill < 40:  # let the study get going
            with db.read() as session:
                at_kill = session.scalar(select(func.count()).select_from(Response)) or 0
            time.sleep(0.05)
        db.dispose()
        srv.kill()
        time.sleep(1.0)
        srv.start()  # same database, same port: the bots retry and carry on
        out, err = bots.communicate(timeout=300)
        assert bots.returncode == 0, out[-2000:] + err[-2000:]
        wait_for_runs(srv, "e2e")
        result = json.loads(record.read_text())
        assert result["answered"] > at_kill
        check_database(srv.url, [rid for bot in result["bots"] for rid in bot["acknowledged"]])
    finally:
        srv.stop()
