"""`legibility backup` while `legibility serve` keeps answering participants, and
`legibility restore` of that backup into a fresh database (docs/backups.md).

Participants answer over HTTP in threads throughout; every answer acknowledged before the
backup command started must be in the restored copy, the copy must be consistent with
itself (every tally equals the answers it counts), and the server must have answered on
during the backup. On SQLite and on PostgreSQL (in CI a missing PostgreSQL fails)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, text

from server.backup import PAGES_PER_STEP
from server.migrate import alembic_config, upgrade
from tests.factories import ADMIN, POSTGRES_URL, Participant, fresh_postgres_database, run_cli
from tests.servers import Server, free_port, postgres_server

#: Every judged step needs a new human answer (no reused prefixes), so answers never run out.
STUDY = {
    "kind": "learning",
    "slug": "backup",
    "environment": "env1",
    "episodes": 50,
    "seed": 11,
    "conditions": [{"observer": "human", "runs": 6}],
    "human_feedback": {"judged_episodes": "all", "reuse_identical_prefixes": False, "lease_seconds": 60,
                       "max_snippet_cells": 1000},
    "tasks_per_participant": 10_000,
}  # fmt: skip
PARTICIPANTS = 3
#: Answers stored before the backup starts, so that there is something to copy.
WARM_UP_ANSWERS = 100


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    assert head is not None
    return head


def require_postgres() -> None:
    if not POSTGRES_URL:
        if os.environ.get("CI"):
            pytest.fail("CI must run the backup tests on PostgreSQL: set LEGIBILITY_TEST_POSTGRES_URL")
        pytest.skip("no PostgreSQL configured (LEGIBILITY_TEST_POSTGRES_URL)")


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A URL of a database that does not hold anything yet (SQLite: not even the file)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fresh' / 'restored.sqlite'}"
        return
    require_postgres()
    url, drop = fresh_postgres_database()
    yield url
    drop()


@dataclass
class Answering:
    """Participants answering as fast as the server lets them, each in a thread of its own."""

    base: str
    acknowledged: list[tuple[str, float]] = field(default_factory=list)
    """(response_id, when its acknowledgement arrived: time.monotonic())"""
    latencies: list[tuple[float, float]] = field(default_factory=list)
    """(when the answer was sent, seconds until it was acknowledged)"""
    errors: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    threads: list[threading.Thread] = field(default_factory=list)

    def start(self) -> None:
        for _ in range(PARTICIPANTS):
            thread = threading.Thread(target=self._participant, daemon=True)
            thread.start()
            self.threads.append(thread)

    def finish(self) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=30)
        assert not self.errors, self.errors[:5]

    def _participant(self) -> None:
        try:
            with httpx.Client(base_url=self.base, timeout=30) as client:
                person = Participant(client, STUDY["slug"])
                while not self.stop.is_set():
                    state = person.task()
                    if state["status"] != "task":  # every snippet leased by others: ask again
                        time.sleep(0.01)
                        continue
                    response_id = uuid.uuid4().hex
                    sent = time.monotonic()
                    answer = person.answer(state, goal=0, response_id=response_id)
                    acknowledged = time.monotonic()
                    if answer.status_code != 200:
                        self.errors.append(f"{answer.status_code}: {answer.text}")
                        continue
                    assert answer.json()["response_id"] == response_id
                    self.acknowledged.append((response_id, acknowledged))
                    self.latencies.append((sent, acknowledged - sent))
                    time.sleep(0.005)  # not flat out: the CLI processes under test need CPU too
        except Exception as exc:  # the test's thread reports it (finish)
            self.errors.append(repr(exc))

    def wait_for(self, answers: int, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while len(self.acknowledged) < answers and not self.errors:
            assert time.monotonic() < deadline, f"only {len(self.acknowledged)} answers in {timeout} s"
            time.sleep(0.05)


def rows(url: str, query: str) -> list[tuple]:
    engine = create_engine(url)
    try:
        with engine.connect() as connection:
            return [tuple(row) for row in connection.execute(text(query))]
    finally:
        engine.dispose()


def check_consistent(url: str) -> None:
    """Every tally in the database equals the answers it counts, and every learner's progress
    equals the feedback it applied (what a copy torn across transactions would break)."""
    snippets = rows(url, "SELECT s.id, s.guesses, s.target_guesses, s.status, "
                         "(SELECT count(*) FROM responses r WHERE r.snippet_id = s.id AND r.counted), "
                         "(SELECT count(*) FROM responses r WHERE r.snippet_id = s.id AND r.counted AND r.correct), "
                         "(SELECT count(*) FROM feedback f WHERE f.snippet_id = s.id) "
                         "FROM snippets s WHERE s.kind = 'learning'")  # fmt: skip
    assert snippets
    for snippet_id, guesses, target_guesses, status, counted, correct, applied in snippets:
        assert (guesses, target_guesses) == (counted, correct), snippet_id
        assert applied == (status == "resolved"), snippet_id  # one guess a snippet: resolved by it
    participants = rows(url, "SELECT p.id, p.tasks_done, (SELECT count(*) FROM responses r "
                             "WHERE r.participant_id = p.id AND r.kind = 'learning') FROM participants p")  # fmt: skip
    assert participants and all(done == answered for _, done, answered in participants), participants
    assert rows(url, "SELECT count(*) FROM assignments WHERE status = 'answered'") == rows(
        url, "SELECT count(*) FROM responses"
    )
    learners = rows(url, "SELECT r.id, r.steps_trained, (SELECT count(*) FROM feedback f WHERE f.run_id = r.id) "
                         "FROM runs r")  # fmt: skip
    assert all(trained == applied for _, trained, applied in learners), learners


def back_up_while_answering(server: Server, backup: Path, restored_url: str) -> dict[str, float]:
    """The whole story on one served database; the numbers it measured."""
    created = httpx.post(f"{server.base}/api/v1/admin/studies", json=STUDY, headers=ADMIN, timeout=60)
    assert created.status_code == 201, created.text
    answering = Answering(server.base)
    answering.start()
    try:
        answering.wait_for(WARM_UP_ANSWERS)
        started = time.monotonic()
        made = run_cli("backup", "--db", server.url, "--out", str(backup), timeout=60)
        ended = time.monotonic()
        answering.wait_for(len(answering.acknowledged) + 20)  # and after it, too
    finally:
        answering.finish()
    summary = json.loads(made.stdout)
    assert summary["file"] == str(backup) and summary["bytes"] == backup.stat().st_size > 0
    assert [p.name for p in backup.parent.iterdir()] == [backup.name]  # no temporary file left
    assert backup.stat().st_mode & 0o077 == 0  # participants' data: the owner's alone
    before = {rid for rid, at in answering.acknowledged if at < started}
    assert len(before) >= WARM_UP_ANSWERS

    # the server answered on while the backup ran
    during = [latency for sent, latency in answering.latencies if sent < ended and sent + latency > started]
    assert during, "no answer was acknowledged while the backup ran"

    restored = run_cli("restore", "--db", restored_url, "--from", str(backup), timeout=120)
    result = json.loads(restored.stdout)
    assert result["revision"] == head_revision()
    assert (result["participants"], result["responses"]) == (summary["participants"], summary["responses"])
    stored = {rid for (rid,) in rows(restored_url, "SELECT response_id FROM responses")}
    missing = before - stored
    assert not missing, f"{len(missing)} of {len(before)} answers acknowledged before the backup are not in it"
    assert len(stored) == summary["responses"] >= len(before)
    check_consistent(restored_url)

    # a database that holds a study is replaced only on --force
    refused = run_cli("restore", "--db", restored_url, "--from", str(backup), check=False)
    assert refused.returncode == 2 and "--force" in refused.stderr, refused.stderr
    forced = run_cli("restore", "--db", restored_url, "--from", str(backup), "--force", timeout=120)
    assert json.loads(forced.stdout)["responses"] == summary["responses"]
    assert {rid for (rid,) in rows(restored_url, "SELECT response_id FROM responses")} == stored
    check_consistent(restored_url)
    numbers = {
        "backup_seconds": summary["seconds"], "backup_bytes": summary["bytes"], "responses": summary["responses"],
        "acknowledged_before": len(before), "answers_during": len(during), "max_latency_during": max(during),
        "max_latency_outside": max(lat for sent, lat in answering.latencies if sent >= ended or sent + lat <= started),
    }  # fmt: skip
    print(f"\n{server.url.split(':')[0]}: {json.dumps(numbers)}")
    return numbers


def test_a_sqlite_backup_while_participants_answer_restores_every_acknowledged_answer(tmp_path):
    server = Server(f"sqlite:///{tmp_path / 'served.sqlite'}", free_port())
    server.start()
    try:
        numbers = back_up_while_answering(
            server, tmp_path / "backups" / "study.sqlite", f"sqlite:///{tmp_path / 'restored.sqlite'}"
        )
    finally:
        server.stop()
    # the backup blocks no writer: an answer waits for it no longer than a backup takes at most
    assert numbers["max_latency_during"] < 5, numbers


#: A writer as the server's: a transaction of its own per answer, one about every millisecond.
WRITER = """
import sqlite3, sys, time
db = sqlite3.connect(sys.argv[1], isolation_level=None, timeout=30)
while True:
    db.execute("BEGIN IMMEDIATE")
    db.execute("INSERT INTO filler (at) VALUES ('2026-01-01 00:00:00')")
    db.execute("COMMIT")
    time.sleep(0.001)
