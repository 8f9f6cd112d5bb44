"""Background work: simulated runs, learned rounds and snippet deadlines.

Every unit of work is its own short transaction and re-reads what it needs
under a lock, so several server processes can run this side by side, and a
process killed at any moment leaves nothing half done.
"""

from __future__ import annotations

import logging
import threading
import time

from sqlalchemy import select

from server.db import Database
from server.models import Run, Snippet, Study, utcnow
from server.runs.learned import run_learned_rounds
from server.runs.service import advance_simulated_run, resolve_snippet

log = logging.getLogger("legibility.worker")


def expire_deadlines(db: Database, *, limit: int = 100) -> int:
    """Resolve open snippets whose deadline passed (with their guesses, or the fallback)."""
    now = utcnow()
    with db.transaction() as session:
        due = session.scalars(
            select(Snippet.id)
            .join(Study, Study.id == Snippet.study_id)
            .where(Snippet.status == "open", Snippet.deadline_at.is_not(None), Snippet.deadline_at <= now,
                   Study.status == "active")
            .order_by(Snippet.deadline_at)
            .limit(limit)
        ).all()  # fmt: skip
    done = 0
    for snippet_id in due:
        with db.transaction() as session:
            snippet = session.scalars(
                select(Snippet).where(Snippet.id == snippet_id).with_for_update()
            ).first()
            if snippet is not None and snippet.status == "open":
                resolve_snippet(session, snippet=snippet, now=utcnow())
                done += 1
    return done


def advance_simulated_runs(db: Database, *, limit: int = 8) -> int:
    """Advance up to ``limit`` simulated runs by one bounded chunk each."""
    with db.transaction() as session:
        ids = session.scalars(
            select(Run.id)
            .join(Study, Study.id == Run.study_id)
            .where(Run.status == "running", Study.status == "active")
            .order_by(Run.updated_at, Run.id)
            .limit(limit)
        ).all()
    advanced = 0
    for run_id in ids:
        with db.transaction() as session:
            advanced += advance_simulated_run(session, run_id=run_id, now=utcnow())
    return advanced


def run_once(db: Database) -> int:
    return expire_deadlines(db) + run_learned_rounds(db) + advance_simulated_runs(db)


class BackgroundWorker:
    """A daemon thread calling :func:`run_once` until stopped."""

    def __init__(self, db: Database, interval: float) -> None:
        self.db = db
        self.interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="legibility-worker", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    CHECKPOINT_SECONDS = 5.0

    def _loop(self) -> None:
        last_checkpoint = time.monotonic()
        while not self._stop.is_set():
            try:
                busy = run_once(self.db)
                if time.monotonic() - last_checkpoint > self.CHECKPOINT_SECONDS:
                    self.db.checkpoint()
                    last_checkpoint = time.monotonic()
            except Exception:  # keep serving; the next pass retries
                log.exception("background pass failed")
                busy = 0
            if not busy:
                self._stop.wait(self.interval)
