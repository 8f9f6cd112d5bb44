"""The event-driven learning loop.

A run is a :class:`~legibility.learner.StepLearner` stored as JSON. A human
run waits at one step until that step's snippet is resolved; resolving it
applies the Q-update, lets the fallback observer answer the steps people do
not judge, and publishes the next snippet, all in the caller's transaction.
Simulated runs are trained with their model observer outside any
transaction (in the background worker's own process, see server.runs.worker), a
bounded number of steps at a time, each chunk stored in one short
transaction onto exactly the state it started from.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, bindparam, exists, func, insert, or_, select, update
from sqlalchemy.orm import Session, aliased

from legibility.environment import Environment
from legibility.learner import Snippet as LearnerSnippet
from legibility.learner import StepLearner
from legibility.observers import Observer, ObserverName, make_observer
from legibility.parameters import LearningParameters
from legibility.planning import is_readable_prefix
from server.db import table_of
from server.enums import AssignmentStatus, RunStatus, SnippetKind, SnippetStatus, StudyState
from server.models import Assignment, Condition, Episode, Feedback, ModelVersion, Run, Snippet, Study, utcnow
from server.studies.schemas import HumanFeedbackPolicy, LearningStudyConfig, condition_name, study_config

#: Steps of a simulated run computed at a time and stored in one (short) transaction.
SIMULATED_STEPS_PER_TRANSACTION = 1_000


def prefix_key(env: Environment, cells: list[Any]) -> str:
    """Identifies a prefix in an environment, for reusing earlier guesses."""
    text = json.dumps([env.to_dict(), [list(c) for c in cells]], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def create_runs(session: Session, *, study: Study, config: LearningStudyConfig) -> None:
    """The conditions and runs of a new learning study; human runs publish their first snippet.

    Run ``i`` of every condition uses random stream ``(seed, i)``, so conditions
    are compared on common random numbers (same initial Q-tables).
    """
    env = config.env()
    now = utcnow()
    for condition_config in config.conditions:
        params = config.condition_parameters(condition_config)
        condition = Condition(
            study_id=study.id,
            name=condition_name(condition_config),
            observer=condition_config.observer,
            runs=condition_config.runs,
        )
        session.add(condition)
        session.flush()
        human = condition.observer == ObserverName.HUMAN
        # learned runs are trained in rounds by the background worker (server.runs.learned)
        learned = human and config.condition_policy(condition_config).strategy == "learned"
        for index in range(condition_config.runs):
            learner = StepLearner(env, seed=config.seed, run=index, episodes=config.episodes, params=params)
            run = Run(
                study_id=study.id,
                condition_id=condition.id,
                index=index,
                seed=config.seed,
                status="learning" if learned else "waiting" if human else "running",
                state=learner.to_json(),
            )
            session.add(run)
            session.flush()
            if human and not learned:
                advance(session, run=run, learner=learner, observer=ObserverName.HUMAN, config=config, now=now)


@dataclass(frozen=True)
class RunRef:
    """What advancing a run needs of its row (read with a Core statement, not as an object)."""

    id: int
    study_id: int


@dataclass(frozen=True)
class ObserverAnswer:
    """An observer's answer to one step's prefix: the O-hat the Q-update uses and where it came
    from (``participant``, or ``model:<name>``; a person's answer names its snippet and guesses).
    ``o_hat_here`` is a model observer's value of the cell the step leaves (potential shaping)."""

    o_hat: float
    source: str
    snippet_id: int | None = None
    guesses: int = 0
    o_hat_here: float | None = None


def advance(
    session: Session,
    *,
    run: Run | RunRef,
    learner: StepLearner,
    observer: str,
    config: LearningStudyConfig,
    now: datetime,
    max_steps: int | None = None,
) -> None:
    """Advance a run until it needs a person, has taken ``max_steps`` steps, or is done.

    The run row is written with one Core UPDATE (any ``Run`` object passed is not refreshed).
    """
    rows = StepRows()
    waiting: int | None = None
    if observer == "human":
        waiting = _advance_human(session, run=run, learner=learner, config=config, now=now, rows=rows)
    else:
        model = make_observer(observer, sigma=config.parameters.sigma)
        train_with_model(run.id, learner, model=model, max_steps=max_steps, rows=rows)
    rows.insert(session)
    values = _progress_values(learner, now=now)
    if waiting is not None:
        values.update(status="waiting", waiting_snippet_id=waiting)
    session.connection().execute(_UPDATE_RUN.values(**values), {"run_id": run.id})


def _advance_human(
    session: Session, *, run: Run | RunRef, learner: StepLearner, config: LearningStudyConfig, now: datetime,
    rows: StepRows,
) -> int | None:  # fmt: skip
    """Steps the fallback observer answers (or earlier guesses on the same prefix), up to
    the next snippet people judge, which is published: its id (None once the run is done)."""
    policy = config.human_feedback
    fallback = make_observer(policy.fallback_observer, sigma=config.parameters.sigma)
    while not learner.done:
        snippet = learner.propose()
        assert snippet is not None
        # people see only readable prefixes (short, moving, not ending on a goal, which would give
        # the answer away); the fallback observer answers the others and the feedback row says so
        if policy.judges(snippet.episode, snippet.steps) and is_readable_prefix(
            learner.env, snippet.indices, max_snippet_cells=policy.max_snippet_cells
        ):
            key = prefix_key(learner.env, list(snippet.cells))
            earlier = (
                _reusable(session, study_id=run.study_id, key=key)
                if policy.reuse_identical_prefixes
                else None
            )
            if earlier is None:
                return _publish(session, run=run, snippet=snippet, env=learner.env, key=key, policy=policy, now=now)
            answer = ObserverAnswer(earlier.o_hat or 0.0, "participant", snippet_id=earlier.id, guesses=earlier.guesses)
            _apply(run.id, learner, answer=answer, rows=rows)
        else:
            o_hat = learner.model_feedback(fallback)
            _apply(run.id, learner, answer=ObserverAnswer(o_hat, f"model:{fallback.name}"), rows=rows)
    return None


def train_with_model(
    run_id: int, learner: StepLearner, *, model: Observer, max_steps: int | None, rows: StepRows
) -> None:
    """A simulated run's steps: pure computation, no database (it runs outside any transaction)."""
    potential = learner.params.shaping == "potential"
    taken = 0
    while not learner.done and (max_steps is None or taken < max_steps):
        here = learner.state_feedback(model) if potential else None
        answer = ObserverAnswer(learner.model_feedback(model), f"model:{model.name}", o_hat_here=here)
        _apply(run_id, learner, answer=answer, rows=rows)
        taken += 1


_UPDATE_RUN = update(table_of(Run)).where(table_of(Run).c.id == bindparam("run_id"))


def _progress_values(learner: StepLearner, *, now: datetime) -> dict[str, Any]:
    """The run row's columns after these steps (and its final greedy rollout once done)."""
    values: dict[str, Any] = {
        "state": learner.to_json(), "episode": learner.episode, "step": learner.step,
        "steps_trained": learner.steps_trained, "updated_at": now,
    }  # fmt: skip
    if learner.done:
        rollout = learner.greedy()
        values.update(
            status="done", waiting_snippet_id=None, final_trajectory=[list(c) for c in rollout.cells],
            final_reached=rollout.reached, final_legibility=rollout.legibility,
        )  # fmt: skip
    return values


@dataclass
class StepRows:
    """The feedback rows and finished episodes of some steps, inserted in one go."""

    feedback: list[dict[str, Any]] = field(default_factory=list)
    episodes: list[dict[str, Any]] = field(default_factory=list)

    def insert(self, session: Session) -> None:
        # Core inserts on the session's connection: the ORM's bulk path costs more than the rows
        connection = session.connection()
        if self.feedback:
            connection.execute(_INSERT_FEEDBACK, self.feedback)
        if self.episodes:
            connection.execute(_INSERT_EPISODE, self.episodes)


_INSERT_FEEDBACK = insert(table_of(Feedback))
_INSERT_EPISODE = insert(table_of(Episode))
_INSERT_SNIPPET = insert(table_of(Snippet)).returning(table_of(Snippet).c.id)


_REUSABLE = (
    select(Snippet.id, Snippet.o_hat, Snippet.guesses)
    .where(
        Snippet.study_id == bindparam("study_id"),
        Snippet.kind == SnippetKind.LEARNING,
        Snippet.prefix_key == bindparam("key"),
        Snippet.status == SnippetStatus.RESOLVED,
        # a withdrawn participant's guesses train nothing new: the prefix is judged afresh
        Snippet.withdrawn_guesses == 0,
    )
    .order_by(Snippet.id)
    .limit(1)
)
_LOCK_RUN = (
    select(Run)
    .where(Run.id == bindparam("run_id"))
    .with_for_update()
    .execution_options(populate_existing=True)
)


_LOCK_WAITING_RUN = (
    select(Run.id, Run.study_id, Run.waiting_snippet_id, Run.state).where(Run.id == bindparam("run_id")).with_for_update()
)


def _reusable(session: Session, *, study_id: int, key: str) -> Any:
    """An earlier snippet of this study with the same prefix that people resolved (id, o_hat, guesses)."""
    return session.connection().execute(_REUSABLE, {"study_id": study_id, "key": key}).first()


def _publish(
    session: Session,
    *,
    run: Run | RunRef,
    snippet: LearnerSnippet,
    env: Environment,
    key: str,
    policy: HumanFeedbackPolicy,
    now: datetime,
) -> int:
    """Publish the snippet people judge next; its id."""
    return int(session.connection().execute(_INSERT_SNIPPET, {
        "study_id": run.study_id, "run_id": run.id, "kind": "learning", "mode": "prefix", "position": 0,
        "episode": snippet.episode, "step": snippet.steps, "cells": [list(c) for c in snippet.cells],
        "prefix_key": key, "target_goal": env.target, "guesses_needed": policy.guesses_per_snippet,
        "guesses": 0, "target_guesses": 0, "status": "open", "withdrawn_guesses": 0, "created_at": now,
        "deadline_at": now + timedelta(seconds=policy.deadline_seconds) if policy.deadline_seconds else None,
    }).scalar_one())  # fmt: skip


def _apply(run_id: int, learner: StepLearner, *, answer: ObserverAnswer, rows: StepRows) -> None:
    """One Q-update, its feedback row, and the episode record when the episode ends."""
    snippet = learner.propose()
    assert snippet is not None
    seq = learner.steps_trained
    outcome = learner.feedback(answer.o_hat, o_hat_here=answer.o_hat_here)
    rows.feedback.append(
        {
            "run_id": run_id,
            "seq": seq,
            "episode": snippet.episode,
            "step": snippet.steps,
            "o_hat": float(answer.o_hat),
            "source": answer.source,
            "snippet_id": answer.snippet_id,
            "guesses": answer.guesses,
        }
    )
    if outcome.terminated or outcome.truncated:
        rollout = learner.greedy()
        rows.episodes.append(
            {
                "run_id": run_id,
                "episode": outcome.episode,
                "trajectory": [list(c) for c in snippet.cells],
                "length": snippet.steps,
                "terminated": outcome.terminated,
                "greedy_trajectory": [list(c) for c in rollout.cells],
                "greedy_reached": rollout.reached,
                "greedy_legibility": rollout.legibility,
                "finished_at": utcnow(),
            }
        )


def withdrawn_updates(session: Session, *, study_id: int) -> dict[int, int]:
    """Per run: updates that used guesses of participants who later withdrew. An every-step
    run counts its feedback rows; a learned run, trained as a whole against one model version,
    counts that version's withdrawn guesses."""
    out: dict[int, int] = dict(
        session.execute(
            select(Feedback.run_id, func.count())
            .join(Run, Run.id == Feedback.run_id)
            .where(Run.study_id == study_id, Feedback.withdrawn_guesses > 0)
            .group_by(Feedback.run_id)
        ).all()
    )
    for run_id, withdrawn in session.execute(
        select(Run.id, ModelVersion.withdrawn_guesses)
        .join(ModelVersion, ModelVersion.id == Run.model_version_id)
        .where(Run.study_id == study_id, ModelVersion.withdrawn_guesses > 0)
    ).all():
        out[run_id] = out.get(run_id, 0) + withdrawn
    return out


# ------------------------------------------------------------------ leases
def lease_active(now: Any) -> Any:
    """An assignment still leased at ``now`` (a value or a bind parameter)."""
    return and_(Assignment.status == AssignmentStatus.LEASED, Assignment.expires_at > now)


def not_seen_by(participant_id: Any) -> Any:
    """A snippet this participant was never given, nor (a learned query) another query of its
    condition about the same cell: a later model version may ask about a cell again, of others."""
    asked = aliased(Snippet)
    same_cell = exists().where(
        Assignment.participant_id == participant_id,
        Assignment.snippet_id == asked.id,
        asked.condition_id == Snippet.condition_id,
        asked.query_cell == Snippet.query_cell,
    )
    given = exists().where(Assignment.snippet_id == Snippet.id, Assignment.participant_id == participant_id)
    return and_(~given, or_(Snippet.query_cell.is_(None), ~same_cell))


def active_leases(now: Any) -> Any:
    """Per snippet: how many leases on it are still running."""
    return (
        select(func.count())
        .select_from(Assignment)
        .where(Assignment.snippet_id == Snippet.id, lease_active(now))
        .scalar_subquery()
    )



def load_learning_config(study: Study) -> LearningStudyConfig:
    config = study_config(study)
    assert isinstance(config, LearningStudyConfig)
    return config


def lock_run(session: Session, run_id: int) -> Run | None:
    """The run row, locked for this transaction (PostgreSQL; SQLite holds the write lock already)."""
    return session.scalars(_LOCK_RUN, {"run_id": run_id}).first()


def resolve_snippet(session: Session, *, snippet: Snippet, now: datetime) -> None:
    """Resolve a snippet: its O-hat is the share of guesses that named the target
    (a snippet without guesses falls back); a learning snippet's run then advances."""
    if snippet.status != SnippetStatus.OPEN:
        return
    snippet.resolved_at = now
    if snippet.guesses > 0:
        snippet.status = SnippetStatus.RESOLVED
        snippet.o_hat = snippet.target_guesses / snippet.guesses
    else:
        snippet.status = SnippetStatus.FALLBACK
    if snippet.kind != SnippetKind.LEARNING or snippet.run_id is None:
        return
    locked = session.connection().execute(_LOCK_WAITING_RUN, {"run_id": snippet.run_id}).first()
    if locked is None or locked.waiting_snippet_id != snippet.id:
        return
    run = RunRef(id=locked.id, study_id=locked.study_id)
    study = session.get(Study, run.study_id)
    assert study is not None
    config = load_learning_config(study)
    learner = StepLearner.from_json(locked.state)
    if snippet.status == SnippetStatus.RESOLVED:
        assert snippet.o_hat is not None
        o_hat, source, guesses = snippet.o_hat, "participant", snippet.guesses
    else:
        fallback = make_observer(config.human_feedback.fallback_observer, sigma=config.parameters.sigma)
        o_hat, source, guesses = learner.model_feedback(fallback), f"model:{fallback.name}", 0
    rows = StepRows()
    _apply(run.id, learner, answer=ObserverAnswer(o_hat, source, snippet_id=snippet.id, guesses=guesses), rows=rows)
    rows.insert(session)
    # advance() points waiting_snippet_id at the next snippet (or clears it when done)
    advance(session, run=run, learner=learner, observer=ObserverName.HUMAN, config=config, now=now)


@dataclass(frozen=True)
class SimulatedChunk:
    """Steps of a simulated run computed outside any transaction, and what they start from."""

    run_id: int
    steps_before: int
    """``steps_trained`` of the run when it was read: the chunk is stored only onto that."""
    state: str
    episode: int
    step: int
    steps_trained: int
    done: bool
    rows: StepRows
    final: dict[str, Any] | None = None


def read_simulated_run(session: Session, *, run_id: int) -> tuple[str, str, dict[str, Any], int] | None:
    """What training a simulated run needs (state, observer, study config, steps so far); None if
    it is not running or its study is not active."""
    found = session.execute(
        select(Run.state, Condition.observer, Study.config, Run.steps_trained)
        .join(Condition, Condition.id == Run.condition_id)
        .join(Study, Study.id == Run.study_id)
        .where(Run.id == run_id, Run.status == RunStatus.RUNNING, Study.status == StudyState.ACTIVE)
    ).first()
    return None if found is None else (found[0], found[1], found[2], found[3])


def train_simulated_chunk(
    run_id: int, state: str, *, observer: str, config: dict[str, Any], steps_before: int, max_steps: int
) -> SimulatedChunk:
    """Up to ``max_steps`` steps of a simulated run, from its stored state; no database."""
    parsed = LearningStudyConfig.model_validate(config)
    learner = StepLearner.from_json(state)
    rows = StepRows()
    model = make_observer(observer, sigma=parsed.parameters.sigma)
    train_with_model(run_id, learner, model=model, max_steps=max_steps, rows=rows)
    final = None
    if learner.done:
        rollout = learner.greedy()
        final = {"final_trajectory": [list(c) for c in rollout.cells], "final_reached": rollout.reached,
                 "final_legibility": rollout.legibility}  # fmt: skip
    return SimulatedChunk(
        run_id=run_id, steps_before=steps_before, state=learner.to_json(), episode=learner.episode,
        step=learner.step, steps_trained=learner.steps_trained, done=learner.done, rows=rows, final=final,
    )  # fmt: skip


def store_simulated_chunk(session: Session, chunk: SimulatedChunk, *, now: datetime) -> bool:
    """Store a computed chunk, in a short transaction; False (nothing written) if the run moved
    on meanwhile (another process stored the same steps) or its study was paused."""
    run = lock_run(session, chunk.run_id)
    if run is None or run.status != RunStatus.RUNNING or run.steps_trained != chunk.steps_before:
        return False
    if session.scalar(select(Study.status).where(Study.id == run.study_id)) != "active":
        return False
    chunk.rows.insert(session)
    run.state, run.updated_at = chunk.state, now
    run.episode, run.step, run.steps_trained = chunk.episode, chunk.step, chunk.steps_trained
    if chunk.done:
        assert chunk.final is not None
        run.status, run.waiting_snippet_id = RunStatus.DONE, None
        run.final_trajectory = chunk.final["final_trajectory"]
        run.final_reached = chunk.final["final_reached"]
        run.final_legibility = chunk.final["final_legibility"]
    return True


def replay_feedback(state: dict[str, Any], o_hats: list[float]) -> StepLearner:
    """A fresh learner for the run that ``state`` describes, fed the stored O-hats in order.

    Analysis and tests use it to check a run against its stored feedback.
    """
    learner = StepLearner(
        Environment.from_dict(state["env"]),
        seed=state["seed"],
        run=state["run"],
        episodes=state["episodes"],
        params=LearningParameters.from_dict(state["params"]),
    )
    for o_hat in o_hats:
        learner.feedback(o_hat)
    return learner
