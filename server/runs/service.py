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
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from functools import lru_cache
from itertools import groupby
from typing import Any, NamedTuple, Protocol

from sqlalchemy import and_, func, select
from sqlalchemy.orm import Session

from legibility.environment import N_ACTIONS, Environment
from legibility.human_model import snippet_label, target_guesses_of
from legibility.learner import GreedyRollout, StepLearner, StepRecord
from legibility.learner import Snippet as LearnerSnippet
from legibility.observers import Observer, ObserverName, make_observer
from legibility.parameters import LearningParameters, Shaping
from legibility.workspace import cached_learning_environment
from server.driver import Driver, InsertRows, Sql, placeholders, sql_literal
from server.enums import AssignmentStatus, RunStatus, SnippetKind, SnippetMode, SnippetStatus, StudyState
from server.models import Assignment, Condition, Feedback, ModelVersion, Run, Snippet, Study, utcnow
from server.runs.learners import LEARNERS, database_of
from server.studies.configs import learning_config_of
from server.studies.configs_schema import HumanFeedbackPolicy, LearningStudyConfig, condition_name

#: Steps of a simulated run computed at a time and stored in one transaction: short enough
#: that participants waiting on the write lock meanwhile do not notice (a few milliseconds).
SIMULATED_STEPS_PER_TRANSACTION = 250


def prefix_key(env: Environment, cells: Sequence[Sequence[int]]) -> str:
    """Identifies a prefix in an environment, for reusing earlier guesses: the SHA-256 of
    ``[env, cells]`` as sorted, compact JSON (the environment's part is written once)."""
    return _prefix_hash(env, ",".join([f"[{int(row)},{int(col)}]" for row, col in cells]))


def prefix_key_of_indices(env: Environment, indices: Sequence[int]) -> str:
    """``prefix_key`` of the cells at these local indices (a learner's snippet), from each
    cell's JSON written once per environment."""
    compact = _cell_json(env)[0]
    return _prefix_hash(env, ",".join([compact[i] for i in indices]))


def cells_json(env: Environment, indices: Sequence[int]) -> str:
    """``json.dumps`` of the cells at these local indices as ``[row, col]`` lists, as the ORM
    writes a JSON column (a snippet's ``cells``), from each cell's JSON written once."""
    spaced = _cell_json(env)[1]
    return f"[{', '.join([spaced[i] for i in indices])}]"


def _prefix_hash(env: Environment, cells: str) -> str:
    """The key of the compact JSON of a prefix's cells, ``[r,c],[r,c],...``."""
    return hashlib.sha256(f"[{_environment_json(env)},[{cells}]]".encode()).hexdigest()


@lru_cache(maxsize=256)
def _environment_json(env: Environment) -> str:
    return json.dumps(env.to_dict(), sort_keys=True, separators=(",", ":"))


@lru_cache(maxsize=256)
def _cell_json(env: Environment) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Each cell's JSON by local index: compact (``prefix_key``) and as ``json.dumps`` writes it."""
    cells = [env.cell(index) for index in range(env.n_cells)]
    return tuple(f"[{r},{c}]" for r, c in cells), tuple(json.dumps([r, c]) for r, c in cells)


@lru_cache(maxsize=64)
def model_observer(name: str, *, sigma: float) -> Observer:
    """``make_observer``, one instance per name and sigma: the paper's observers hold nothing
    that changes, and a learner kept between answers (server.runs.learners) keeps the O-hat
    source it found for an instance instead of looking it up again."""
    return make_observer(name, sigma=sigma)


class NewRun(NamedTuple):
    learner: StepLearner
    state: str
    """Its initial state (``learner.to_json()``)."""


def build_learners(config: LearningStudyConfig) -> list[list[NewRun]]:
    """Each condition's new learners and their initial states: pure computation (a big grid's
    tables and Q-tables take seconds), done before the transaction that stores them, so no
    participant waits on it (the SQLite write lock, or a PostgreSQL study's join lock).

    Run ``i`` of every condition uses random stream ``(seed, i)``, so conditions
    are compared on common random numbers (same initial Q-tables).
    """
    env = config.env()
    if env.n_actions != N_ACTIONS:  # a plane's lattice: its edges' integrals (seconds on a fine one),
        env.edge_integrals  # type: ignore[attr-defined]  # noqa: B018  (read by every lambda: here, not in an answer)
    out = []
    for condition_config in config.conditions:
        params = config.condition_parameters(condition_config)
        learners = [
            StepLearner(env, seed=config.seed, run=index, episodes=config.episodes, params=params)
            for index in range(condition_config.runs)
        ]
        out.append([NewRun(learner, learner.to_json()) for learner in learners])
    return out


