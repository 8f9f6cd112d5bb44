"""The server's commands through subprocesses: simulate --db, export, serve --demo twice."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import httpx
from sqlalchemy import func, select

from server.db import Database
from server.models import Run, Study
from tests.factories import ADMIN_TOKEN, ROOT, run_cli
from tests.servers import free_port


def test_simulate_stores_runs_in_the_study_schema(tmp_path):
    url = f"sqlite:///{tmp_path / 'sim.sqlite'}"
    out = json.loads(
        run_cli("simulate", "--env", "env1", "env5", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "6",
                "--episodes", "30", "--db", url, "--db-prefix", "paper", "--json").stdout
    )  # fmt: skip
    assert out["studies"] == ["paper-env1", "paper-env5"]
    db = Database(url)
    with db.transaction() as session:
        studies = session.scalars(select(Study).order_by(Study.id)).all()
        assert [(s.slug, s.kind) for s in studies] == [
            ("paper-env1", "simulation"),
            ("paper-env5", "simulation"),
        ]
        assert session.scalar(select(func.count()).select_from(Run)) == 2 * 2 * 6
        runs = session.scalars(select(Run).where(Run.study_id == studies[0].id)).all()
    db.dispose()
    by_result = {(r["env"], r["algorithm"]): r for r in out["results"]}
    reached = [r for r in runs if r.final_reached]
    assert len(reached) == sum(by_result[("env1", a)]["successes"] for a in ("Q-L", "Q-OBS-P"))
    assert all(r.final_trajectory[0] == [8, 4] and r.final_trajectory[-1] == [2, 7] for r in reached)
    exported = tmp_path / "export"
    run_cli("export", "--db", url, "--study", "paper-env1", "--out", str(exported))
    with open(exported / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {r["condition"] for r in rows} == {"Q-L", "Q-OBS-P"}
    refused = run_cli("export", "--db", url, "--study", "nope", "--out", str(exported), check=False)
    assert refused.returncode == 2 and "nope" in refused.stderr


def test_export_writes_every_table_and_payments_separately(tmp_path):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    from server.migrate import upgrade
    from server.studies.demo import ensure_demo_studies

    upgrade(url)
    db = Database(url)
    ensure_demo_studies(db)
    db.dispose()
    out = tmp_path / "out"
    files = json.loads(run_cli("export", "--db", url, "--study", "demo-learning", "--out", str(out), "--payments",
                               "--format", "parquet").stdout)["files"]  # fmt: skip
    names = sorted(os.path.basename(f) for f in files)
    assert "payments.parquet" in names and "responses.parquet" in names and "feedback.parquet" in names
    import pandas as pd

    assert list(pd.read_parquet(out / "payments.parquet").columns)[:2] == ["participant", "external_id"]


def _serve_once(url: str, home) -> str:
    port = free_port()
    env = {**os.environ, "LEGIBILITY_ADMIN_TOKEN": ADMIN_TOKEN}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--db", url, "--port", str(port), "--demo"],
        cwd=home, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        for _ in range(300):
            try:
                studies = httpx.get(f"http://127.0.0.1:{port}/api/v1/admin/studies",
                                    headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).json()  # fmt: skip
                break
            except httpx.TransportError:
                time.sleep(0.1)
        page = httpx.get(f"http://127.0.0.1:{port}/s/demo-learning")
        assert page.status_code == 200 and "script-src 'self'" in page.headers["content-security-policy"]
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    assert "/s/demo-learning?PROLIFIC_PID=" in out and "Admin token:" in out
    return studies


def test_serve_demo_twice_keeps_the_data_and_does_not_duplicate(tmp_path):
    url = f"sqlite:///{tmp_path / 'data' / 'legibility.sqlite'}"
    first = _serve_once(url, ROOT)
    second = _serve_once(url, ROOT)
    assert [s["slug"] for s in first] == [s["slug"] for s in second] == ["demo-learning", "demo-judgement", "demo-plane"]
    assert [s["created_at"] for s in first] == [s["created_at"] for s in second]
