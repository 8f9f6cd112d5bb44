"""Issue 14, set-up: `make run` on a chosen port and host (a busy port reported before
anything else), `make test` saying what it skipped (and failing on a skip in CI), and
the landing page at `/`."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

from tests.factories import ROOT, run_cli


def _listening(port: int) -> socket.socket:
    sock = socket.socket()
    sock.bind(("127.0.0.1", port))
    sock.listen()
    return sock


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_reports_a_busy_port_before_printing_anything(tmp_path):
    port = _free_port()
    with _listening(port):
        proc = run_cli("serve", "--demo", "--db", f"sqlite:///{tmp_path / 'db.sqlite'}", "--port", str(port),
                       check=False, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stdout == ""  # no links, no token: only the problem
    assert f"--port: 127.0.0.1:{port} is already in use" in proc.stderr
    assert f"make run PORT={port + 1}" in proc.stderr
    assert not (tmp_path / "db.sqlite").exists()  # nothing was done


def test_make_run_takes_the_port_and_the_host(tmp_path):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    with _listening(port):
        proc = subprocess.run(["make", "--no-print-directory", "run", f"PORT={port}", "HOST=127.0.0.1"], cwd=ROOT,
                              capture_output=True, text=True, timeout=600, env=env)  # fmt: skip
    assert proc.returncode != 0
    assert f"--host 127.0.0.1 --port {port}" in proc.stdout  # make echoes the command it runs
    assert f"127.0.0.1:{port} is already in use" in proc.stderr
    assert "Admin token" not in proc.stdout + proc.stderr


SKIPPING = """
import pytest

def test_needs_a_browser():
    pytest.skip("Debian's chromium is not installed, so the browser tests did not run")

def test_runs():
    pass
"""


def _pytest(tmp_path, **env) -> subprocess.CompletedProcess:
    test = tmp_path / "test_skipping.py"
    test.write_text(SKIPPING)
    clean = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_XDIST_WORKER", "PYTEST_ADDOPTS")}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "tests.conftest", "-p", "no:cacheprovider", "-q", str(test)],
        cwd=ROOT, capture_output=True, text=True, timeout=120, env={**clean, **env},
    )  # fmt: skip


def test_the_test_run_ends_naming_what_it_skipped_and_how_to_run_it(tmp_path):
    proc = _pytest(tmp_path)
    assert proc.returncode == 0, proc.stdout
    lines = proc.stdout.splitlines()
    assert "NOT TESTED: 1 tests were skipped:" in proc.stdout
    assert any("chromium is not installed" in line and "apt-get install chromium" in line for line in lines)
    assert "sudo .ci/run" in proc.stdout


def test_in_ci_a_skip_fails_the_run(tmp_path):
    proc = _pytest(tmp_path, CI="true")
    assert proc.returncode == 1, proc.stdout
    assert "CI runs every test: a skip fails the run." in proc.stdout


def test_the_landing_page_links_the_dashboard_and_the_api_docs(tmp_path):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.migrate import upgrade
    from server.settings import Settings

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade(url)
    with TestClient(
        create_app(Settings(database_url=url, admin_token="x" * 24, background_worker=False))
    ) as client:
        page = client.get("/")
        script = client.get("/static/js/index.js")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'href="/admin"' in page.text and 'href="/docs"' in page.text
    # where the token comes from in general, not only `make run`; the demo links hidden until
    # index.js finds the demo studies (tests/browser/test_browser_pages.py)
    assert "LEGIBILITY_ADMIN_TOKEN" in page.text and "<script>" not in page.text
    assert 'src="/static/js/index.js"' in page.text and script.status_code == 200
    assert '<li id="demos" hidden>' in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
