"""Simulated conditions are trained outside any transaction and stored in short ones (issue 13)."""

from __future__ import annotations

import base64
import json
import os
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from legibility.engines import SessionSpec, train_sessions
from legibility.environment import PRESETS
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from server.db import Database
from server.migrate import upgrade
from server.models import Feedback, Run, Study, utcnow
from server.runs.service import (
    read_simulated_run,
    replay_feedback,
    store_simulated_chunk,
    train_simulated_chunk,
)
from server.runs.worker import run_once
from tests.factories import ADMIN, Participant, create, learning_config
from tests.servers import Server, free_port, postgres_server, wait_for_runs


def _simulated(slug: str = "sim", *, runs: int = 2, episodes: int = 4) -> dict:
    return learning_config(slug, episodes=episodes, conditions=[{"observer": "Q-OBS-P", "runs": runs}])


def _chunk_from(db: Database, run_id: int, max_steps: int):
    with db.read() as session:
        state, observer, config, steps = read_simulated_run(session, run_id=run_id)
    return train_simulated_chunk(
        run_id, state, observer=observer, config=config, steps_before=steps, max_steps=max_steps
    )


def _check_bit_exact(db: Database, *, seed: int, episodes: int, slug: str = "sim") -> int:
    """Every run of the study equals the batched engine's session and the replay of its feedback."""
    with db.read() as session:
        runs = session.scalars(select(Run).join(Study).where(Study.slug == slug).order_by(Run.id)).all()
        for run in runs:
            assert run.status == "done"
            o_hats = session.scalars(select(Feedback.o_hat).where(Feedback.run_id == run.id)
                                     .order_by(Feedback.seq)).all()  # fmt: skip
            seqs = session.scalars(select(Feedback.seq).where(Feedback.run_id == run.id)).all()
            assert sorted(seqs) == list(range(run.steps_trained))
            state = json.loads(run.state)
            q = np.frombuffer(base64.b64decode(state["q"]), dtype="<f8").reshape(-1, 4)
            # the study names no form: Q-OBS-P's default one, policy, whose labels the observer gives
            replayed = replay_feedback(state, list(o_hats), guesses=[0] * len(o_hats), fallback=make_observer("Q-OBS-P"))
            assert np.array_equal(replayed.q, q)
            spec = SessionSpec(PRESETS["env1"], make_observer("Q-OBS-P"), seed=seed, run=run.index,
                               episodes=episodes, params=LearningParameters(shaping="policy"))  # fmt: skip
            assert np.array_equal(train_sessions([spec]).q[0], q)
        return len(runs)


def test_a_chunk_stored_first_by_another_process_is_dropped(app_client):
    create(app_client, _simulated(runs=1))
    db = app_client.app.state.db
    with db.read() as session:
        run_id = session.scalar(select(Run.id))
    first, second = _chunk_from(db, run_id, 50), _chunk_from(db, run_id, 50)  # the same snapshot, twice
    with db.transaction() as session:
        assert store_simulated_chunk(session, first, now=utcnow())
    with db.transaction() as session:
        assert not store_simulated_chunk(session, second, now=utcnow())
    with db.read() as session:
        assert session.scalar(select(Run.steps_trained).where(Run.id == run_id)) == 50
    while run_once(db):
        pass
    assert _check_bit_exact(db, seed=1, episodes=4) == 1


@pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)  # SQLite: one writer at a time
def test_a_chunk_another_process_is_storing_right_now_is_dropped_without_waiting(app_client):
    """PostgreSQL: every worker's training process trains the same runs; a store that finds
    the run's row locked by another one's store drops its chunk at once (it is stored on the
    event loop: waiting would stall the participants)."""
    create(app_client, _simulated(runs=1))
    db = app_client.app.state.db
    with db.read() as session:
        run_id = session.scalar(select(Run.id))
    first, second = _chunk_from(db, run_id, 50), _chunk_from(db, run_id, 50)
    with db.transaction() as other:  # another process's store, in the middle of its transaction
        assert store_simulated_chunk(other, first, now=utcnow())
        started = time.monotonic()
        with db.transaction() as session:
            assert not store_simulated_chunk(session, second, now=utcnow())
        assert time.monotonic() - started < 5  # far below the 15 s lock timeout it would wait
    with db.read() as session:
        assert session.scalar(select(Run.steps_trained).where(Run.id == run_id)) == 50
    while run_once(db):
        pass
    assert _check_bit_exact(db, seed=1, episodes=4) == 1