"""


def test_a_sqlite_backup_of_many_steps_ends_under_steady_writes(tmp_path):
    """A database of several backup steps, written to every millisecond or so from another
    process: the backup ends (were its read transaction to end between steps, each write
    would restart it from the first page, forever) and holds every write before it began."""
    path = tmp_path / "big.sqlite"
    upgrade(f"sqlite:///{path}")
    with closing(sqlite3.connect(path)) as db, db:  # one transaction
        # a table of the test's own beside the study tables: what is copied is pages, not rows
        db.execute("CREATE TABLE filler (id INTEGER PRIMARY KEY, at TEXT NOT NULL)")
        # 40 MB of rows (SQLite stores the padding in `at` as it is given)
        db.executemany("INSERT INTO filler (at) VALUES (?)", [("x" * 4000,)] * 10_000)
    assert path.stat().st_size > 8 * PAGES_PER_STEP * 4096  # more than eight steps
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)])
    try:
        time.sleep(0.5)
        with closing(sqlite3.connect(path)) as db:
            before = db.execute("SELECT count(*) FROM filler").fetchone()[0]
        out = tmp_path / "big.backup"
        made = run_cli("backup", "--db", f"sqlite:///{path}", "--out", str(out), timeout=30)
        with closing(sqlite3.connect(path)) as db:
            after = db.execute("SELECT count(*) FROM filler").fetchone()[0]
    finally:
        writer.kill()
        writer.wait()
    assert after > before + 10  # the writer wrote on throughout
    with closing(sqlite3.connect(out)) as copy:
        assert copy.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # one file, no -wal
        copied = copy.execute("SELECT count(*) FROM filler").fetchone()[0]
    assert before <= copied <= after
    # one pass: a copy restarted by every write takes tens of seconds here, or never ends
    assert json.loads(made.stdout)["seconds"] < 5, made.stdout
    print(f"\nsqlite, many steps: {made.stdout.strip()}")


def test_a_postgres_backup_while_participants_answer_restores_every_acknowledged_answer(tmp_path):
    with postgres_server(workers=2, suite="the backup tests") as server:
        url, drop = fresh_postgres_database()
        try:
            numbers = back_up_while_answering(server, tmp_path / "backups" / "study.dump", url)
        finally:
            drop()
    assert numbers["max_latency_during"] < 5, numbers


def test_a_backup_of_an_older_version_restores_and_is_migrated_to_head(fresh_url, tmp_path):
    """A backup from before the newest migrations; and a file of the other kind is refused."""
    if fresh_url.startswith("sqlite"):
        old, drop = f"sqlite:///{tmp_path / 'old.sqlite'}", (lambda: None)
    else:
        old, drop = fresh_postgres_database()
    try:
        upgrade(old, "0005")
        backup = tmp_path / "old.backup"
        summary = json.loads(run_cli("backup", "--db", old, "--out", str(backup)).stdout)
        assert (summary["participants"], summary["responses"]) == (0, 0)
    finally:
        drop()
    other = (
        "sqlite:///" + str(tmp_path / "other.sqlite") if not fresh_url.startswith("sqlite") else None
    )
    if other is not None:  # a PostgreSQL dump into SQLite
        wrong = run_cli("restore", "--db", other, "--from", str(backup), check=False)
        assert wrong.returncode == 2 and "is a PostgreSQL dump" in wrong.stderr, wrong.stderr
        assert not (tmp_path / "other.sqlite").exists()
    not_a_backup = tmp_path / "notes.txt"
    not_a_backup.write_text("not a backup\n")
    refused = run_cli("restore", "--db", fresh_url, "--from", str(not_a_backup), check=False)
    assert refused.returncode == 2 and "neither a SQLite backup nor a PostgreSQL dump" in refused.stderr
    restored = json.loads(run_cli("restore", "--db", fresh_url, "--from", str(backup)).stdout)
    assert restored["revision"] == head_revision() != "0005"
    assert rows(fresh_url, "SELECT version_num FROM alembic_version") == [(head_revision(),)]
    again = run_cli("restore", "--db", fresh_url, "--from", str(backup), check=False)
    if fresh_url.startswith("sqlite"):  # a study database without studies or participants: nothing is lost
        assert again.returncode == 0, again.stderr
    else:  # pg_restore creates the tables: it needs a database without any, or --force
        assert again.returncode == 2 and "(15 tables)" in again.stderr and "--force" in again.stderr
        again = run_cli("restore", "--db", fresh_url, "--from", str(backup), "--force")
    assert json.loads(again.stdout)["revision"] == head_revision()


def test_a_sqlite_backup_is_refused_by_postgres(tmp_path):
    require_postgres()
    source = f"sqlite:///{tmp_path / 'study.sqlite'}"
    upgrade(source)
    backup = tmp_path / "study.backup"
    run_cli("backup", "--db", source, "--out", str(backup))
    url, drop = fresh_postgres_database()
    try:
        wrong = run_cli("restore", "--db", url, "--from", str(backup), check=False)
    finally:
        drop()
    assert wrong.returncode == 2 and "is a SQLite backup, not a PostgreSQL dump" in wrong.stderr, wrong.stderr


def test_a_failed_backup_names_no_password_and_leaves_no_file(tmp_path):
    out = tmp_path / "backups" / "study.dump"
    failed = run_cli(
        "backup", "--db", "postgresql+psycopg://lab:s3cret-word@127.0.0.1:1/study", "--out", str(out), check=False
    )
    assert failed.returncode == 2 and "lab:***@127.0.0.1:1/study" in failed.stderr, failed.stderr
    assert "s3cret-word" not in failed.stdout + failed.stderr
    assert list(out.parent.iterdir()) == []  # neither the file nor a temporary one
    missing = run_cli("backup", "--db", f"sqlite:///{tmp_path / 'none.sqlite'}", "--out", str(out), check=False)
    assert missing.returncode == 2 and "no database at" in missing.stderr
    assert not (tmp_path / "none.sqlite").exists()