def create_runs(
    session: Session, *, study: Study, config: LearningStudyConfig, learners: list[list[NewRun]] | None = None
) -> None:
    """The conditions and runs of a new learning study (``learners``: ``build_learners``'s,
    built here if not given); human runs publish their first snippet."""
    now = utcnow()
    built = build_learners(config) if learners is None else learners
    for condition, new_runs in zip(create_conditions(session, study=study, config=config), built, strict=True):
        store_new_runs(session, study_id=study.id, config=config, condition=condition,
                       runs=list(enumerate(new_runs)), now=now)  # fmt: skip


def create_conditions(session: Session, *, study: Study, config: LearningStudyConfig) -> list[int]:
    """The conditions of a new learning study (without their runs): their ids, in config order."""
    ids = []
    for condition_config in config.conditions:
        condition = Condition(
            study_id=study.id,
            name=condition_name(condition_config),
            observer=condition_config.observer,
            runs=condition_config.runs,
        )
        session.add(condition)
        session.flush()
        ids.append(condition.id)
    return ids


def store_new_runs(
    session: Session, *, study_id: int, config: LearningStudyConfig, condition: int,
    runs: list[tuple[int, NewRun]], now: datetime,
) -> None:  # fmt: skip
    """These runs (by index) of a new study's condition; human runs publish their first snippet."""
    condition_config = config.conditions[
        [c.id for c in session.scalars(select(Condition).where(Condition.study_id == study_id).order_by(Condition.id))]
        .index(condition)
    ]  # fmt: skip
    human = condition_config.observer == ObserverName.HUMAN
    # learned runs are trained in rounds by the background worker (server.runs.learned)
    learned = human and config.condition_policy(condition_config).strategy == "learned"
    for index, (learner, state) in runs:
        run = Run(
            study_id=study_id,
            condition_id=condition,
            index=index,
            seed=config.seed,
            status=RunStatus.LEARNING if learned else RunStatus.WAITING if human else RunStatus.RUNNING,
            state=state,
        )
        session.add(run)
        session.flush()
        if human and not learned:
            state = advance(
                session, run=run, learner=learner, observer=ObserverName.HUMAN, config=config, now=now
            )
            _keep(session, run_id=run.id, state=state, learner=learner)


class RunRef(NamedTuple):  # these are tuples, not frozen dataclasses: made on every answer
    """What advancing a run needs of its row (read with a Core statement, not as an object)."""

    id: int
    study_id: int


class ObserverAnswer(NamedTuple):
    """An observer's answer to one step's prefix: the O-hat the Q-update uses and where it came
    from (``participant``, or ``model:<name>``; a person's answer names its snippet and guesses)."""

    o_hat: float
    source: str
    snippet_id: int | None = None
    guesses: int = 0
    label: int | None = None
    """Policy shaping: the step's labels (a model's: whether O-hat rises along the step); None
    for people, whose guesses label it (``snippet_label``)."""


def advance(
    session: Session,
    *,
    run: Run | RunRef,
    learner: StepLearner,
    observer: str,
    config: LearningStudyConfig,
    now: datetime,
    max_steps: int | None = None,
    rows: StepRows | None = None,
) -> str:
    """Advance a run until it needs a person, has taken ``max_steps`` steps, or is done; the
    state text stored.

    ``rows`` (the steps taken just before, not yet stored) are inserted with these. The run
    row is written with one UPDATE (any ``Run`` object passed is not refreshed).
    """
    rows = rows or StepRows()
    waiting: int | None = None
    driver = Driver.of(session)
    if observer == "human":
        waiting = _advance_human(driver, run=run, learner=learner, config=config, now=now, rows=rows)
    else:
        model = model_observer(observer, sigma=config.parameters.sigma)
        train_with_model(run.id, learner, model=model, max_steps=max_steps, rows=rows)
    rows.insert(driver)
    return store_progress(driver, run_id=run.id, learner=learner, waiting=waiting, now=now)


