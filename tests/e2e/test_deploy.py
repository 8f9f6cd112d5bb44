"""Served as a lab deploys it (docs/deployment.md): `legibility serve --workers 2` behind
Debian's Caddy with TLS, a participant's whole visit over https, and what the logs say about
it: the participant's address through the trusted proxy only, and no token or password."""

from __future__ import annotations

import json
import os
import shutil
import signal
import ssl
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.factories import ADMIN, ADMIN_TOKEN, POSTGRES_URL, ROOT, learning_config
from tests.servers import free_port

#: A client address other than the proxy's: loopback, so no network is needed, and not 127.0.0.1.
PARTICIPANT_IP = "127.0.0.5"
SPOOFED_IP = "203.0.113.66"


def _env(**extra: str) -> dict[str, str]:
    """The environment of a server the test configures alone (no LEGIBILITY_ from outside)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LEGIBILITY_")}
    return env | {"LEGIBILITY_WORKER_INTERVAL": "0.05", **extra}


class Served:
    """`legibility serve` in its own session, its stdout and stderr in files the test reads."""

    def __init__(self, tmp: Path, *args: str, env: dict[str, str]) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.out, self.err = tmp / f"serve-{self.port}.out", tmp / f"serve-{self.port}.err"
        with self.out.open("w") as out, self.err.open("w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "cli.main", "serve", "--port", str(self.port), *args],
                cwd=ROOT, env=env, stdout=out, stderr=err, start_new_session=True,
            )  # fmt: skip
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/api/v1/health", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.2)
            if self.proc.poll() is not None:
                raise AssertionError(f"the server exited: {self.err.read_text()}")
        self.stop()
        raise AssertionError(f"the server did not come up: {self.err.read_text()}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def output(self) -> str:
        return self.out.read_text() + self.err.read_text()

    def requests(self) -> list[dict[str, Any]]:
        """The request log's lines (``--log-format json``)."""
        lines = [json.loads(line) for line in self.err.read_text().splitlines() if line.startswith("{")]
        return [line for line in lines if line["logger"] == "legibility.requests"]


def _caddy() -> str:
    found = shutil.which("caddy")
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("CI must run the deployment test: apt-get install caddy")
        pytest.skip("Debian's caddy is not installed (apt-get install caddy)")
    return found


CADDYFILE = """\
{{
\tadmin off
\tauto_https disable_redirects
\tskip_install_trust
\thttp_port {http_port}
\thttps_port {https_port}
}}

# deploy/Caddyfile's site, on localhost with Caddy's own CA instead of Let's Encrypt
localhost:{https_port} {{
\ttls internal
\treverse_proxy 127.0.0.1:{upstream}
}}
"""


@pytest.fixture
def caddy(tmp_path: Path) -> Iterator[Any]:
    """A started Caddy in front of the port it is given, all its state under tmp_path."""
    binary = _caddy()
    started: list[subprocess.Popen[bytes]] = []

    def start(upstream: int) -> tuple[str, ssl.SSLContext]:
        https_port = free_port()
        home = tmp_path / "caddy"
        config = home / "Caddyfile"
        home.mkdir()
        config.write_text(CADDYFILE.format(http_port=free_port(), https_port=https_port, upstream=upstream))
        env = {**os.environ, "HOME": str(home), "XDG_DATA_HOME": str(home / "data"),
               "XDG_CONFIG_HOME": str(home / "config")}  # fmt: skip
        with (home / "caddy.log").open("w") as log:
            proc = subprocess.Popen(
                [binary, "run", "--config", str(config), "--adapter", "caddyfile"],
                env=env, cwd=home, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
        started.append(proc)
        root = home / "data" / "caddy" / "pki" / "authorities" / "local" / "root.crt"
        base = f"https://localhost:{https_port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert proc.poll() is None, (home / "caddy.log").read_text()
            if root.exists():
                try:
                    context = ssl.create_default_context(cafile=str(root))
                    if httpx.get(f"{base}/api/v1/health", verify=context, timeout=2).status_code == 200:
                        return base, context
                except (httpx.TransportError, ssl.SSLError):
                    pass
            time.sleep(0.2)
        raise AssertionError(f"caddy did not come up: {(home / 'caddy.log').read_text()}")

    yield start
    for proc in started:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)


