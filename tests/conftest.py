from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.factories import ADMIN_TOKEN, POSTGRES_URL, fresh_postgres_database, run_cli
from tests.servers import RELAXED_LIMITS

# Tests join hundreds of participants from one address (in-process apps and the servers they
# start read the environment): the default rate limits would refuse them. A test of the
# limits sets its own.
for _name, _value in RELAXED_LIMITS.items():
    os.environ.setdefault(_name, _value)


@pytest.fixture
def cli() -> Callable[..., Any]:
    return run_cli


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh, migrated database per test: SQLite always, PostgreSQL when configured.

    In CI (CI=true) a missing PostgreSQL is an error, never a skip.
    """
    from server.migrate import upgrade

    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'study.sqlite'}"
        upgrade(url)
        yield url
        return
    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail("CI must run the database tests on PostgreSQL: set LEGIBILITY_TEST_POSTGRES_URL")
        pytest.skip("no PostgreSQL configured (LEGIBILITY_TEST_POSTGRES_URL)")
    url, drop = fresh_postgres_database()
    upgrade(url)
    yield url
    drop()


@pytest.fixture
def app_client(database_url: str) -> Iterator[Any]:
    """The app on a fresh database, in-process; the background worker is driven by hand."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(database_url=database_url, admin_token=ADMIN_TOKEN, background_worker=False)
    with TestClient(create_app(settings)) as client:
        client.headers["X-Test"] = "1"
        yield client


# ------------------------------------------------------------ what was not tested
#: How to run what a skip left out (by a word of its reason).
HOW_TO_RUN = {
    "chromium": "apt-get install chromium, then make test",
    "PostgreSQL": 'eval "$(scripts/postgres.sh)" && make test',
}


def _skips(terminalreporter: pytest.TerminalReporter) -> dict[str, int]:
    reasons: dict[str, int] = {}
    for report in terminalreporter.stats.get("skipped", []):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        reason = reason.removeprefix("Skipped: ")
        reasons[reason] = reasons.get(reason, 0) + 1
    return reasons


def pytest_terminal_summary(
    terminalreporter: pytest.TerminalReporter, exitstatus: int, config: pytest.Config
) -> None:
    """End with a plain account of what was skipped and the one command that runs it."""
    reasons = _skips(terminalreporter)
    if not reasons:
        return
    write = terminalreporter.write_line
    write(f"NOT TESTED: {sum(reasons.values())} tests were skipped:", red=True, bold=True)
    for reason, n in sorted(reasons.items(), key=lambda item: -item[1]):
        how = next((cmd for word, cmd in HOW_TO_RUN.items() if word in reason), None)
        write(f"  {n} x {reason}" + (f"  -> to run them: {how}" if how else ""), red=True)
    write("Everything, as CI does (installs chromium, starts PostgreSQL): sudo .ci/run", red=True)
    if os.environ.get("CI"):
        write("CI runs every test: a skip fails the run.", red=True, bold=True)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    # .ci/run never skips: in CI a skipped test fails the session (xdist workers excepted,
    # the controller sees every report).
    if not os.environ.get("CI") or hasattr(session.config, "workerinput"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None and _skips(reporter) and session.exitstatus == 0:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian chromium, headless (``tests.browser_support.launch``), one per test module."""
    from tests.browser_support import launch, playwright

    with playwright.sync_playwright() as p:
        chromium = launch(p)  # type: ignore[no-untyped-call]
        yield chromium
        chromium.close()