def test_a_chunk_of_a_paused_study_is_not_stored(app_client):
    create(app_client, _simulated(runs=1))
    db = app_client.app.state.db
    with db.read() as session:
        run_id = session.scalar(select(Run.id))
    chunk = _chunk_from(db, run_id, 20)
    assert app_client.post("/api/v1/admin/studies/sim/pause", headers=ADMIN).status_code == 200
    with db.transaction() as session:
        assert not store_simulated_chunk(session, chunk, now=utcnow())
    assert app_client.post("/api/v1/admin/studies/sim/resume", headers=ADMIN).status_code == 200
    while run_once(db):
        pass
    assert _check_bit_exact(db, seed=1, episodes=4) == 1


def _niced_children(pid: int) -> list[int]:
    """Processes descended from ``pid`` running at nice 19 (the training process)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == os.getpgid(pid) and int(fields[16]) == 19:
            found.append(int(entry.name))
    return found


def _bit_exact_runs_at(url: str, *, episodes: int) -> int:
    db = Database(url)
    try:
        return _check_bit_exact(db, seed=1, episodes=episodes)
    finally:
        db.dispose()


def _once_every_run_has_started(server: Server) -> list[dict]:
    """The study "sim"'s runs once each has stored a chunk (the first pass at nice 19 on busy
    cores may take minutes: no first step for 300 s fails)."""
    started = wait_for_runs(server, "sim", until=lambda runs: all(r["steps_trained"] > 0 for r in runs), stalled_after=300)
    return list(started["runs"])


def _log_of_a_graceful_sigterm(server: Server) -> str:
    """SIGTERM to the server's process group (as a service manager or Ctrl-C sends it); its
    stderr once it ended by itself."""
    assert server.proc is not None
    os.killpg(server.proc.pid, signal.SIGTERM)
    # uvicorn ends by re-raising the SIGTERM it handled: -15 is a graceful end
    assert server.proc.wait(timeout=20) == -signal.SIGTERM
    assert server.proc.stderr is not None
    return server.proc.stderr.read().decode()


def _serving_a_simulated_study(url: str, *, runs: int, episodes: int) -> Server:
    """A started `legibility serve` on ``url`` with the study "sim" created."""
    server = Server(url, free_port())
    server.start()
    try:
        created = httpx.post(f"{server.base}/api/v1/admin/studies", headers=ADMIN, timeout=60,
                             json=_simulated(runs=runs, episodes=episodes))  # fmt: skip
        assert created.status_code == 201, created.text
    except BaseException:
        server.stop()
        raise
    return server


def test_the_server_trains_simulated_runs_in_a_low_priority_process_that_can_die(tmp_path):
    url = f"sqlite:///{tmp_path / 'sim.sqlite'}"
    server = _serving_a_simulated_study(url, runs=4, episodes=400)
    try:
        people = httpx.post(f"{server.base}/api/v1/admin/studies", headers=ADMIN, timeout=60,
                            json=learning_config("people", conditions=[{"observer": "human", "runs": 1}]))  # fmt: skip
        assert people.status_code == 201
        with httpx.Client(base_url=server.base, timeout=30) as client:
            p = Participant(client, "people")
            assert p.answer(p.task()).status_code == 200  # answered while the runs train
            trainers: list[int] = []

            def kill_the_first_trainer() -> None:
                assert server.proc is not None
                if not trainers and (found := _niced_children(server.proc.pid)):
                    trainers.extend(found)
                    os.kill(found[0], signal.SIGKILL)  # a training process killed mid-way: another one carries on

            wait_for_runs(server, "sim", each_poll=kill_the_first_trainer)
        assert trainers, "no low-priority training process was seen"
    finally:
        server.stop()
    assert _bit_exact_runs_at(url, episodes=400) == 4


def test_a_server_stopped_while_it_stores_chunks_exits_cleanly_and_the_next_one_finishes_the_runs(tmp_path):
    """The chunks are stored on the event loop while the worker thread waits for each: a
    SIGTERM mid-training lets the loop store the chunk in hand, the worker stop, and the
    process end its lifespan by itself; the next server
    resumes exactly where the stored chunks end."""
    url = f"sqlite:///{tmp_path / 'sim.sqlite'}"
    server = _serving_a_simulated_study(url, runs=3, episodes=1500)
    try:
        runs = _once_every_run_has_started(server)
        assert all(r["status"] != "done" for r in runs), "the runs finished before the server could be stopped"
        log = _log_of_a_graceful_sigterm(server)
        # nor a training process killed by the signal, nor one left for the resource tracker
        assert "did not stop" not in log and "ended abruptly" not in log and "leaked" not in log, log
    finally:
        server.stop()
    db = Database(url)
    try:
        with db.read() as session:
            partway = session.scalars(select(Run.steps_trained).order_by(Run.id)).all()
    finally:
        db.dispose()
    assert all(steps > 0 for steps in partway)
    again = Server(url, free_port())
    again.start()
    try:
        wait_for_runs(again, "sim")
    finally:
        again.stop()
    assert _bit_exact_runs_at(url, episodes=1500) == 3


def _niced_processes_of(parent: int) -> list[int]:
    """Children of ``parent`` running at nice 19."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split() if entry.name.isdigit() else []
        except OSError:
            continue
        if fields and int(fields[1]) == parent and int(fields[16]) == 19:
            found.append(int(entry.name))
    return found