def _participant_visit(client: httpx.Client, slug: str) -> tuple[str, int]:
    """Join, and answer every task until the study says done: the token and the answers sent."""
    joined = client.post(f"/api/v1/studies/{slug}/participants", json={"consent": True, "PROLIFIC_PID": "p-deploy"})
    assert joined.status_code == 200, joined.text
    token = joined.json()["token"]
    headers = {"Authorization": f"Bearer {token}"}
    answered = 0
    for _ in range(200):
        state = client.get("/api/v1/participant/task", headers=headers).json()
        if state["status"] == "done":
            return token, answered
        if state["status"] == "wait":
            time.sleep(0.1)
            continue
        if state["status"] == "questionnaire":
            answers = {q["id"]: (q.get("options") or ["4"])[0] if q["kind"] != "text" else "ok" for q in state["questions"]}
            assert client.post("/api/v1/participant/questionnaire", json={"answers": answers},
                               headers=headers).status_code == 200  # fmt: skip
            continue
        task = state["task"]
        body = {"response_id": uuid.uuid4().hex, "task_id": task["id"], "goal": task["goals"][0]["index"]}
        sent = client.post("/api/v1/participant/responses", json=body, headers=headers)
        assert sent.status_code == 200, sent.text
        answered += 1
    raise AssertionError("the participant never finished")


def test_a_participant_over_https_through_caddy_and_what_the_log_says(tmp_path, caddy):
    url = f"sqlite:///{tmp_path / 'data' / 'legibility.sqlite'}"
    env = _env(LEGIBILITY_ADMIN_TOKEN=ADMIN_TOKEN, LEGIBILITY_TRUSTED_PROXIES="127.0.0.1")
    app = Served(tmp_path, "--db", url, "--workers", "2", "--log-level", "info", "--log-format", "json", env=env)
    try:
        base, tls = caddy(app.port)
        created = httpx.post(f"{base}/api/v1/admin/studies", json=learning_config("deploy"), headers=ADMIN,
                             verify=tls, timeout=30)  # fmt: skip
        assert created.status_code == 201, created.text
        participant = httpx.HTTPTransport(verify=tls, local_address=PARTICIPANT_IP)
        with httpx.Client(base_url=base, transport=participant, timeout=30) as client:
            token, answered = _participant_visit(client, "deploy")
            # a client's own X-Forwarded-For: Caddy 2.6 replaces it by the connection's address
            spoofed = client.get("/api/v1/health?via=caddy", headers={"X-Forwarded-For": SPOOFED_IP})
            assert spoofed.status_code == 200
            # the app sees https behind the proxy: its redirect keeps the scheme and the host
            moved = client.get("/api/v1/admin/studies/", headers=ADMIN)
            assert moved.status_code == 307 and moved.headers["location"] == f"{base}/api/v1/admin/studies"
        # straight to uvicorn from an address that is not the proxy's: the header is ignored
        direct = httpx.HTTPTransport(local_address=PARTICIPANT_IP)
        with httpx.Client(base_url=app.base, transport=direct, timeout=30) as client:
            assert client.get("/api/v1/health?via=direct", headers={"X-Forwarded-For": SPOOFED_IP}).status_code == 200
        stored = create_engine(url)
        with stored.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM responses")).scalar() == answered >= 4
        stored.dispose()
    finally:
        app.stop()
    requests = app.requests()
    participant_lines = [r for r in requests if r["path"].startswith(("/api/v1/participant", "/api/v1/studies/"))]
    assert {r["path"] for r in participant_lines} >= {
        "/api/v1/studies/{slug}/participants", "/api/v1/participant/task", "/api/v1/participant/responses",
    }  # fmt: skip
    assert {r["client"] for r in participant_lines} == {PARTICIPANT_IP}, participant_lines
    assert all(r["status"] == 200 and r["method"] in ("GET", "POST") and r["duration_ms"] >= 0 for r in participant_lines)
    healths = [r["client"] for r in requests if r["path"] == "/api/v1/health"]
    assert healths.count(SPOOFED_IP) == 0 and healths.count(PARTICIPANT_IP) == 2, requests
    logged = app.output()
    assert "via=" not in logged, "the request log wrote a query string"
    for secret in (ADMIN_TOKEN, token):
        assert secret not in logged


def test_without_trusted_proxies_nobody_is_believed_not_even_loopback(tmp_path):
    """uvicorn on its own believes 127.0.0.1's X-Forwarded-For; `legibility serve` believes no one
    unless told, and its default request log is readable text."""
    url = f"sqlite:///{tmp_path / 'legibility.sqlite'}"
    app = Served(tmp_path, "--db", url, "--log-level", "info", env=_env(LEGIBILITY_ADMIN_TOKEN=ADMIN_TOKEN))
    try:
        headers = {"X-Forwarded-For": SPOOFED_IP, "X-Forwarded-Proto": "https"}
        assert httpx.get(f"{app.base}/api/v1/health", headers=headers).status_code == 200
        moved = httpx.get(f"{app.base}/api/v1/admin/studies/", headers={**headers, **ADMIN})
        assert moved.headers["location"].startswith("http://")
    finally:
        app.stop()
    lines = [line for line in app.err.read_text().splitlines() if "/api/v1/health" in line]
    assert any("127.0.0.1 GET /api/v1/health 200 " in line for line in lines), lines
    assert SPOOFED_IP not in app.output()


