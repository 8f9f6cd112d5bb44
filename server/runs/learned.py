"""The learned strategy of a human condition, in rounds (``human_feedback.strategy: "learned"``).

A round: fit a model of the condition's participants to every guess they gave
so far (practice, attention checks, excluded participants' later guesses and
withdrawn answers left out), store it as a new model version, retrain every
run of the condition from its initial Q-table against it with the batched
engine, and publish the next queries: prefixes the runs actually take, where
the model is unsure and many runs pass, each to ``guesses_per_query`` people,
until the condition's ``guess_budget`` is spent. Version 0 is the fallback
observer (no guesses yet). The runs never wait for a person: they always hold
the result of the latest version.

The expensive part (fitting, bootstrap, training) runs outside any
transaction; the results are written in one short transaction that first
checks that no other process wrote this version already (several workers are
safe, and a process killed mid-round leaves the previous version in force).
A version stores the guesses it was fitted to, so :func:`replay_condition`
refits it and retrains every run bit for bit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from legibility.engines import BatchResult
from legibility.environment import Environment
from legibility.human_model import (
    FittedModel,
    Guesses,
    ModelObserver,
)
from legibility.learner import StepLearner
from legibility.observers import ObserverName
from legibility.parameters import LearningParameters
from legibility.planning import (
    LearnedStrategy,
    Query,
    VersionFit,
    candidate_queries,
    fit_version,
    path_legibility,
    refit_every,
    top_up,
    train_condition,
    within_budget,
)
from server.db import Database
from server.enums import RunStatus, SnippetKind, SnippetStatus, Strategy, StudyKind, StudyState
from server.models import (
    Assignment,
    Condition,
    ModelVersion,
    Response,
    Run,
    Snippet,
    Study,
    utcnow,
)
from server.runs.service import active_leases, prefix_key, resolve_snippet
from server.studies.configs_schema import (
    ConditionConfig,
    HumanFeedbackPolicy,
    LearningStudyConfig,
    condition_name,
    study_config,
)


@dataclass(frozen=True)
class LearnedCondition:
    """What a round needs to know of a learned condition."""

    condition_id: int
    study_id: int
    env: Environment
    config: LearningStudyConfig
    policy: HumanFeedbackPolicy
    params: LearningParameters
    runs: int


def learned_conditions(session: Session) -> list[LearnedCondition]:
    """The learned human conditions of every active learning study."""
    rows = session.execute(
        select(Condition, Study).join(Study, Study.id == Condition.study_id).where(
            Study.kind == StudyKind.LEARNING, Study.status == StudyState.ACTIVE, Condition.observer == ObserverName.HUMAN
        )
    ).all()  # fmt: skip
    found = (_learned_condition(condition, study) for condition, study in rows)
    return [c for c in found if c is not None]


def _learned_condition(condition: Condition, study: Study) -> LearnedCondition | None:
    """What a round needs of this condition, or None if it does not follow the learned strategy."""
    config = study_config(study)
    if not isinstance(config, LearningStudyConfig) or condition.observer != ObserverName.HUMAN:
        return None
    spec = _condition_config(config, condition.name)
    policy = config.condition_policy(spec)
    if policy.strategy != Strategy.LEARNED:
        return None
    return LearnedCondition(condition.id, study.id, config.env(), config, policy,
                            config.condition_parameters(spec), condition.runs)  # fmt: skip


def _condition_config(config: LearningStudyConfig, name: str) -> ConditionConfig:
    return next(c for c in config.conditions if condition_name(c) == name)


# ------------------------------------------------------------------ guesses
def condition_guesses(session: Session, condition: LearnedCondition) -> tuple[Guesses, list[int]]:
    """Every counted guess on the condition's queries, in the order they were stored, and their
    response ids (practice and attention items are never queries; excluded participants' later
    guesses are not counted; withdrawn answers are deleted)."""
    rows = session.execute(
        select(Snippet.cells, Response.goal, Response.id)
        .join(Response, Response.snippet_id == Snippet.id)
        .where(Snippet.condition_id == condition.condition_id, Response.counted.is_(True))
        .order_by(Response.id)
    ).all()
    env = condition.env
    guesses = Guesses.of([env.index(tuple(cells[-1])) for cells, _, _ in rows], [goal for _, goal, _ in rows])
    return guesses, [rid for _, _, rid in rows]


def _counted_guesses(session: Session, condition_id: int) -> int:
    """How many guesses :func:`condition_guesses` would return (the same rows, counted)."""
    return int(
        session.scalar(
            select(func.count())
            .select_from(Snippet)
            .join(Response, Response.snippet_id == Snippet.id)
            .where(Snippet.condition_id == condition_id, Response.counted.is_(True))
        )
        or 0
    )


@dataclass(frozen=True)
class Budget:
    spent: int
    """Guesses received on closed queries plus those open queries still hold."""
    open_queries: int
    open_guesses: int
    """Guesses the open queries still wait for."""


def condition_budget(session: Session, condition_id: int) -> Budget:
    """Where a learned condition stands with its guesses.

    An open query holds all the guesses it asks for; a closed one (answered, or
    past its deadline) only those it got, so expired guesses return to the budget.
    """
    held = case(
        (Snippet.status == SnippetStatus.OPEN, Snippet.guesses_needed),
        (Snippet.guesses < Snippet.guesses_needed, Snippet.guesses),
        else_=Snippet.guesses_needed,
    )
    is_open = Snippet.status == SnippetStatus.OPEN
    spent, open_queries, open_guesses = session.execute(
        select(
            func.coalesce(func.sum(held), 0),
            func.count().filter(is_open),
            func.coalesce(func.sum(Snippet.guesses_needed - Snippet.guesses).filter(is_open), 0),
        ).where(Snippet.condition_id == condition_id)
    ).one()
    return Budget(int(spent), int(open_queries), int(open_guesses))


def learned_progress(session: Session, *, condition: Condition, config: LearningStudyConfig) -> dict[str, Any]:
    """The strategy of a human condition and, when learned, its budget and model versions."""
    policy = config.condition_policy(_condition_config(config, condition.name))
    if policy.strategy != Strategy.LEARNED:
        return {"strategy": policy.strategy}
    budget = condition_budget(session, condition.id)
    versions = session.scalars(
        select(ModelVersion).where(ModelVersion.condition_id == condition.id).order_by(ModelVersion.version)
    ).all()
    return {
        "strategy": "learned",
        "guess_budget": policy.guess_budget,
        "guesses_spent": budget.spent,
        # spent = received + awaited (+ guesses of withdrawn participants on closed queries,
        # which the budget does not give back: those people were paid for)
        "guesses_received": _counted_guesses(session, condition.id),
        "guesses_awaited": budget.open_guesses,
        "open_queries": budget.open_queries,
        "model_versions": [
            {
                "version": v.version, "family": v.family, "parameters": v.parameters, "intervals": v.intervals,
                "held_out": v.held_out, "log_likelihood": v.log_likelihood, "n_guesses": v.n_guesses,
                "withdrawn_guesses": v.withdrawn_guesses, "success_rate": v.success_rate,
                "mean_legibility": v.mean_legibility, "mean_model_legibility": v.mean_model_legibility,
            }
            for v in versions
        ],
    }  # fmt: skip


# ------------------------------------------------------------------- rounds
def strategy_of(condition: LearnedCondition) -> LearnedStrategy:
    policy = condition.policy
    return LearnedStrategy(
        guess_budget=policy.guess_budget or 0, round_guesses=policy.round_guesses,
        guesses_per_query=policy.guesses_per_query, max_snippet_cells=policy.max_snippet_cells,
        fallback_observer=policy.fallback_observer,
    )  # fmt: skip


@dataclass
class RoundResult:
    version: int
    guesses: Guesses
    fit: VersionFit
    trained: BatchResult


def fit_and_train(condition: LearnedCondition, guesses: Guesses, *, version: int) -> RoundResult:
    """A model version (the fallback before any guess) and every run trained against it."""
    env, config = condition.env, condition.config
    fit = fit_version(
        env, guesses, fallback_observer=condition.policy.fallback_observer, sigma=condition.params.sigma,
        seed=config.seed,
    )  # fmt: skip
    trained = train_condition(
        env, ModelObserver(env, fit.target_table), runs=condition.runs, episodes=config.episodes,
        seed=config.seed, params=condition.params, record=True,
    )  # fmt: skip
    return RoundResult(version, guesses, fit, trained)


def refit_due(*, latest: Any | None, budget: Budget, new_guesses: int, every: int) -> bool:
    """Whether a learned condition needs a new model version now: version 0 (the fallback),
    every ``every`` new guesses (``legibility.planning.refit_every``: versions overlap rounds,
    so there is always something to ask and nobody waits for a round to close), and once every
    open guess is in (the last refit)."""
    if latest is None:
        return True
    return new_guesses >= every or (budget.open_guesses == 0 and new_guesses > 0)


@dataclass(frozen=True)
class _RoundPlan:
    """What the next round of a learned condition works from: the version it writes (or, to
    ask again, the latest one's number), the guesses it is fitted to, and the queries still open."""

    version: int
    reask: bool
    latest_id: int | None
    guesses: Guesses
    response_ids: list[int]
    open_queries: list[Query]
    spent: int


def advance_condition(db: Database, condition: LearnedCondition) -> bool:
    """A new model version of one learned condition when one is due; False if nothing to do."""
    limit = condition.policy.guess_budget or 0
    strategy = strategy_of(condition)
    with db.transaction() as session:
        plan = _plan_round(session, condition, strategy=strategy, limit=limit)
    if isinstance(plan, bool):
        return plan
    result = fit_and_train(condition, plan.guesses, version=plan.version)  # outside any transaction: no lock held
    left = limit - plan.spent
    ranked = candidate_queries(
        condition.env, result.trained, plan.guesses, result.fit, strategy=strategy, seed=condition.config.seed
    )
    chosen = within_budget(ranked, min(strategy.round_guesses, left)) if left > 0 else []
    queries = top_up(plan.open_queries, chosen, strategy=strategy, left=left)
    with db.transaction() as session:
        # participants with nothing to answer may have been given queries meanwhile (offer_query)
        queries = within_budget(queries, limit - condition_budget(session, condition.condition_id).spent)
        if plan.reask:
            if condition_budget(session, condition.condition_id).open_queries:
                return False  # another process asked again meanwhile
            _store_queries(session, condition, queries=queries, chosen_by=plan.latest_id, now=utcnow())
            return bool(queries)
        taken = session.scalar(
            select(func.count()).where(
                ModelVersion.condition_id == condition.condition_id, ModelVersion.version >= plan.version
            )
        )
        if taken:
            return False  # another process wrote this version meanwhile
        _store_round(
            session, condition, result=result, queries=queries, ranked=ranked, response_ids=plan.response_ids,
            now=utcnow(),
        )  # fmt: skip
    return True


def _plan_round(
    session: Session, condition: LearnedCondition, *, strategy: LearnedStrategy, limit: int
) -> _RoundPlan | bool:
    """The next round's plan, or whether anything changed without one (False: nothing due;
    the budget spent: the runs are finished)."""
    # only the columns the decision needs: a version's guesses and table are large
    latest = session.execute(
        select(ModelVersion.id, ModelVersion.version, ModelVersion.n_guesses)
        .where(ModelVersion.condition_id == condition.condition_id)
        .order_by(ModelVersion.version.desc())
        .limit(1)
    ).first()
    budget = condition_budget(session, condition.condition_id)
    # the worker asks every pass: count the new guesses before reading any of them
    new = _counted_guesses(session, condition.condition_id) - (latest.n_guesses if latest else 0)
    reask = not refit_due(latest=latest, budget=budget, new_guesses=new, every=refit_every(strategy))
    if reask:
        if latest is None or budget.open_queries:
            return False
        asked = session.scalar(select(func.count()).where(Snippet.chosen_by_version_id == latest.id))
        if budget.spent >= limit or not asked:
            return _finish(session, condition.condition_id)
        # its queries all expired with no new guess: ask again under the same version (no
        # new version without new guesses)
    version = latest.version if reask and latest is not None else 0 if latest is None else latest.version + 1
    guesses, response_ids = condition_guesses(session, condition)
    return _RoundPlan(
        version=version,
        reask=reask,
        latest_id=latest.id if latest is not None else None,
        guesses=guesses,
        response_ids=response_ids,
        open_queries=_open_queries(session, condition),
        spent=budget.spent,
    )


def _open_queries(session: Session, condition: LearnedCondition) -> list[Query]:
    """The condition's queries still open, each with the guesses it still needs."""
    return [
        Query(tuple(condition.env.index(tuple(c)) for c in cells), 0.0, needed - got)
        for cells, needed, got in session.execute(
            select(Snippet.cells, Snippet.guesses_needed, Snippet.guesses).where(
                Snippet.condition_id == condition.condition_id, Snippet.status == SnippetStatus.OPEN
            )
        )
    ]


def _json_numbers(value: Any) -> Any:
    """Non-finite floats as None: JSON (and PostgreSQL's json type) has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_numbers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_numbers(v) for v in value]
    return value


def _store_queries(
    session: Session, condition: LearnedCondition, *, queries: list[Query], chosen_by: int | None, now: datetime
) -> list[Snippet]:
    """Publish queries as learning snippets of the condition (``run_id`` NULL), each for its people."""
    env = condition.env
    deadline = condition.policy.deadline_seconds
    published = []
    for query in queries:
        cells = [list(env.cell(c)) for c in query.prefix]
        published.append(
            Snippet(
                study_id=condition.study_id, run_id=None, condition_id=condition.condition_id, kind=SnippetKind.LEARNING,
                episode=None, step=len(cells) - 1, cells=cells, prefix_key=prefix_key(env, cells), query_cell=query.cell,
                target_goal=env.target, guesses_needed=query.guesses, query_score=query.score,
                chosen_by_version_id=chosen_by, created_at=now,
                deadline_at=now + timedelta(seconds=deadline) if deadline else None,
            )
        )  # fmt: skip
    session.add_all(published)
    return published


# ------------------------------------------ a participant with nothing to answer
@dataclass(frozen=True)
class Offer:
    """What the learned conditions of a study have for one participant right now."""

    snippet: Snippet | None
    """A query for them (published for them when none of the open ones was theirs to answer)."""
    more_later: bool
    """Whether waiting may bring them one (False: nothing is left that they could answer)."""


def offer_query(session: Session, *, study_id: int, participant_id: int, now: datetime) -> Offer:
    """A query for a participant to whom no open snippet of the study is left.

    An open query waits for people who have not seen it, so a study with fewer people
    present than ``guesses_per_query`` would make them wait. Instead they are asked the
    best prefix of the latest model version that they have not seen, for one guess: from
    the budget's unreserved guesses, or, with the budget all reserved, one guess given up
    by an open query they have answered already (the budget is never exceeded).
    """
    more_later = False
    study = session.get(Study, study_id)
    assert study is not None
    conditions = session.scalars(
        select(Condition).where(Condition.study_id == study.id, Condition.observer == ObserverName.HUMAN).order_by(Condition.id)
    ).all()
    for condition in conditions:
        learned = _learned_condition(condition, study)
        if learned is None or not _still_learning(session, condition.id):
            continue
        snippet, waits = _offer_of_condition(session, learned, participant_id=participant_id, now=now)
        if snippet is not None:
            return Offer(snippet, more_later=True)
        more_later = more_later or waits
    return Offer(None, more_later=more_later)


def _still_learning(session: Session, condition_id: int) -> bool:
    return bool(session.scalar(select(func.count()).where(Run.condition_id == condition_id, Run.status != RunStatus.DONE)))


def _offer_of_condition(
    session: Session, condition: LearnedCondition, *, participant_id: int, now: datetime
) -> tuple[Snippet | None, bool]:
    """One condition's query for the participant (or None), and whether waiting may bring one."""
    # offers of one condition queue here (PostgreSQL; SQLite holds the write lock already)
    session.execute(select(Condition.id).where(Condition.id == condition.condition_id).with_for_update())
    latest = session.execute(
        select(ModelVersion.id, ModelVersion.candidates)
        .where(ModelVersion.condition_id == condition.condition_id)
        .order_by(ModelVersion.version.desc())
        .limit(1)
    ).first()
    if latest is None:
        return None, True  # version 0 comes with the worker's next pass
    env = condition.env
    seen = {
        env.index(tuple(cells[-1]))
        for cells in session.scalars(
            select(Snippet.cells)
            .join(Assignment, Assignment.snippet_id == Snippet.id)
            .where(Snippet.condition_id == condition.condition_id, Assignment.participant_id == participant_id)
        )
    }
    open_rows = session.execute(
        select(Snippet.id, Snippet.cells, Snippet.guesses_needed - Snippet.guesses - active_leases(now))
        .where(Snippet.condition_id == condition.condition_id, Snippet.status == SnippetStatus.OPEN)
        .order_by(Snippet.id)
    ).all()
    asking = {env.index(tuple(cells[-1])) for _, cells, _ in open_rows}
    query = next(
        (Query(tuple(prefix), float(score), 1) for score, prefix in latest.candidates or []
         if prefix[-1] not in seen and prefix[-1] not in asking),
        None,
    )  # fmt: skip
    unseen_open = any(env.index(tuple(cells[-1])) not in seen for _, cells, _ in open_rows)
    if query is None:
        return None, unseen_open  # a lease on a query they have not seen may lapse
    if condition_budget(session, condition.condition_id).spent >= (condition.policy.guess_budget or 0):
        donors = [(free, sid) for sid, cells, free in open_rows if free > 0 and env.index(tuple(cells[-1])) in seen]
        # the freest first; each is checked again under its row lock (a lease may have come since)
        if not any(_give_up_one_guess(session, snippet_id=sid, now=now) for _, sid in sorted(donors, reverse=True)):
            return None, unseen_open
    (snippet,) = _store_queries(session, condition, queries=[query], chosen_by=latest.id, now=now)
    session.flush()
    return snippet, True


def _give_up_one_guess(session: Session, *, snippet_id: int, now: datetime) -> bool:
    """An open query asks one person fewer, if it still waits for one nobody holds a lease for
    (checked under the row lock, which leasing and answering take too); it resolves if that
    was the last one it waited for. False if it had no such guess left to give."""
    snippet = session.scalars(
        select(Snippet).where(Snippet.id == snippet_id).with_for_update().execution_options(populate_existing=True)
    ).one()
    leased = int(session.scalar(select(active_leases(now)).where(Snippet.id == snippet_id)) or 0)
    if snippet.status != SnippetStatus.OPEN or snippet.guesses + leased >= snippet.guesses_needed:
        return False
    snippet.guesses_needed -= 1
    if snippet.guesses >= snippet.guesses_needed and not leased:
        resolve_snippet(session, snippet=snippet, now=now)
    return True


def _finish(session: Session, condition_id: int) -> bool:
    """The budget is spent and the last model fitted to every guess: the runs are done."""
    runs = session.scalars(select(Run).where(Run.condition_id == condition_id, Run.status != RunStatus.DONE)).all()
    for run in runs:
        run.status = RunStatus.DONE
    return bool(runs)


def _store_round(
    session: Session,
    condition: LearnedCondition,
    *,
    result: RoundResult,
    queries: list[Query],
    ranked: list[Query],
    response_ids: list[int],
    now: datetime,
) -> None:
    """A round's model version, every run trained against it, and the queries it asks."""
    row = _model_version(condition, result=result, ranked=ranked, response_ids=response_ids, now=now)
    session.add(row)
    session.flush()
    runs = session.scalars(
        select(Run).where(Run.condition_id == condition.condition_id).order_by(Run.index).with_for_update()
    ).all()
    _store_trained_runs(condition, runs, trained=result.trained, version_id=row.id, now=now)
    _store_queries(session, condition, queries=queries, chosen_by=row.id, now=now)


def _model_version(
    condition: LearnedCondition, *, result: RoundResult, ranked: list[Query], response_ids: list[int], now: datetime
) -> ModelVersion:
    """The version row: the fit, the guesses it saw, and how its runs did (their mean λ as the
    study's people read, and as the fitted model reads)."""
    env, trained, model = condition.env, result.trained, result.fit.model
    model_table = model.table if model is not None else None
    successes = np.asarray(trained.reached, dtype=bool)
    lam = [float(x) for x, ok in zip(trained.legibility, successes, strict=True) if ok]
    model_lam = (
        [path_legibility(model_table, env.target, g) for g, ok in zip(trained.greedy, successes, strict=True) if ok]
        if model_table is not None
        else lam
    )
    return ModelVersion(
        condition_id=condition.condition_id,
        version=result.version,
        family=model.family if model else f"fallback:{condition.policy.fallback_observer}",
        parameters=_json_numbers(dict(model.parameters) if model else {}),
        # an interval end that runs into the search bound is None: unbounded that way
        intervals=_json_numbers({k: list(v) for k, v in model.intervals.items()} if model else {}),
        held_out=_json_numbers(result.fit.held_out),
        log_likelihood=model.log_likelihood if model else None,
        n_guesses=len(result.guesses),
        guesses=np.column_stack([result.guesses.cell, result.guesses.chosen]).tolist(),
        response_ids=response_ids,
        target_table=_json_numbers([float(v) for v in result.fit.target_table]),  # walls: None
        candidates=[[q.score, list(q.prefix)] for q in ranked],
        success_rate=float(successes.mean()),
        mean_legibility=float(np.mean(lam)) if lam else None,
        mean_model_legibility=float(np.mean(model_lam)) if model_lam else None,
        created_at=now,
    )


def _store_trained_runs(
    condition: LearnedCondition, runs: Sequence[Run], *, trained: BatchResult, version_id: int, now: datetime
) -> None:
    """Each run's Q-table, steps and greedy trajectory after training against the version."""
    env, config = condition.env, condition.config
    deltas = trained.delta or [None] * len(runs)
    for run, q, steps, greedy, reached, legibility, delta in zip(
        runs, trained.q, trained.steps_trained, trained.greedy, trained.reached, trained.legibility, deltas,
        strict=True,
    ):  # fmt: skip
        learner = StepLearner(env, seed=config.seed, run=run.index, episodes=config.episodes,
                              params=condition.params, q=q.copy())  # fmt: skip
        learner.episode, learner.steps_trained = config.episodes, int(steps)
        if delta is None:
            run.state = learner.to_json()
        else:  # policy shaping: the labels the run was trained with are part of its state
            state = learner.to_state() | {"delta": [int(d) for d in np.asarray(delta).ravel()]}
            run.state = json.dumps(state, separators=(",", ":"))
        run.status = RunStatus.LEARNING
        run.model_version_id = version_id
        run.episode, run.step, run.steps_trained = config.episodes, 0, int(steps)
        run.final_trajectory = [list(env.cell(int(c))) for c in greedy]
        run.final_reached = bool(reached)
        run.final_legibility = float(legibility) if reached and math.isfinite(legibility) else None
        run.updated_at = now


def run_learned_rounds(db: Database) -> int:
    """One round of every learned condition that is ready for one (the background worker)."""
    with db.read() as session:
        conditions = learned_conditions(session)
    return sum(advance_condition(db, condition) for condition in conditions)


def flag_withdrawn_guesses(session: Session, *, response_ids: list[int]) -> int:
    """Count, in every model version fitted to them, guesses whose participant withdraws.

    The version keeps the anonymous (cell, goal) pairs it was fitted to, so that it still
    replays; later versions are fitted without them (their responses are deleted).
    Returns the versions flagged.
    """
    if not response_ids:
        return 0
    conditions = session.scalars(
        select(Snippet.condition_id)
        .join(Response, Response.snippet_id == Snippet.id)
        .where(Response.id.in_(response_ids), Snippet.condition_id.is_not(None))
        .distinct()
    ).all()
    if not conditions:
        return 0
    withdrawn = set(response_ids)
    flagged = 0
    for version in session.scalars(select(ModelVersion).where(ModelVersion.condition_id.in_(conditions))):
        hits = sum(1 for rid in version.response_ids if rid in withdrawn)
        if hits:
            version.withdrawn_guesses += hits
            flagged += 1
    return flagged


# ------------------------------------------------------------------- replay
def replay_condition(
    *, env: Environment, config: LearningStudyConfig, condition: ConditionConfig, version: dict[str, Any]
) -> tuple[FittedModel | None, BatchResult]:
    """Refit a stored model version from its stored guesses and retrain the condition's runs.

    Returns the refitted model (None for version 0) and the trained runs; a
    test compares them with what the server stored.
    """
    policy = config.condition_policy(condition)
    learned = LearnedCondition(
        0, 0, env, config, policy, config.condition_parameters(condition), condition.runs
    )
    pairs = version["guesses"]
    guesses = Guesses.of([c for c, _ in pairs], [g for _, g in pairs])
    result = fit_and_train(learned, guesses, version=version["version"])
    return result.fit.model, result.trained