def test_a_training_process_that_cannot_finish_its_pass_is_killed_at_shutdown(tmp_path):
    """At nice 19 on busy cores a pass can take a minute, and the training process ignores
    SIGINT/SIGTERM: the shutdown gives it the grace time, then kills it (here it is stopped
    with SIGSTOP mid-pass, the extreme of starved)."""
    from server.runs.worker import BackgroundWorker
    from server.studies.configs_schema import LearningStudyConfig
    from server.studies.service import create_study

    url = f"sqlite:///{tmp_path / 'starved.sqlite'}"
    upgrade(url)
    db = Database(url)
    with db.transaction() as session:
        create_study(session, config=LearningStudyConfig.model_validate(_simulated(runs=6, episodes=3000)),
                     now=utcnow())  # fmt: skip
    background = BackgroundWorker(db, interval=0.05)
    try:
        background.start()
        deadline = time.monotonic() + 60
        while not (trainers := _niced_processes_of(os.getpid())) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert trainers, "no training process started"
        while time.monotonic() < deadline:  # a pass in hand: some chunks stored, more to come
            with db.read() as session:
                if session.scalars(select(Run.steps_trained)).first():
                    break
            time.sleep(0.05)
        os.kill(trainers[0], signal.SIGSTOP)
        started = time.monotonic()
        background.stop()
        took = time.monotonic() - started
    finally:
        for pid in _niced_processes_of(os.getpid()):
            os.kill(pid, signal.SIGKILL)
        db.dispose()
    assert BackgroundWorker.TRAINER_GRACE_SECONDS <= took < BackgroundWorker.TRAINER_GRACE_SECONDS + 8, took
    assert not Path(f"/proc/{trainers[0]}").exists()  # killed and reaped


def test_on_postgresql_a_server_stopped_mid_training_ends_its_training_process_cleanly():
    """uvicorn ends by re-raising the SIGTERM it handled, so nothing is cleaned up after the
    lifespan: the training pool must be wholly shut down by then (its manager thread joined),
    or the resource tracker reports the pool's semaphores as leaked."""
    with postgres_server(workers=1, suite="the training process's shutdown") as server:
        created = httpx.post(f"{server.base}/api/v1/admin/studies", headers=ADMIN, timeout=60,
                             json=_simulated(runs=6, episodes=3000))  # fmt: skip
        assert created.status_code == 201, created.text
        _once_every_run_has_started(server)
        time.sleep(2.0)  # well into the training
        log = _log_of_a_graceful_sigterm(server)
    assert "leaked" not in log and "ended abruptly" not in log and "did not stop" not in log, log
