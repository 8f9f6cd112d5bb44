"""What a lab's monitoring sees of a real `legibility serve`: GET /api/v1/ready for the load
balancer, GET /metrics for Prometheus (summed over every worker process)."""

from __future__ import annotations

import re
import signal
import uuid
from pathlib import Path

import httpx
from sqlalchemy import create_engine, text

from server.migrate import downgrade, head_revision, upgrade
from tests.e2e.test_storage_full import monotone_paths
from tests.factories import ADMIN, POSTGRES_URL
from tests.servers import Server, free_port, postgres_server, sql

STUDY = {
    "kind": "judgement", "slug": "watched", "environment": "env1", "tasks_per_participant": 6,
    "prefix_fractions": [0.5], "trajectories": [{"path": path} for path in monotone_paths(6)],
}  # fmt: skip


def metric(body: str, name: str, **labels: str) -> float:
    """The value of one series of a scrape (0 if absent)."""
    wanted = ",".join(f'{key}="{value}"' for key, value in sorted(labels.items()))
    for line in body.splitlines():
        match = re.fullmatch(r"([a-z_]+)(?:\{(.*)\})? (\S+)", line)
        if match and match[1] == name and ",".join(sorted((match[2] or "").split(","))).strip(",") == wanted:
            return float(match[3])
    return 0.0


def scrape(base: str) -> str:
    response = httpx.get(f"{base}/metrics", headers=ADMIN, timeout=10)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain")
    return response.text


def answer_all(base: str, pid: str) -> list[str]:
    """Join, answer every task (each on a new connection, so both workers serve them), resend
    the last answer once; the acknowledged response ids."""
    joined = httpx.post(f"{base}/api/v1/studies/watched/participants", json={"consent": True, "PROLIFIC_PID": pid})
    assert joined.status_code == 200, joined.text
    headers = {"Authorization": f"Bearer {joined.json()['token']}"}
    stored, body = [], None
    while (task := httpx.get(f"{base}/api/v1/participant/task", headers=headers).json())["status"] == "task":
        body = {"response_id": uuid.uuid4().hex, "task_id": task["task"]["id"], "goal": 0}
        answered = httpx.post(f"{base}/api/v1/participant/responses", json=body, headers=headers)
        assert answered.status_code == 200 and not answered.json()["duplicate"], answered.text
        stored.append(body["response_id"])
    again = httpx.post(f"{base}/api/v1/participant/responses", json=body, headers=headers)
    assert again.json()["duplicate"] is True, again.text
    return stored