def _advance_human(
    driver: Driver, *, run: Run | RunRef, learner: StepLearner, config: LearningStudyConfig, now: datetime,
    rows: StepRows,
) -> int | None:  # fmt: skip
    """Steps the fallback observer answers (or earlier guesses on the same prefix), up to
    the next snippet people judge, which is published: its id (None once the run is done)."""
    policy = config.human_feedback
    fallback = model_observer(policy.fallback_observer, sigma=config.parameters.sigma)
    env = learner.env
    # people see only readable prefixes (short, moving, not ending on a goal, which would give
    # the answer away); the fallback observer answers the others and the feedback row says so
    judged = policy.judged_steps_of(env)
    while True:
        rows.add(
            run.id,
            learner.advance_with_model(fallback, stop_at=judged),
            source=f"model:{fallback.name}",
            env=env,
        )
        snippet = learner.propose()
        if snippet is None:
            return None
        key = prefix_key_of_indices(env, snippet.indices)
        values = _snippet_values(driver, run=run, snippet=snippet, env=env, key=key, policy=policy, now=now)
        if not policy.reuse_identical_prefixes:
            return driver.insert_id(_INSERT_SNIPPET, values)
        if not driver.postgres:  # published in one statement, unless an earlier snippet is reusable
            published = driver.insert_id_if(_INSERT_SNIPPET_UNLESS_REUSABLE, values)
            if published is not None:
                return published
        earlier = driver.one(_REUSABLE, {"study_id": run.study_id, "prefix_key": key})
        if earlier is None:
            return driver.insert_id(_INSERT_SNIPPET, values)
        earlier_id, earlier_o_hat, earlier_guesses = earlier
        answer = ObserverAnswer(
            earlier_o_hat or 0.0, "participant", snippet_id=earlier_id, guesses=earlier_guesses
        )
        _apply(run.id, learner, answer=answer, rows=rows)


def train_with_model(
    run_id: int, learner: StepLearner, *, model: Observer, max_steps: int | None, rows: StepRows
) -> None:
    """A simulated run's steps: pure computation, no database (it runs outside any transaction)."""
    rows.add(
        run_id,
        learner.advance_with_model(model, max_steps=max_steps),
        source=f"model:{model.name}",
        env=learner.env,
    )


_RUN_STEPS = (
    "state = :state, episode = :episode, step = :step, steps_trained = :steps_trained, updated_at = :now"
)
_RUN_PROGRESS = Sql(f"UPDATE runs SET {_RUN_STEPS} WHERE id = :run_id")
_RUN_WAITING = Sql(
    f"UPDATE runs SET {_RUN_STEPS}, status = {sql_literal(RunStatus.WAITING)}, waiting_snippet_id = :waiting"
    " WHERE id = :run_id"
)
_RUN_DONE = Sql(f"""
    UPDATE runs SET {_RUN_STEPS}, status = {sql_literal(RunStatus.DONE)}, waiting_snippet_id = NULL,
        final_trajectory = :final_trajectory,
        final_reached = :final_reached, final_legibility = :final_legibility
    WHERE id = :run_id""")  # fmt: skip


def store_progress(
    driver: Driver, *, run_id: int, learner: StepLearner, waiting: int | None, now: datetime
) -> str:
    """The run row after these steps: the learner's state, the snippet it waits for, or (done)
    its final greedy rollout; the state text stored."""
    state = learner.to_json()
    _write_run(
        driver, run_id=run_id, state=state, episode=learner.episode, step=learner.step,
        steps_trained=learner.steps_trained, waiting=waiting, final=learner.greedy() if learner.done else None, now=now,
    )  # fmt: skip
    return state


def _write_run(
    driver: Driver, *, run_id: int, state: str, episode: int, step: int, steps_trained: int, waiting: int | None,
    final: GreedyRollout | None, now: datetime,
) -> None:  # fmt: skip
    """The one UPDATE of a run row: its learner's state and progress, and the snippet it waits
    for, or (``final``: done) its final greedy rollout."""
    values: dict[str, Any] = {
        "run_id": run_id, "state": state, "episode": episode, "step": step, "steps_trained": steps_trained,
        "now": driver.time(now), "waiting": waiting,
    }  # fmt: skip
    if final is None:
        driver.run(_RUN_PROGRESS if waiting is None else _RUN_WAITING, values)
        return
    driver.run(_RUN_DONE, {
        **values, "final_trajectory": driver.json([list(c) for c in final.cells]),
        "final_reached": final.reached, "final_legibility": final.legibility,
    })  # fmt: skip


