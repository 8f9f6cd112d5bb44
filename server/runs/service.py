"""The event-driven learning loop.

A run is a :class:`~legibility.learner.StepLearner` stored as JSON. A human
run waits at one step until that step's snippet is resolved; resolving it
applies the Q-update, lets the fallback observer answer the steps people do
not judge, and publishes the next snippet, all in the caller's transaction.
Simulated runs advance the same way with their model observer, a bounded
number of steps per transaction, from the background worker.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, bindparam, exists, func, insert, or_, select
from sqlalchemy.orm import Session, aliased

from legibility.environment import Environment
from legibility.learner import Snippet as LearnerSnippet
from legibility.learner import StepLearner
from legibility.observers import Observer, ObserverName, make_observer
from legibility.parameters import LearningParameters
from legibility.planning import is_readable_prefix
from server.enums import AssignmentStatus, RunStatus, SnippetKind, SnippetStatus, StudyState
from server.models import Assignment, Condition, Episode, Feedback, ModelVersion, Run, Snippet, Study, utcnow
from server.studies.schemas import HumanFeedbackPolicy, LearningStudyConfig, condition_name, study_config

#: Steps a simulated run advances per transaction (keeps transactions short).
SIMULATED_STEPS_PER_TRANSACTION = 5_000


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


def _observer_of(session: Session, run: Run) -> str:
    return session.scalar(select(Condition.observer).where(Condition.id == run.condition_id)) or ObserverName.HUMAN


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
    run: Run,
    learner: StepLearner,
    observer: str,
    config: LearningStudyConfig,
    now: datetime,
    max_steps: int | None = None,
) -> None:
    """Advance a run until it needs a person, has taken ``max_steps`` steps, or is done."""
    fallback = make_observer(config.human_feedback.fallback_observer, sigma=config.parameters.sigma)
    model = None if observer == ObserverName.HUMAN else make_observer(observer, sigma=config.parameters.sigma)
    feedback_rows: list[dict[str, Any]] = []
    taken = 0
    while not learner.done and (max_steps is None or taken < max_steps):
        answer = _observe(
            session, run, learner=learner, policy=config.human_feedback, fallback=fallback, model=model, now=now
        )
        if answer is None:  # a snippet is published: the run waits for people
            break
        _apply(session, run, learner=learner, answer=answer, feedback_rows=feedback_rows)
        taken += 1
    if feedback_rows:
        session.execute(insert(Feedback), feedback_rows)
    _store_learner(run, learner=learner, now=now)


def _observe(
    session: Session,
    run: Run,
    *,
    learner: StepLearner,
    policy: HumanFeedbackPolicy,
    fallback: Observer,
    model: Observer | None,
    now: datetime,
) -> ObserverAnswer | None:
    """Who answers the pending step: the run's model observer, people (None: they are asked),
    or the fallback observer for the steps people do not judge."""
    snippet = learner.propose()
    assert snippet is not None
    if model is not None:
        o_hat = learner.model_feedback(model)
        here = learner.state_feedback(model) if learner.params.shaping == "potential" else None
        return ObserverAnswer(o_hat, f"model:{model.name}", o_hat_here=here)
    # people see only readable prefixes (short, moving, not ending on a goal, which would give
    # the answer away); the fallback observer answers the others and the feedback row says so
    if policy.judges(snippet.episode, snippet.steps) and is_readable_prefix(
        learner.env, snippet.indices, max_snippet_cells=policy.max_snippet_cells
    ):
        return _ask_people(session, run, learner=learner, snippet=snippet, policy=policy, now=now)
    return ObserverAnswer(learner.model_feedback(fallback), f"model:{fallback.name}")


def _ask_people(
    session: Session,
    run: Run,
    *,
    learner: StepLearner,
    snippet: LearnerSnippet,
    policy: HumanFeedbackPolicy,
    now: datetime,
) -> ObserverAnswer | None:
    """People's answer to an identical prefix they resolved before, or None once a new
    snippet is published for them."""
    key = prefix_key(learner.env, list(snippet.cells))
    earlier = _reusable(session, study_id=run.study_id, key=key) if policy.reuse_identical_prefixes else None
    if earlier is None:
        _publish(session, run=run, snippet=snippet, env=learner.env, key=key, policy=policy, now=now)
        return None
    return ObserverAnswer(earlier.o_hat or 0.0, "participant", snippet_id=earlier.id, guesses=earlier.guesses)


def _store_learner(run: Run, *, learner: StepLearner, now: datetime) -> None:
    """The learner back into its run row; a finished run keeps its final greedy trajectory."""
    if learner.done:
        run.status = RunStatus.DONE
        run.waiting_snippet_id = None
        rollout = learner.greedy()
        run.final_trajectory = [list(c) for c in rollout.cells]
        run.final_reached = rollout.reached
        run.final_legibility = rollout.legibility
    run.state = learner.to_json()
    run.episode, run.step, run.steps_trained = learner.episode, learner.step, learner.steps_trained
    run.updated_at = now


_REUSABLE = (
    select(Snippet)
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


def _reusable(session: Session, *, study_id: int, key: str) -> Snippet | None:
    """An earlier snippet of this study with the same prefix that people resolved."""
    return session.scalars(_REUSABLE, {"study_id": study_id, "key": key}).first()


def _publish(
    session: Session,
    *,
    run: Run,
    snippet: LearnerSnippet,
    env: Environment,
    key: str,
    policy: HumanFeedbackPolicy,
    now: datetime,
) -> None:
    row = Snippet(
        study_id=run.study_id,
        run_id=run.id,
        kind="learning",
        episode=snippet.episode,
        step=snippet.steps,
        cells=[list(c) for c in snippet.cells],
        prefix_key=key,
        target_goal=env.target,
        guesses_needed=policy.guesses_per_snippet,
        created_at=now,
        deadline_at=now + timedelta(seconds=policy.deadline_seconds) if policy.deadline_seconds else None,
    )
    session.add(row)
    session.flush()
    run.status = RunStatus.WAITING
    run.waiting_snippet_id = row.id


def _apply(
    session: Session,
    run: Run,
    *,
    learner: StepLearner,
    answer: ObserverAnswer,
    feedback_rows: list[dict[str, Any]],
) -> None:
    """One Q-update, its feedback row, and the episode record when the episode ends."""
    snippet = learner.propose()
    assert snippet is not None
    seq = learner.steps_trained
    outcome = learner.feedback(answer.o_hat, o_hat_here=answer.o_hat_here)
    feedback_rows.append(
        {
            "run_id": run.id,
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
        session.add(
            Episode(
                run_id=run.id,
                episode=outcome.episode,
                trajectory=[list(c) for c in snippet.cells],
                length=snippet.steps,
                terminated=outcome.terminated,
                greedy_trajectory=[list(c) for c in rollout.cells],
                greedy_reached=rollout.reached,
                greedy_legibility=rollout.legibility,
            )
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
    run = lock_run(session, snippet.run_id)
    if run is None or run.waiting_snippet_id != snippet.id:
        return
    study = session.get(Study, run.study_id)
    assert study is not None
    config = load_learning_config(study)
    learner = StepLearner.from_json(run.state)
    if snippet.status == SnippetStatus.RESOLVED:
        assert snippet.o_hat is not None
        answer = ObserverAnswer(snippet.o_hat, "participant", snippet_id=snippet.id, guesses=snippet.guesses)
    else:
        fallback = make_observer(config.human_feedback.fallback_observer, sigma=config.parameters.sigma)
        answer = ObserverAnswer(learner.model_feedback(fallback), f"model:{fallback.name}", snippet_id=snippet.id)
    rows: list[dict[str, Any]] = []
    _apply(session, run, learner=learner, answer=answer, feedback_rows=rows)
    session.execute(insert(Feedback), rows)
    # advance() points waiting_snippet_id at the next snippet (or clears it when done)
    advance(session, run=run, learner=learner, observer=ObserverName.HUMAN, config=config, now=now)


def advance_simulated_run(session: Session, *, run_id: int, now: datetime) -> bool:
    """Advance one simulated run by a bounded number of steps; False if nothing was to do."""
    run = lock_run(session, run_id)
    if run is None or run.status != RunStatus.RUNNING:
        return False
    study = session.get(Study, run.study_id)
    if study is None or study.status != StudyState.ACTIVE:
        return False
    learner = StepLearner.from_json(run.state)
    advance(
        session,
        run=run,
        learner=learner,
        observer=_observer_of(session, run),
        config=load_learning_config(study),
        now=now,
        max_steps=SIMULATED_STEPS_PER_TRANSACTION,
    )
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