def test_metrics_of_two_workers_sum_and_count_every_stored_answer_once(tmp_path: Path, monkeypatch):
    files = tmp_path / "metrics"
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(files))
    files.mkdir()
    (files / "counter_1.db").write_bytes(b"left by an earlier server")  # emptied at start
    server = Server(f"sqlite:///{tmp_path / 'study.sqlite'}", free_port(), workers=2)
    server.start()
    try:
        refused = httpx.get(f"{server.base}/metrics", headers={"Authorization": "Bearer wrong"})
        assert refused.status_code == 401 and refused.json()["error"] == "unauthorized"
        assert httpx.post(f"{server.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN).status_code == 201
        stored = [rid for i in range(3) for rid in answer_all(server.base, f"p{i}")]
        assert len(stored) == 18
        scrapes = [scrape(server.base) for _ in range(6)]  # answered by either worker
        pids = {name.stem.rsplit("_", 1)[1] for name in files.glob("histogram_*.db")}
    finally:
        server.stop()
    assert len(pids) == 2, f"both workers served requests: {sorted(pids)}"
    for body in scrapes:  # whichever worker answers, the scrape is the sum of both
        assert metric(body, "legibility_answers_total") == len(stored)
        responses = {"route": "/api/v1/participant/responses", "method": "POST", "status": "2xx"}
        assert metric(body, "legibility_request_duration_seconds_count", **responses) == len(stored) + 3
        tasks = {"route": "/api/v1/participant/task", "method": "GET", "status": "2xx"}
        assert metric(body, "legibility_request_duration_seconds_count", **tasks) == len(stored) + 3
        assert metric(body, "legibility_participants_active") == 0  # all done
        assert metric(body, "legibility_snippets_open") == 6  # judgement snippets stay open
        assert metric(body, "legibility_database_errors_total", kind="storage", source="request") == 0
    studies = {"route": "/api/v1/admin/studies", "method": "POST", "status": "2xx"}
    assert metric(scrapes[-1], "legibility_request_duration_seconds_count", **studies) == 1
    # raw paths never become label values: a stray path is "unmatched"
    assert 'route="/api/v1/studies/{slug}/participants"' in scrapes[-1]
    assert "p0" not in scrapes[-1] and "/s/" not in scrapes[-1]


def test_a_server_stopped_by_sigterm_removes_its_metrics_folder_and_ends_by_the_signal(tmp_path: Path):
    """uvicorn raises the SIGTERM it shut down on again, whose default action used to end the
    process before the folder of its metric files was removed: one left in /tmp a stop."""
    temporary = tmp_path / "tmp"
    temporary.mkdir()
    server = Server(f"sqlite:///{tmp_path / 'study.sqlite'}", free_port(), env={"TMPDIR": str(temporary)})
    server.start()
    try:
        assert httpx.get(f"{server.base}/api/v1/participant/task").status_code == 401  # a request's metrics
        assert [folder.name[:19] for folder in temporary.iterdir()] == ["legibility-metrics-"]
        assert any(next(temporary.iterdir()).glob("*.db"))
    finally:
        server.stop()
    assert server.proc is not None and server.proc.returncode == -signal.SIGTERM
    assert list(temporary.iterdir()) == []


def test_ready_follows_the_databases_revision(tmp_path: Path):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    server = Server(url, free_port())
    server.start()
    try:
        ready = httpx.get(f"{server.base}/api/v1/ready")
        assert (ready.status_code, ready.json()) == (200, {"status": "ready"})
        downgrade(url, "-1")  # another release's schema under a running server
        behind = httpx.get(f"{server.base}/api/v1/ready")
        assert behind.status_code == 503, behind.text
        assert behind.json()["error"] == "not_ready"
        assert f"head is {head_revision()}" in behind.json()["message"]
        assert httpx.get(f"{server.base}/api/v1/health").status_code == 200  # alive all the same
        upgrade(url)
        assert httpx.get(f"{server.base}/api/v1/ready").status_code == 200
    finally:
        server.stop()


def test_an_unreachable_postgresql_is_not_ready_and_answers_503_storage_unavailable():
    with postgres_server(workers=1, suite="the readiness test") as server:
        assert httpx.post(f"{server.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN).status_code == 201
        joined = httpx.post(f"{server.base}/api/v1/studies/watched/participants", json={"consent": True, "PROLIFIC_PID": "p"})
        headers = {"Authorization": f"Bearer {joined.json()['token']}"}
        assert httpx.get(f"{server.base}/api/v1/participant/task", headers=headers).status_code == 200
        name = server.engine.url.database  # type: ignore[attr-defined]
        server.engine.dispose()  # type: ignore[attr-defined]
        assert POSTGRES_URL
        maintenance = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")

        def allow_connections(allowed: bool) -> None:
            with maintenance.connect() as conn:
                conn.execute(text(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS {str(allowed).lower()}'))
                if not allowed:  # and the server's are cut: it cannot reach its database at all
                    conn.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = :name"),
                                 {"name": name})  # fmt: skip

        allow_connections(False)
        try:
            ready = httpx.get(f"{server.base}/api/v1/ready", timeout=30)
            assert ready.status_code == 503 and ready.json()["error"] == "not_ready", ready.text
            assert ready.json()["message"].startswith("database unreachable"), ready.text
            for _ in range(3):  # the participant routes and the others alike
                task = httpx.get(f"{server.base}/api/v1/participant/task", headers=headers, timeout=30)
                join = httpx.post(f"{server.base}/api/v1/studies/watched/participants",
                                  json={"consent": True, "PROLIFIC_PID": "q"}, timeout=30)  # fmt: skip
                for refused in (task, join):
                    assert refused.status_code == 503, refused.text
                    assert refused.json()["error"] == "storage_unavailable", refused.text
                    assert "retry-after" in refused.headers
        finally:
            allow_connections(True)
            maintenance.dispose()
        assert httpx.get(f"{server.base}/api/v1/ready", timeout=30).status_code == 200
        assert httpx.get(f"{server.base}/api/v1/participant/task", headers=headers, timeout=30).status_code == 200
        assert sql(server, "SELECT count(*) FROM participants")[0][0] == 1