#: A feedback row, as a tuple in this order (``StepRows.feedback``). A model observer's row stops
#: after ``source``: it names no snippet and no guesses, which its statement writes as literals
#: (two values fewer to bind a row: a fallback stretch inserts many such rows).
_FEEDBACK_COLUMNS = ("run_id", "seq", "episode", "step", "o_hat", "source", "snippet_id", "guesses")
_MODEL_FEEDBACK_WIDTH = 6
_INSERT_FEEDBACK = InsertRows("feedback", _FEEDBACK_COLUMNS, fixed={"withdrawn_guesses": "0"})
_INSERT_MODEL_FEEDBACK = InsertRows(
    "feedback", _FEEDBACK_COLUMNS[:_MODEL_FEEDBACK_WIDTH],
    fixed={"snippet_id": "NULL", "guesses": "0", "withdrawn_guesses": "0"}, batch=64,
)  # fmt: skip
#: A finished episode's row, as a tuple in this order (``StepRows.episodes``; the trajectories
#: are JSON text already, ``finished_at`` is a datetime the driver binds when they are inserted).
_EPISODE_COLUMNS = (
    "run_id", "episode", "trajectory", "length", "terminated", "greedy_trajectory", "greedy_reached",
    "greedy_legibility", "finished_at",
)  # fmt: skip
_INSERT_EPISODE = InsertRows("episodes", _EPISODE_COLUMNS)


@dataclass
class StepRows:
    """The feedback rows and finished episodes of some steps, inserted in one go: tuples in the
    order of ``_FEEDBACK_COLUMNS`` (a model observer's without its last two) and
    ``_EPISODE_COLUMNS``, the values as SQLAlchemy binds them; the feedback rows in seq order."""

    feedback: list[tuple[Any, ...]] = field(default_factory=list)
    episodes: list[tuple[Any, ...]] = field(default_factory=list)

    def add(self, run_id: int, records: list[StepRecord], *, source: str, env: Environment) -> None:
        """The rows of steps a model observer answered (``StepLearner.advance_with_model``)."""
        # a StepRecord is the tuple (seq, episode, step, o_hat, end); its o_hat is a Python float
        self.feedback += [(run_id, seq, episode, step, o_hat, source) for seq, episode, step, o_hat, _ in records]
        for record in records:
            end = record.end
            if end is not None:
                self._episode(run_id, episode=record.episode, trajectory=cells_json(env, end.trajectory),
                              length=len(end.trajectory) - 1, terminated=end.terminated, greedy=end.greedy)  # fmt: skip

    def step(
        self, run_id: int, *, seq: int, episode: int, step: int, o_hat: float, source: str,
        snippet_id: int | None = None, guesses: int = 0,
    ) -> None:  # fmt: skip
        """The feedback row of one Q-update: the O-hat applied and where it came from."""
        if snippet_id is None and not guesses:
            self.feedback.append((run_id, seq, episode, step, float(o_hat), source))
        else:
            self.feedback.append((run_id, seq, episode, step, float(o_hat), source, snippet_id, guesses))

    def episode(
        self,
        run_id: int,
        *,
        episode: int,
        cells: Sequence[Sequence[int]],
        terminated: bool,
        greedy: GreedyRollout,
    ) -> None:
        """A finished training episode and the greedy rollout right after it."""
        self._episode(run_id, episode=episode, trajectory=Driver.json([list(c) for c in cells]), length=len(cells) - 1,
                      terminated=terminated, greedy=greedy)  # fmt: skip

    def _episode(
        self, run_id: int, *, episode: int, trajectory: str, length: int, terminated: bool, greedy: GreedyRollout
    ) -> None:
        """An episode's row, its trajectory's JSON given (``add`` writes it from the cell indices)."""
        self.episodes.append((
            run_id, episode, trajectory, length, terminated, Driver.json([list(c) for c in greedy.cells]),
            greedy.reached, greedy.legibility, utcnow(),
        ))  # fmt: skip

    def insert(self, driver: Driver) -> None:
        for width, stretch in groupby(self.feedback, key=len):  # each stretch of one width, in seq order
            driver.insert(_INSERT_MODEL_FEEDBACK if width == _MODEL_FEEDBACK_WIDTH else _INSERT_FEEDBACK, list(stretch))
        if self.episodes:
            driver.insert(_INSERT_EPISODE, [(*row[:-1], driver.time(row[-1])) for row in self.episodes])


