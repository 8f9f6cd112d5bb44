"""Background work: simulated runs, learned rounds and snippet deadlines.

Every unit of work is its own short transaction and re-reads what it needs
under a lock, so several server processes can run this side by side, and a
process killed at any moment leaves nothing half done.

Simulated conditions never compete with participants: each chunk of a run is
read in a read-only transaction, trained with no transaction open, and
stored in one short write transaction onto exactly the state it was read at
(a chunk another process stored first is dropped). The background worker of
a server does the training in a separate, low-priority process, so it holds
neither the database's write lock nor the server's interpreter lock. The
server stores the chunks itself (a nice-19 process holding the write lock
would keep participants waiting whenever the scheduler runs others): each one
a unit of work on the event loop, committed in turn with the participants'
units, so that a participant never waits for the write lock or for the
interpreter lock on a thread storing a chunk (~1 ms each, ~2,000 of them for
6 runs x 3,000 episodes).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime
from functools import partial

from sqlalchemy import Select, exists, select
from sqlalchemy.orm import Session

from server.db import Database, is_sqlite
from server.enums import RunStatus, SnippetStatus, StudyState
from server.metrics import database_error
from server.models import OPEN_WITH_A_DEADLINE, Run, Snippet, Study, utcnow
from server.runs.learned import run_learned_rounds
from server.runs.service import (
    SIMULATED_STEPS_PER_TRANSACTION,
    SimulatedChunk,
    read_simulated_run,
    resolve_snippet,
    store_simulated_chunk,
    train_simulated_chunk,
)
from server.storage import Episode, database_trouble

log = logging.getLogger("legibility.worker")


def overdue_snippets(*, now: datetime, limit: int) -> Select[int]:
    """The open snippets of active studies whose deadline passed, the oldest first: from
    ``ix_snippets_deadline`` (its condition named as it is: not a bound status), never a scan."""
    return (
        select(Snippet.id)
        .where(OPEN_WITH_A_DEADLINE, Snippet.deadline_at <= now,
               # correlated, not an IN list: SQLite would search that by the study's index (every
               # snippet of the study) rather than by the deadlines'
               exists().where(Study.id == Snippet.study_id, Study.status == StudyState.ACTIVE))
        .order_by(Snippet.deadline_at)
        .limit(limit)
    )  # fmt: skip


def expire_deadlines(db: Database, *, limit: int = 100) -> int:
    """Resolve open snippets whose deadline passed (with their guesses, or the fallback)."""
    now = utcnow()
    with db.read() as session:
        due = session.scalars(overdue_snippets(now=now, limit=limit)).all()
    done = 0
    for snippet_id in due:
        with db.transaction() as session:
            snippet = session.scalars(
                select(Snippet).where(Snippet.id == snippet_id).with_for_update()
            ).first()
            if snippet is not None and snippet.status == SnippetStatus.OPEN:
                resolve_snippet(session, snippet=snippet, now=utcnow())
                done += 1
    return done


def train_simulated_chunks(db: Database, *, limit: int = 8) -> list[SimulatedChunk]:
    """One chunk of each of up to ``limit`` running simulated runs: read in read-only
    transactions and trained with none open. Nothing is written."""
    with db.read() as session:
        ids = session.scalars(
            select(Run.id)
            .join(Study, Study.id == Run.study_id)
            .where(Run.status == RunStatus.RUNNING, Study.status == StudyState.ACTIVE)
            .order_by(Run.updated_at, Run.id)
            .limit(limit)
        ).all()
    chunks = []
    for run_id in ids:
        with db.read() as session:
            found = read_simulated_run(session, run_id=run_id)
        if found is not None:
            state, observer, config, steps = found
            chunks.append(train_simulated_chunk(
                run_id, state, observer=observer, config=config, steps_before=steps,
                max_steps=SIMULATED_STEPS_PER_TRANSACTION,
            ))  # fmt: skip
    return chunks


def store_simulated_chunks(db: Database, chunks: list[SimulatedChunk]) -> int:
    """Each chunk in its own short write transaction; how many were stored (a chunk another
    process stored first, or of a study paused meanwhile, is dropped)."""
    stored = 0
    for chunk in chunks:
        with db.transaction() as session:
            stored += _store_unit(session, chunk=chunk)
    return stored


def _store_unit(session: Session, *, chunk: SimulatedChunk) -> bool:
    return store_simulated_chunk(session, chunk, now=utcnow())


def advance_simulated_runs(db: Database, *, limit: int = 8) -> int:
    """Advance up to ``limit`` simulated runs by one bounded chunk each (in this process)."""
    return store_simulated_chunks(db, train_simulated_chunks(db, limit=limit))


def run_once(db: Database) -> int:
    return expire_deadlines(db) + run_learned_rounds(db) + advance_simulated_runs(db)


# ------------------------------------------------------------ the training process
_trainer_db: Database | None = None


def _start_trainer(url: str, server: int) -> None:
    """Initialiser of the training process: lowest CPU priority, its own engine (for reading:
    the server's worker thread stores the chunks, so that a low-priority process never holds
    the write lock while the scheduler runs others)."""
    global _trainer_db
    os.nice(19)  # participants' requests first whenever the cores are busy
    # A Ctrl-C or a service manager's SIGTERM reaches the whole process group: the server
    # decides when its trainer ends (at its shutdown, or with it: `_end_with`).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _trainer_db = Database(url)
    # the server's pid as it gave it: one gone before this process got here is gone for good
    threading.Thread(target=_end_with, args=(server,), name="legibility-trainer-watch", daemon=True).start()


def _end_with(server: int) -> None:
    """End the training process once its server is gone (killed, say): nothing else would, and
    an orphan waits on its task queue forever."""
    while os.getppid() == server:
        time.sleep(1.0)
    os._exit(0)


def _train_in_trainer() -> list[SimulatedChunk]:
    assert _trainer_db is not None
    return train_simulated_chunks(_trainer_db)


def can_train_elsewhere(db: Database) -> bool:
    """A separate process can open the same database (not an in-memory SQLite one)."""
    database = db.engine.url.database
    return not is_sqlite(db.engine) or database not in (None, "", ":memory:")


class BackgroundWorker:
    """A daemon thread calling the background passes until stopped; simulated runs are
    trained by a separate process (``trainer=True``) while the thread goes on."""

    #: How often the SQLite write-ahead log is copied into the database. Under a burst the
    #: participant loop appends ~10,000 pages a second (every answer rewrites its run's
    #: state); past ``wal_autocheckpoint`` pages the COMMIT that crosses it would copy them
    #: itself, stalling the event loop ~70 ms. Copied twice a second here, it never gets there.
    CHECKPOINT_SECONDS = 0.5

    def __init__(
        self, db: Database, interval: float, *, trainer: bool = True, loop: asyncio.AbstractEventLoop | None = None
    ) -> None:
        """``loop``: the server's event loop, where the trained chunks are stored (module
        docstring); without one they are stored from the worker's thread."""
        self.db = db
        self.interval = interval
        self._serving = loop
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="legibility-worker", daemon=True)
        self._trainer = self._new_trainer() if trainer and can_train_elsewhere(db) else None
        self._training: Future[list[SimulatedChunk]] | None = None
        self.trouble = Episode("background worker", meanwhile=f"retrying every {max(interval, self.FAILING_INTERVAL):g} s")

    def _new_trainer(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            # spawn: a fresh interpreter (forking a threaded server is unsafe), and no forkserver
            # left behind to outlive the server
            1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_trainer, initargs=(self.db.url, os.getpid()),
        )  # fmt: skip

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10)
        if self._thread.is_alive():
            log.warning("the background worker did not stop within 10 s")
        if self._trainer is not None:
            self._end_trainer(self._trainer)

    #: How long the shutdown lets the training process finish its pass in hand. At nice 19
    #: on busy cores a pass can take a minute, and the process ignores the signals.
    TRAINER_GRACE_SECONDS = 2.0

    def _end_trainer(self, trainer: ProcessPoolExecutor) -> None:
        """End the training process through the pool, which then leaves no semaphore behind
        for the resource tracker to warn about; killed if it has not finished its pass within
        the grace time (a stored chunk is whole, and the next server trains the rest)."""
        processes = list(trainer._processes.values())  # no public handle before Python 3.14

        def kill_the_late() -> None:
            for process in processes:
                if process.is_alive():
                    process.kill()

        deadline = threading.Timer(self.TRAINER_GRACE_SECONDS, kill_the_late)
        deadline.start()
        try:  # returns once the process is gone: ended by the pool, or killed (a broken pool)
            trainer.shutdown(wait=True, cancel_futures=True)
        finally:
            deadline.cancel()

    def _simulate(self) -> int:
        """Collect the training process's last pass and start the next; in-process without one."""
        if self._trainer is None:
            return advance_simulated_runs(self.db)
        if self._training is not None and not self._training.done():
            return 0
        try:
            chunks = self._training.result() if self._training is not None else []
            advanced = self._store(chunks)
            self._training = self._trainer.submit(_train_in_trainer)
        except BrokenProcessPool:  # the training process died (killed, out of memory): a new one
            self._training = None
            if not self._stop.is_set():
                log.warning("the training process ended abruptly; starting a new one")
                self._trainer.shutdown(wait=False, cancel_futures=True)
                self._trainer = self._new_trainer()
            return 0
        self._training.add_done_callback(self._wake_if_trained)
        return advanced

    def _store(self, chunks: list[SimulatedChunk]) -> int:
        if self._serving is None:
            return store_simulated_chunks(self.db, chunks)
        stored = 0
        for chunk in chunks:  # one at a time: participants' units commit between them
            if self._stop.is_set():
                break
            unit = partial(_store_unit, chunk=chunk)
            stored += asyncio.run_coroutine_threadsafe(self.db.run(unit), self._serving).result()
        return stored

    def _wake_if_trained(self, training: Future[list[SimulatedChunk]]) -> None:
        # Only a pass that trained something (or failed) is worth an early next pass: waking
        # after every empty pass would poll the training process in a tight loop.
        if training.cancelled() or training.exception() is not None or training.result():
            self._wake.set()

    #: Seconds between passes at least while the database fails (a full disk): each pass
    #: would only fail again, and one a second resumes soon enough once it works.
    FAILING_INTERVAL = 1.0

    def _loop(self) -> None:
        last_checkpoint = time.monotonic()
        while not self._stop.is_set():
            try:
                busy = expire_deadlines(self.db) + run_learned_rounds(self.db) + self._simulate()
                if time.monotonic() - last_checkpoint > self.CHECKPOINT_SECONDS:
                    self.db.checkpoint()
                    last_checkpoint = time.monotonic()
                self.trouble.worked()
            except Exception as exc:  # keep serving; the next pass retries
                self._training = None
                busy = 0
                trouble = database_trouble(exc)
                database_error(trouble.kind if trouble else "other", source="worker")
                if trouble is None:
                    log.exception("background pass failed")
                else:  # a full disk, say: one line when it starts, one when it ends
                    self.trouble.failed(trouble)
            if not busy:
                self._wake.wait(max(self.interval, self.FAILING_INTERVAL) if self.trouble.failing else self.interval)
                self._wake.clear()
