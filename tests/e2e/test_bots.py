"""`legibility bots` against the limits a deployment meets: every bot comes from one address,
so the per-address join limit answers 429 with Retry-After; and a server whose certificate
the bots do not trust."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from tests.factories import ADMIN, ROOT, learning_config
from tests.servers import RELAXED_LIMITS, Server, free_port


@pytest.fixture
def limited(tmp_path_factory):
    """A server that takes 2 joins per address in any 3 seconds (one per test: a moving window
    would carry one test's joins into the next)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('bots') / 'study.sqlite'}"
    server = Server(url, free_port(), env={**RELAXED_LIMITS, "LEGIBILITY_JOIN_RATE_PER_ADDRESS": "2 per 3 seconds"})
    server.start()
    created = httpx.post(f"{server.base}/api/v1/admin/studies", json=learning_config("bots", tasks_per_participant=1),
                         headers=ADMIN, timeout=60)  # fmt: skip
    assert created.status_code == 201, created.text
    yield server
    server.stop()


def bots(base: str, *args: str) -> subprocess.CompletedProcess[str]:
    """`legibility bots` as ordinary participants: what a stranger's client meets (pilot bots
    join through the admin's preview link)."""
    return subprocess.run(
        [sys.executable, "-m", "cli.main", "bots", "--url", base, "--study", "bots", "--not-pilot", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_bots_wait_out_the_join_limit_within_their_patience(limited):
    done = bots(limited.base, "--participants", "5", "--seed", "1", "--patience", "30")
    assert done.returncode == 0, done.stderr
    assert "5 bots: {'done': 5}" in done.stdout, done.stdout + done.stderr
    assert "refused" not in done.stderr


def test_bots_refused_past_their_patience_say_why(limited):
    done = bots(limited.base, "--participants", "4", "--seed", "2", "--patience", "0.5")
    assert done.returncode == 0, done.stderr
    assert "'refused': 2" in done.stdout, done.stdout
    assert "legibility bots: 2 refused: rate_limited: too many joins per address (at most 2 per 3 seconds)\n" in done.stderr


def test_bots_that_do_not_trust_the_certificate_say_so_at_once(tmp_path):
    """https to a plain-http port is a TLS error too: no retry mends it, and the summary says why."""
    port = free_port()
    listener = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"],
                                cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        for _ in range(100):
            try:
                httpx.get(f"http://127.0.0.1:{port}/", timeout=1)
                break
            except httpx.TransportError:
                subprocess.run(["sleep", "0.1"])
        done = bots(f"https://127.0.0.1:{port}", "--participants", "3", "--patience", "60")
    finally:
        listener.terminate()
        listener.wait()
    assert done.returncode == 1
    assert done.stderr.count("legibility bots: unreachable: POST /api/v1/studies/bots/participants: ") == 1, done.stderr
    assert "SSL" in done.stderr, done.stderr