_SNIPPET_COLUMNS = (
    "study_id", "run_id", "episode", "step", "cells", "prefix_key", "target_goal", "guesses_needed",
    "created_at", "deadline_at",
)  # fmt: skip
_NEW_SNIPPET = f"""
    INSERT INTO snippets ({', '.join(_SNIPPET_COLUMNS)}, kind, mode, position, guesses, target_guesses, status,
        withdrawn_guesses)"""  # fmt: skip
_NEW_SNIPPET_VALUES = f"""{placeholders(_SNIPPET_COLUMNS)}, {sql_literal(SnippetKind.LEARNING, SnippetMode.PREFIX)},
    0, 0, 0, {sql_literal(SnippetStatus.OPEN)}, 0"""  # fmt: skip
_INSERT_SNIPPET = Sql(f"{_NEW_SNIPPET} VALUES ({_NEW_SNIPPET_VALUES})", returning_id=True)

#: An earlier snippet of the study with the same prefix that people resolved. A withdrawn
#: participant's guesses train nothing new: such a prefix is judged afresh.
_REUSABLE_WHERE = f"""
    study_id = :study_id AND kind = {sql_literal(SnippetKind.LEARNING)} AND prefix_key = :prefix_key
        AND status = {sql_literal(SnippetStatus.RESOLVED)} AND withdrawn_guesses = 0"""  # fmt: skip
_REUSABLE = Sql(f"SELECT id, o_hat, guesses FROM snippets WHERE {_REUSABLE_WHERE} ORDER BY id LIMIT 1")
#: SQLite: the next snippet inserted unless ``_REUSABLE`` would find one (nothing inserted then),
#: one statement where most resolutions ran two; by the prefix's index, as ``_REUSABLE`` finds it
#: (left to itself SQLite reads every resolved snippet of the study there). PostgreSQL would type
#: the SELECT's parameters as text, which a JSON column does not take: there ``_REUSABLE`` runs first.
_INSERT_SNIPPET_UNLESS_REUSABLE = Sql(
    f"""{_NEW_SNIPPET} SELECT {_NEW_SNIPPET_VALUES}
    WHERE NOT EXISTS (SELECT 1 FROM snippets INDEXED BY ix_snippets_prefix_key WHERE {_REUSABLE_WHERE})"""
)  # run by Driver.insert_id_if (its id, or None), on SQLite only: its PostgreSQL text is never run
_LOCK_WAITING_RUN = Sql(
    "SELECT study_id, waiting_snippet_id, state FROM runs WHERE id = :run_id", locks="FOR UPDATE"
)


def _snippet_values(
    driver: Driver,
    *,
    run: Run | RunRef,
    snippet: LearnerSnippet,
    env: Environment,
    key: str,
    policy: HumanFeedbackPolicy,
    now: datetime,
) -> dict[str, Any]:
    """The row of the snippet people judge next (``_INSERT_SNIPPET``'s values)."""
    deadline = now + timedelta(seconds=policy.deadline_seconds) if policy.deadline_seconds else None
    return {
        "study_id": run.study_id, "run_id": run.id, "episode": snippet.episode, "step": snippet.steps,
        "cells": cells_json(env, snippet.indices), "prefix_key": key, "target_goal": env.target,
        "guesses_needed": policy.guesses_per_snippet, "created_at": driver.time(now), "deadline_at": driver.time(deadline),
    }  # fmt: skip


def _apply(run_id: int, learner: StepLearner, *, answer: ObserverAnswer, rows: StepRows) -> None:
    """One Q-update, its feedback row, and the episode record when the episode ends."""
    snippet = learner.propose()
    assert snippet is not None
    seq = learner.steps_trained
    label = answer.label
    if learner.params.shaping == Shaping.POLICY and label is None:  # each guess labels the step
        label = snippet_label(target_guesses=target_guesses_of(answer.o_hat, answer.guesses), guesses=answer.guesses)
    outcome = learner.feedback(answer.o_hat, label=label)
    rows.step(run_id, seq=seq, episode=snippet.episode, step=snippet.steps, o_hat=answer.o_hat, source=answer.source,
              snippet_id=answer.snippet_id, guesses=answer.guesses)  # fmt: skip
    if outcome.terminated or outcome.truncated:
        rows.episode(run_id, episode=outcome.episode, cells=snippet.cells, terminated=outcome.terminated,
                     greedy=learner.greedy())  # fmt: skip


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