def test_the_admin_token_is_printed_once_when_generated_and_kept_0600(tmp_path):
    url = f"sqlite:///{tmp_path / 'data' / 'legibility.sqlite'}"
    token_file = tmp_path / "data" / "admin_token"
    first = Served(tmp_path, "--db", url, env=_env())
    first.stop()
    token = token_file.read_text().strip()
    assert len(token) >= 24 and f"Admin token: {token}" in first.output()
    assert token_file.stat().st_mode & 0o777 == 0o600
    second = Served(tmp_path, "--db", url, env=_env())
    second.stop()
    assert token not in second.output() and f"Admin token: in {token_file}" in second.output()
    # and the workers read it: the dashboard's API answers the kept token
    third = Served(tmp_path, "--db", url, env=_env())
    try:
        answer = httpx.get(f"{third.base}/api/v1/admin/studies", headers={"Authorization": f"Bearer {token}"})
        assert answer.status_code == 200
    finally:
        third.stop()


def test_a_migration_error_hides_the_database_password(tmp_path):
    password = "S3cretPass-" + uuid.uuid4().hex[:6]
    port = free_port()  # nobody listens there
    proc = subprocess.run(
        [sys.executable, "-m", "cli.main", "serve", "--db", f"postgresql+psycopg://study:{password}@127.0.0.1:{port}/x",
         "--port", str(free_port())],
        cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert f"cannot migrate postgresql+psycopg://study:***@127.0.0.1:{port}/x" in proc.stderr, proc.stderr
    assert password not in proc.stdout + proc.stderr


def test_postgres_with_a_password_never_prints_it(tmp_path):
    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail("CI must run the deployment test on PostgreSQL: set LEGIBILITY_TEST_POSTGRES_URL")
        pytest.skip("no PostgreSQL configured (LEGIBILITY_TEST_POSTGRES_URL)")
    from sqlalchemy.engine import make_url

    name, password = f"t_{uuid.uuid4().hex[:12]}", "Pw-" + uuid.uuid4().hex
    admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE ROLE \"{name}\" LOGIN PASSWORD '{password}'"))
        conn.execute(text(f'CREATE DATABASE "{name}" OWNER "{name}"'))
    url = make_url(POSTGRES_URL).set(username=name, password=password, database=name)
    app = None
    try:
        env = _env(LEGIBILITY_DATABASE_URL=url.render_as_string(hide_password=False), LEGIBILITY_ADMIN_TOKEN=ADMIN_TOKEN)
        app = Served(tmp_path, "--workers", "2", "--log-level", "debug", "--log-format", "json", env=env)
        assert httpx.get(f"{app.base}/api/v1/admin/studies", headers=ADMIN).status_code == 200
    finally:
        if app:
            app.stop()
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            conn.execute(text(f'DROP ROLE IF EXISTS "{name}"'))
        admin.dispose()
    assert app is not None
    assert f"Database:    {url.render_as_string(hide_password=True)}" in app.output()
    assert password not in app.output() and ADMIN_TOKEN not in app.output()


def test_the_shipped_caddyfile_proxies_the_served_port_with_automatic_https(tmp_path):
    adapted = subprocess.run(
        [_caddy(), "adapt", "--config", str(ROOT / "deploy" / "Caddyfile"), "--adapter", "caddyfile"],
        capture_output=True, text=True, timeout=60, env={**os.environ, "HOME": str(tmp_path), "XDG_DATA_HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path)},
    )  # fmt: skip
    assert adapted.returncode == 0 and "warn" not in adapted.stderr, adapted.stderr
    (server,) = json.loads(adapted.stdout)["apps"]["http"]["servers"].values()
    assert server["listen"] == [":443"]  # a domain: Caddy's automatic HTTPS, no `tls internal`
    assert '"dial": "127.0.0.1:8000"' in json.dumps(server)
    unit = (ROOT / "deploy" / "legibility.service").read_text()
    assert "--host 127.0.0.1 --port 8000" in unit and "ExecStart=/opt/legibility/.venv/bin/legibility serve" in unit


def test_the_environment_example_names_every_setting_once():
    from server.settings import Settings

    example = (ROOT / "deploy" / "legibility.env.example").read_text().splitlines()
    names = [line.split("=", 1)[0] for line in example if line and not line.startswith("#")]
    assert sorted(names) == sorted(f"LEGIBILITY_{field.upper()}" for field in Settings.model_fields)
    for index, line in enumerate(example):  # each with its comment just above
        if line and not line.startswith("#"):
            assert example[index - 1].startswith("#"), line
