"""A real `legibility serve` process for end-to-end and browser tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import httpx
import pytest

from tests.factories import ADMIN, ADMIN_TOKEN, ROOT


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: The rate limits of a test server, unless a test sets its own (``Server(env=...)``): tests
#: join hundreds of participants from one address, which the defaults refuse.
RELAXED_LIMITS = {
    "LEGIBILITY_JOIN_RATE_PER_ADDRESS": "100000/minute",
    "LEGIBILITY_JOIN_RATE_PER_STUDY": "100000/minute",
    "LEGIBILITY_REFUSAL_RATE_PER_ADDRESS": "100000/minute",
    "LEGIBILITY_REFUSAL_RATE_PER_STUDY": "100000/minute",
}


class Server:
    def __init__(self, url: str, port: int, workers: int = 1, env: dict[str, str] | None = None) -> None:
        self.url, self.port, self.workers = url, port, workers
        self.env = env or {}
        self.base = f"http://127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = {**RELAXED_LIMITS, **os.environ, "LEGIBILITY_ADMIN_TOKEN": ADMIN_TOKEN,
               "LEGIBILITY_WORKER_INTERVAL": "0.05", **self.env}  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cli.main", "serve", "--db", self.url, "--port", str(self.port),
             "--workers", str(self.workers)],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/api/v1/health", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.1)
            if self.proc.poll() is not None:
                raise AssertionError(f"the server exited: {self.proc.stderr.read().decode()}")
        raise AssertionError("the server did not come up")

    def kill(self) -> None:
        """SIGKILL the whole server (every uvicorn process): no shutdown code runs."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()


@contextmanager
def postgres_server(*, workers: int, suite: str, env: dict[str, str] | None = None) -> Iterator[Server]:
    """A started `legibility serve` with ``workers`` on a fresh PostgreSQL database, and an
    ``engine`` on it for the test's own reads (``sql``); dropped after. ``suite`` names what
    needs it in the skip (or, in CI, the failure) when no PostgreSQL is configured."""
    from sqlalchemy import create_engine

    from tests.factories import POSTGRES_URL, fresh_postgres_database

    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run {suite} on PostgreSQL: set LEGIBILITY_TEST_POSTGRES_URL")
        pytest.skip("no PostgreSQL configured (LEGIBILITY_TEST_POSTGRES_URL)")
    url, drop = fresh_postgres_database()
    srv = Server(url, free_port(), workers=workers)
    with pytest.MonkeyPatch.context() as patch:
        for name, value in (env or {}).items():
            patch.setenv(name, value)
        srv.start()
    srv.engine = create_engine(url)  # type: ignore[attr-defined]
    try:
        yield srv
    finally:
        srv.engine.dispose()  # type: ignore[attr-defined]
        srv.stop()
        drop()


def sql(server: Server, query: str, **params: Any) -> list[Any]:
    """Rows of ``query`` on the server's database, read beside it."""
    from sqlalchemy import text

    with server.engine.connect() as conn:  # type: ignore[attr-defined]
        return list(conn.execute(text(query), params).all())


def wait_for_runs(
    server: Server, slug: str, *, humans: bool = True, until: Callable[[list[dict[str, Any]]], bool] | None = None,
    stalled_after: float = 180.0, each_poll: Callable[[], None] = lambda: None,
) -> dict[str, Any]:  # fmt: skip
    """The study ``slug`` (its admin view) once its runs are done, or ``until(runs)`` holds;
    ``humans=False``: its simulated runs only. It waits as long as they progress and fails on
    ``stalled_after`` seconds without a stored step: simulated runs train at nice 19, and on
    cores other work keeps busy (the other test worker, with no scheduler autogroup to shield
    the server) the training process weighs 15 against their 1,024 each, so a pass of seconds
    can take minutes (docs/storage.md). ``each_poll`` runs before each look."""
    progress, last_progress = -1, time.monotonic()
    while True:
        each_poll()
        study: dict[str, Any] = httpx.get(f"{server.base}/api/v1/admin/studies/{slug}", headers=ADMIN, timeout=30).json()
        runs = [r for r in study["runs"] if humans or r["observer"] != "human"]
        if until(runs) if until is not None else all(r["status"] == "done" for r in runs):
            return study
        if (steps := sum(r["steps_trained"] for r in runs)) > progress:
            progress, last_progress = steps, time.monotonic()
        assert time.monotonic() - last_progress < stalled_after, f"no step stored for {stalled_after:g} s: {runs}"
        time.sleep(0.2)