def active_leases(now: Any) -> Any:
    """Per snippet: how many leases on it are still running."""
    return (
        select(func.count())
        .select_from(Assignment)
        .where(Assignment.snippet_id == Snippet.id, lease_active(now))
        .scalar_subquery()
    )


class Tally(Protocol):
    """What resolving a snippet reads of it (a ``Snippet`` row object has it all)."""

    @property
    def id(self) -> int: ...
    @property
    def kind(self) -> str: ...
    @property
    def run_id(self) -> int | None: ...
    @property
    def status(self) -> str: ...
    @property
    def guesses(self) -> int: ...
    @property
    def target_guesses(self) -> int: ...


class SnippetTally(NamedTuple):
    """A snippet's tally once its last guess is counted (the tally read under its lock, and that guess)."""

    id: int
    kind: str
    run_id: int | None
    status: str
    guesses: int
    target_guesses: int


_RESOLVE = Sql(
    "UPDATE snippets SET status = :status, o_hat = :o_hat, resolved_at = :now WHERE id = :snippet_id"
)


def resolution(*, guesses: int, target_guesses: int) -> tuple[SnippetStatus, float | None]:
    """A resolved snippet's status and O-hat: the share of its guesses that named the target;
    a snippet without guesses falls back (no O-hat: the fallback observer answers)."""
    if guesses > 0:
        return SnippetStatus.RESOLVED, target_guesses / guesses
    return SnippetStatus.FALLBACK, None


def resolve_snippet(session: Session, *, snippet: Tally, now: datetime) -> None:
    """Resolve an open snippet (``resolution``); a learning snippet's run then advances.

    The row is written with one UPDATE (a ``Snippet`` object passed is not refreshed).
    """
    if snippet.status != SnippetStatus.OPEN:
        return
    driver = Driver.of(session)
    status, o_hat = resolution(guesses=snippet.guesses, target_guesses=snippet.target_guesses)
    driver.run(_RESOLVE, {"status": status.value, "o_hat": o_hat, "now": driver.time(now), "snippet_id": snippet.id})
    advance_after(session, snippet=snippet, o_hat=o_hat, now=now)


class WaitingRun(NamedTuple):
    """What resolving a snippet reads of the run that waits for it (``_LOCK_WAITING_RUN``'s row)."""

    study_id: int | None
    waiting_snippet_id: int | None
    state: str | None


def advance_after(
    session: Session, *, snippet: Tally, o_hat: float | None, now: datetime,
    study: tuple[int, LearningStudyConfig] | None = None, waiting: WaitingRun | None = None,
) -> None:  # fmt: skip
    """The run waiting for this snippet, just resolved with ``o_hat``, applies it and advances
    (nothing for a snippet no run waits for). ``study``: the id and config of a study the
    caller read already, used if the run is that study's. ``waiting``: the run's row as the
    caller read it in this transaction on SQLite (whose write lock it holds since BEGIN), its
    state included; else the row is read here, locked."""
    if snippet.kind != SnippetKind.LEARNING or snippet.run_id is None:
        return
    driver = Driver.of(session)
    locked = waiting if waiting is not None and waiting.state is not None else (
        driver.one(_LOCK_WAITING_RUN, {"run_id": snippet.run_id}))  # fmt: skip
    if locked is None or locked[1] != snippet.id:
        return
    run = RunRef(id=snippet.run_id, study_id=locked[0])
    config = study[1] if study is not None and study[0] == run.study_id else learning_config_of(session, run.study_id)
    database = database_of(session)
    learner = LEARNERS.take(database, run.id, state=locked[2])
    label: int | None = None
    if o_hat is not None:
        source, guesses = "participant", snippet.guesses
    else:
        fallback = model_observer(config.human_feedback.fallback_observer, sigma=config.parameters.sigma)
        o_hat, source, guesses = learner.model_feedback(fallback), f"model:{fallback.name}", 0
        if learner.params.shaping == Shaping.POLICY:  # the fallback labels as a simulated observer does
            label = learner.model_label(fallback)
    rows = StepRows()
    _apply(
        run.id,
        learner,
        answer=ObserverAnswer(o_hat, source, snippet_id=snippet.id, guesses=guesses, label=label),
        rows=rows,
    )
    # advance() stores the rows and points waiting_snippet_id at the next snippet (or clears it)
    state = advance(session, run=run, learner=learner, observer=ObserverName.HUMAN, config=config, now=now, rows=rows)
    _keep(session, run_id=run.id, state=state, learner=learner, database=database)


def _keep(
    session: Session, *, run_id: int, state: str, learner: StepLearner, database: Hashable | None = None
) -> None:
    """Keep a human run's learner for its next answer (server.runs.learners: used only while the
    row holds exactly ``state``, so a rollback of this unit leaves nothing wrong behind)."""
    if not learner.done:
        LEARNERS.keep(database or database_of(session), run_id, state=state, learner=learner)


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
    rows: StepRows
    final: GreedyRollout | None = None
    """The greedy rollout once the run is done (None while it is not)."""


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
    model = model_observer(observer, sigma=parsed.parameters.sigma)
    train_with_model(run_id, learner, model=model, max_steps=max_steps, rows=rows)
    return SimulatedChunk(
        run_id=run_id, steps_before=steps_before, state=learner.to_json(), episode=learner.episode,
        step=learner.step, steps_trained=learner.steps_trained, rows=rows,
        final=learner.greedy() if learner.done else None,
    )  # fmt: skip


_LOCK_SIMULATED_RUN = Sql(
    "SELECT r.status, r.steps_trained, s.status FROM runs r JOIN studies s ON s.id = r.study_id WHERE r.id = :run_id",
    # SKIP LOCKED: a run row locked is another server process storing the same steps (every
    # worker's training process trains the same runs); waiting for it, on the event loop,
    # would only end in dropping this chunk.
    locks="FOR UPDATE OF r SKIP LOCKED",
)


def store_simulated_chunk(session: Session, chunk: SimulatedChunk, *, now: datetime) -> bool:
    """Store a computed chunk, in a short transaction; False (nothing written) if the run moved
    on meanwhile (another process stored the same steps), another process is storing it right
    now, or its study was paused."""
    driver = Driver.of(session)
    found = driver.one(_LOCK_SIMULATED_RUN, {"run_id": chunk.run_id})
    if found is None:
        return False
    status, steps_trained, study_status = found
    if (
        status != RunStatus.RUNNING
        or steps_trained != chunk.steps_before
        or study_status != StudyState.ACTIVE
    ):
        return False
    chunk.rows.insert(driver)
    _write_run(
        driver, run_id=chunk.run_id, state=chunk.state, episode=chunk.episode, step=chunk.step,
        steps_trained=chunk.steps_trained, waiting=None, final=chunk.final, now=now,
    )  # fmt: skip
    return True


def replay_feedback(
    state: dict[str, Any], o_hats: list[float], *, guesses: list[int] | None = None, fallback: Observer | None = None
) -> StepLearner:
    """A fresh learner for the run that ``state`` describes, fed the stored O-hats in order.

    Under policy shaping each step's label is replayed too: from the stored row's guesses
    (people's) or, for a row of the model, from ``fallback`` as the run labelled it.
    Analysis and tests use it to check a run against its stored feedback.
    """
    learner = StepLearner(
        cached_learning_environment(state["env"]),  # a grid, or a plane's lattice
        seed=state["seed"],
        run=state["run"],
        episodes=state["episodes"],
        params=LearningParameters.from_dict(state["params"]),
    )
    if learner.params.shaping != Shaping.POLICY:
        for o_hat in o_hats:
            learner.feedback(o_hat)
        return learner
    if guesses is None or fallback is None:
        raise ValueError("guesses, fallback: replaying policy shaping needs each row's guesses and the fallback")
    for o_hat, n in zip(o_hats, guesses, strict=True):
        learner.propose()
        if n:
            learner.feedback(o_hat, label=snippet_label(target_guesses=target_guesses_of(o_hat, n), guesses=n))
        else:
            learner.feedback(o_hat, label=learner.model_label(fallback))
    return learner
