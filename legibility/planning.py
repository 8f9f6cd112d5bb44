"""Planning a learning study offline: a simulated population answers the queries.

The learned strategy, in rounds until the guess budget is spent:
train every run of the condition against the current model (the fallback
observer before any guess) with the batched engine; collect candidate
prefixes from the runs' greedy rollouts and last training episodes; score
each by the model's uncertainty there (spread of a bootstrap ensemble) times
how much it matters to the learners (how many runs pass through it); ask the
best ones, each to several people; refit and select the model. The runs are
finally trained against the model fitted on all the guesses.

Each run is retrained from its initial Q-table in every round, so a run's
result is a pure function of (seed, run, model): replaying the stored model
versions reproduces every run bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np

from legibility.engines import BatchResult, SessionSpec, train_sessions
from legibility.environment import N_ACTIONS, Environment
from legibility.human_model import (
    FittedModel,
    Guesses,
    ModelObserver,
    boltzmann_table,
    bootstrap_target_tables,
    query_uncertainty,
    select_model,
)
from legibility.inference import legibility_of_probabilities
from legibility.learner import StepLearner, cell_tables, is_readable_end
from legibility.observers import Observer, ObserverName, make_observer
from legibility.parameters import LearningParameters

PopulationKind = Literal["design", "nearest", "mixture"]


class Strategy(StrEnum):
    """Which steps of a human condition people judge (``human_feedback.strategy``)."""

    EVERY_STEP = "every-step"
    """A person judges each judged agent step (the paper's model)."""
    LEARNED = "learned"
    """The runs train against a model of the participants, who are asked only where it is unsure."""

#: Guesses before the first fit: a model of fewer replaces the fallback observer with noise (one
#: guess fits rationality 0, the same O-hat everywhere).
MIN_GUESSES_TO_FIT = 20
#: How much less legible than the fallback observer's runs still counts as "as legible".
NON_INFERIORITY_MARGIN = 0.02


# --------------------------------------------------------------- population
@dataclass(frozen=True, kw_only=True)
class Population:
    """Simulated participants: how they read the agent's goal from a prefix."""

    kind: PopulationKind = "design"
    """design: the method's goal inference with a rationality and lapse; nearest: the goal
    nearest the agent in straight-line distance (ties at random); mixture: a share
    of nearest-goal people among design ones."""
    rationality: float = 1.0
    """Rationality of the design readers."""
    lapse: float = 0.0
    """Probability that a design reader guesses uniformly at random."""
    nearest_share: float = 0.5
    """Share of nearest-goal readers in a mixture."""

    def table(self, env: Environment) -> np.ndarray:
        """P(a participant names g | a prefix at q), ``[n_cells, G]``."""
        design = boltzmann_table(env, self.rationality, self.lapse)
        if self.kind == "design":
            return design
        nearest = nearest_goal_table(env)
        if self.kind == "nearest":
            return nearest
        return np.asarray(self.nearest_share * nearest + (1 - self.nearest_share) * design, dtype=float)


def nearest_goal_table(env: Environment) -> np.ndarray:
    """P(g | prefix at q) of a reader who names the goal nearest the agent (straight line)."""
    cells, goals = env.cell_points(), env.goal_points()
    distance = np.linalg.norm(cells[:, None, :] - goals[None, :, :], axis=2)
    nearest = np.isclose(distance, distance.min(axis=1, keepdims=True))
    result: np.ndarray = nearest / nearest.sum(axis=1, keepdims=True)
    return result


def path_legibility(table: np.ndarray, target: int, path: np.ndarray, *, env: Environment | None = None) -> float:
    """lambda of a trajectory (local cell indices) read by a population with this table; on a
    plane's lattice (``env``) the polyline's, P linear between the centres (``Lattice.sampled_legibility``)."""
    if env is not None and env.n_actions != N_ACTIONS:
        from legibility.lattice import Lattice

        assert isinstance(env, Lattice)
        return env.sampled_legibility(table[:, target], path)
    return legibility_of_probabilities(table[path, target])


# ------------------------------------------------------------------ queries
@dataclass(frozen=True)
class Query:
    """A prefix a learner actually took, to be shown to ``guesses`` people."""

    prefix: tuple[int, ...]
    """Local cell indices s_0..s_K."""
    score: float
    guesses: int

    @property
    def cell(self) -> int:
        return self.prefix[-1]


def is_readable_prefix(env: Environment, prefix: Sequence[int], *, max_snippet_cells: int) -> bool:
    """Whether people can be shown this prefix (local cell indices s_0..s_K), in either strategy:
    at most ``max_snippet_cells`` cells, the agent has left the start (a snippet that never
    moves shows nothing), and it does not end on a goal (that would give the answer away)."""
    if not 2 <= len(prefix) <= max_snippet_cells:  # before looking at a long prefix's cells
        return False
    start = prefix[0]
    return is_readable_end(
        env, cells=len(prefix), moved=any(c != start for c in prefix), last=prefix[-1],
        max_snippet_cells=max_snippet_cells,
    )  # fmt: skip


def readable_prefixes(
    env: Environment, trajectories: Sequence[np.ndarray], *, max_snippet_cells: int
) -> dict[int, tuple[int, ...]]:
    """Per end cell, the shortest readable prefix (:func:`is_readable_prefix`) of these
    trajectories that ends there, the start excepted: the models judge the reached cell, and
    at the start every model says the prior."""
    best: dict[int, tuple[int, ...]] = {}
    for trajectory in trajectories:
        path = tuple(int(c) for c in trajectory[:max_snippet_cells])
        for k in range(1, len(path)):
            prefix = path[: k + 1]
            end = path[k]
            if (
                end != path[0]
                and (end not in best or k + 1 < len(best[end]))
                and is_readable_prefix(env, prefix, max_snippet_cells=max_snippet_cells)
            ):
                best[end] = prefix
    return best


def rank_queries(
    *,
    candidates: dict[int, tuple[int, ...]],
    uncertainty: np.ndarray,
    importance: np.ndarray,
    per_query: int,
) -> list[Query]:
    """Every candidate worth asking (score uncertainty x importance above 0), best first,
    ``per_query`` guesses each."""
    scored = sorted(
        ((float(uncertainty[c] * importance[c]), c) for c in candidates), key=lambda sc: (-sc[0], sc[1])
    )
    return [Query(candidates[cell], score, per_query) for score, cell in scored if score > 0]


def within_budget(ranked: Sequence[Query], budget: int) -> list[Query]:
    """The best of ``ranked`` that ``budget`` guesses pay for (the last may get fewer)."""
    out: list[Query] = []
    left = budget
    for query in ranked:
        if left <= 0:
            break
        out.append(Query(query.prefix, query.score, min(query.guesses, left)))
        left -= out[-1].guesses
    return out


# ----------------------------------------------------------------- strategy
@dataclass(frozen=True, kw_only=True)
class LearnedStrategy:
    """How a learned condition spends its guesses."""

    guess_budget: int = 1000
    """Guesses the condition may use in total."""
    round_guesses: int = 100
    """Guesses asked per round before the model is refitted."""
    guesses_per_query: int = 4
    """People asked about each chosen prefix."""
    max_snippet_cells: int = 20
    """Longest prefix shown (cells); longer ones are not asked."""
    fallback_observer: str = ObserverName.Q_OBS_P
    """O-hat before any guess."""
    replicates: int = 16
    """Bootstrap refits that measure the model's uncertainty."""


@dataclass
class RoundRecord:
    guesses_spent: int
    family: str
    parameters: dict[str, float]
    success_rate: float
    mean_legibility: float
    """Mean lambda over successful runs, read by the population."""


@dataclass
class LearnedPlan:
    rounds: list[RoundRecord] = field(default_factory=list)
    models: list[FittedModel] = field(default_factory=list)
    guesses: Guesses = field(default_factory=lambda: Guesses.of([], []))
    final_legibility: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per run: lambda under the population (NaN where the run fails)."""
    final_reached: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


def train_condition(
    env: Environment,
    observer: Observer,
    *,
    runs: int,
    episodes: int,
    seed: int,
    params: LearningParameters,
    record: bool = False,
) -> BatchResult:
    """Runs 0..runs-1 of one condition, each from its initial Q-table (batched engine)."""
    specs = [SessionSpec(env, observer, seed, run, episodes, params) for run in range(runs)]
    return train_sessions(specs, record=record)


@dataclass(frozen=True)
class VersionFit:
    """What a model version trains the runs on."""

    model: FittedModel | None
    """None: no guesses yet, the fallback observer."""
    held_out: dict[str, float]
    target_table: np.ndarray
    """O-hat per cell."""


def fit_version(
    env: Environment, guesses: Guesses, *, fallback_observer: str, sigma: float, seed: int
) -> VersionFit:
    """The model of the guesses so far (family chosen by held-out likelihood), or the fallback
    observer's per-cell O-hat while there are fewer than :data:`MIN_GUESSES_TO_FIT`."""
    if len(guesses) < MIN_GUESSES_TO_FIT:
        table = make_observer(fallback_observer, sigma=sigma).cell_table(cell_tables(env))
        if table is None:
            raise ValueError(f"fallback_observer: {fallback_observer}'s O-hat is not a function of the cell")
        return VersionFit(None, {}, np.asarray(table, dtype=np.float64))
    selection = select_model(env, guesses, seed=seed)
    return VersionFit(selection.model, selection.held_out, selection.model.target_table(env))


def candidate_queries(
    env: Environment,
    trained: BatchResult,
    guesses: Guesses,
    fit: VersionFit,
    *,
    strategy: LearnedStrategy,
    seed: int,
) -> list[Query]:
    """Every prefix worth asking, best first: readable prefixes of the runs' greedy rollouts
    and last training episodes (``trained`` with ``record=True``), by uncertainty x how many
    of them pass there."""
    trajectories = [*trained.greedy, *[t[-1] for t in trained.trajectories or []]]
    candidates = readable_prefixes(env, trajectories, max_snippet_cells=strategy.max_snippet_cells)
    ensemble = (
        None
        if fit.model is None
        else bootstrap_target_tables(
            env, guesses, fit.model.family, replicates=strategy.replicates, seed=seed + len(guesses)
        )
    )
    return rank_queries(
        candidates=candidates, uncertainty=query_uncertainty(env, guesses, ensemble),
        importance=_importance(env, trajectories), per_query=strategy.guesses_per_query,
    )  # fmt: skip


def next_queries(
    env: Environment,
    trained: BatchResult,
    guesses: Guesses,
    fit: VersionFit,
    *,
    strategy: LearnedStrategy,
    budget: int,
    seed: int,
) -> list[Query]:
    """The next round's queries: the best :func:`candidate_queries` within a round and ``budget``."""
    ranked = candidate_queries(env, trained, guesses, fit, strategy=strategy, seed=seed)
    return within_budget(ranked, min(strategy.round_guesses, budget))


def _importance(env: Environment, trajectories: Sequence[np.ndarray]) -> np.ndarray:
    """How many of these trajectories pass through each cell."""
    out = np.zeros(env.n_cells)
    for t in trajectories:
        out[np.unique(t)] += 1.0
    return out


def refit_every(strategy: LearnedStrategy) -> int:
    """New guesses between two model versions: half a round, so that versions overlap rounds
    and the open queries never run out while the next version is fitted."""
    return max(1, strategy.round_guesses // 2)


def top_up(
    open_queries: Sequence[Query], chosen: Sequence[Query], *, strategy: LearnedStrategy, left: int
) -> list[Query]:
    """The newly chosen queries to publish: the open ones topped up to one round's worth of
    guesses, within the ``left`` of the budget, never a second query for a prefix end already
    being asked (the last one may ask fewer people)."""
    asking = {q.cell for q in open_queries}
    room = min(strategy.round_guesses - sum(q.guesses for q in open_queries), left)
    out = []
    for q in chosen:
        if room <= 0:
            break
        if q.cell in asking:
            continue
        out.append(Query(q.prefix, q.score, min(q.guesses, room)))
        room -= out[-1].guesses
    return out


def plan_learned(
    env: Environment,
    population: Population,
    strategy: LearnedStrategy,
    *,
    runs: int = 100,
    episodes: int = 120,
    seed: int = 0,
    params: LearningParameters | None = None,
) -> LearnedPlan:
    """Run the learned strategy against a simulated population, as the study server runs it:
    people answer the open queries in the order they were published, a new model version
    comes every :func:`refit_every` guesses (and once all are in), each version tops the open
    queries up (:func:`top_up`)."""
    params = params or LearningParameters()
    truth = population.table(env)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9E55]))
    plan = LearnedPlan()
    guesses = Guesses.of([], [])
    open_queries: list[Query] = []
    while True:
        fit = fit_version(
            env, guesses, fallback_observer=strategy.fallback_observer, sigma=params.sigma, seed=seed
        )
        if fit.model is not None:
            plan.models.append(fit.model)
        result = train_condition(
            env, ModelObserver(env, fit.target_table), runs=runs, episodes=episodes, seed=seed, params=params,
            record=True,
        )  # fmt: skip
        plan.rounds.append(_round_record(fit, result, truth=truth, env=env, strategy=strategy, guesses=guesses))
        left = strategy.guess_budget - len(guesses) - sum(q.guesses for q in open_queries)
        if left > 0:
            chosen = next_queries(
                env, result, guesses, fit, strategy=strategy, budget=strategy.round_guesses, seed=seed
            )
            open_queries += top_up(open_queries, chosen, strategy=strategy, left=left)
        if not open_queries:
            break
        cells = _answered_next(open_queries, refit_every(strategy))
        chosen_goals = [int(rng.choice(env.n_goals, p=truth[c])) for c in cells]
        guesses = Guesses.of([*guesses.cell, *cells], [*guesses.chosen, *chosen_goals])
    plan.guesses = guesses
    plan.final_legibility = np.array(
        [
            path_legibility(truth, env.target, g, env=env) if r else np.nan
            for g, r in zip(result.greedy, result.reached, strict=True)
        ]
    )
    plan.final_reached = result.reached
    return plan


def _round_record(
    fit: VersionFit,
    result: BatchResult,
    *,
    truth: np.ndarray,
    env: Environment,
    strategy: LearnedStrategy,
    guesses: Guesses,
) -> RoundRecord:
    """One round of the plan: the model version and how its runs do as the population reads them."""
    success, mean_lam = _summary(truth, env, result.greedy, result.reached)
    return RoundRecord(
        len(guesses), fit.model.family if fit.model else strategy.fallback_observer,
        dict(fit.model.parameters) if fit.model else {}, success, mean_lam,
    )  # fmt: skip


def _answered_next(open_queries: list[Query], guesses: int) -> list[int]:
    """The cells of the next ``guesses`` answers: people answer the open queries oldest first
    (``open_queries`` keeps what is still to answer)."""
    cells: list[int] = []
    while open_queries and len(cells) < guesses:
        q = open_queries[0]
        take = min(q.guesses, guesses - len(cells))
        cells += [q.cell] * take
        open_queries[0] = Query(q.prefix, q.score, q.guesses - take)
        if open_queries[0].guesses == 0:
            open_queries.pop(0)
    return cells


# --------------------------------------------------------------- every step
@dataclass
class CurvePoint:
    guesses: int
    success_rate: float
    mean_legibility: float
    """Mean lambda over successful runs, read by the population (NaN if none succeeds)."""


def _summary(
    truth: np.ndarray, env: Environment, paths: Sequence[np.ndarray], reached: np.ndarray
) -> tuple[float, float]:
    lam = [path_legibility(truth, env.target, p, env=env) for p, r in zip(paths, reached, strict=True) if r]
    return float(np.mean(reached)), float(np.mean(lam)) if lam else float("nan")


def plan_every_step(
    env: Environment,
    population: Population,
    *,
    budgets: Sequence[int],
    runs: int = 100,
    episodes: int = 120,
    seed: int = 0,
    fallback_observer: str = ObserverName.Q_OBS_P,
    params: LearningParameters | None = None,
    max_snippet_cells: int = 20,
) -> list[CurvePoint]:
    """The paper's per-step strategy on a budget, as the server runs it: each run's steps are
    judged by one simulated person each (O-hat 1 if they name the target, else 0) while the
    run's ``budget // runs`` guesses last, but only where the prefix is readable
    (:func:`is_readable_prefix`); the fallback observer answers the other steps, and all the
    steps after the guesses run out. One point per budget.
    """
    params = params or LearningParameters()
    truth = population.table(env)
    fallback = make_observer(fallback_observer, sigma=params.sigma)
    points = []
    for budget in budgets:
        per_run = budget // runs
        paths, reached, spent = [], [], 0
        for run in range(runs):
            rng = np.random.default_rng(np.random.SeedSequence([seed, run, 0x57E9]))
            learner = StepLearner(env, seed=seed, run=run, episodes=episodes, params=params)
            asked = 0
            while not learner.done and asked < per_run:
                snippet = learner.propose()
                assert snippet is not None
                if not is_readable_prefix(env, snippet.indices, max_snippet_cells=max_snippet_cells):
                    learner.feedback(learner.model_feedback(fallback))
                    continue
                guess = int(rng.choice(env.n_goals, p=truth[snippet.indices[-1]]))
                learner.feedback(1.0 if guess == env.target else 0.0)
                asked += 1
            spent += asked
            learner.train(fallback)
            rollout = learner.greedy()
            paths.append(np.array([env.index(c) for c in rollout.cells]))
            reached.append(rollout.reached)
        success, lam = _summary(truth, env, paths, np.array(reached))
        points.append(CurvePoint(spent, success, lam))
    return points


# ------------------------------------------------------------------- a plan
@dataclass
class StrategyCurve:
    strategy: Strategy
    curve: list[CurvePoint]
    guesses_to_target: int | None
    """Fewest guesses on the curve whose mean lambda reaches the target (None: never)."""
    participants_to_target: int | None


@dataclass
class StudyPlan:
    env: str
    population: Population
    runs: int
    episodes: int
    target_legibility: float
    baseline: CurvePoint
    """The fallback observer alone (no guesses)."""
    strategies: list[StrategyCurve]


def _to_target(
    curve: Sequence[CurvePoint], target: float, per_participant: int
) -> tuple[int | None, int | None]:
    for point in sorted(curve, key=lambda p: p.guesses):
        if np.isfinite(point.mean_legibility) and point.mean_legibility >= target:
            return point.guesses, -(-point.guesses // per_participant)
    return None, None


def plan_study(
    env: Environment,
    population: Population,
    *,
    strategy: LearnedStrategy,
    every_step_budgets: Sequence[int] = (1000, 10000),
    runs: int = 100,
    episodes: int = 120,
    seed: int = 0,
    target_legibility: float | None = None,
    tasks_per_participant: int = 20,
    params: LearningParameters | None = None,
) -> StudyPlan:
    """Legibility reached against guesses spent, per strategy, and what reaching a target costs.

    The default target is the best mean lambda (read by the population) the learned
    strategy reaches on its budget, less :data:`NON_INFERIORITY_MARGIN`: the guesses that
    get within the budget check's margin of what the whole budget buys. (The fallback's own
    lambda would be met at 0 guesses by construction.)
    """
    params = params or LearningParameters()
    learned = plan_learned(env, population, strategy, runs=runs, episodes=episodes, seed=seed, params=params)
    learned_curve = [CurvePoint(r.guesses_spent, r.success_rate, r.mean_legibility) for r in learned.rounds]
    baseline = learned_curve[0]  # round 0: the fallback observer, no guesses yet
    every = plan_every_step(
        env, population, budgets=every_step_budgets, runs=runs, episodes=episodes, seed=seed,
        fallback_observer=strategy.fallback_observer, params=params, max_snippet_cells=strategy.max_snippet_cells,
    )  # fmt: skip
    reached = [p.mean_legibility for p in learned_curve if np.isfinite(p.mean_legibility)]
    best = max(reached) if reached else baseline.mean_legibility
    target = best - NON_INFERIORITY_MARGIN if target_legibility is None else target_legibility
    curves = []
    for name, curve in ((Strategy.LEARNED, learned_curve), (Strategy.EVERY_STEP, [baseline, *every])):
        guesses, people = _to_target(curve, target, tasks_per_participant)  # 0: the fallback suffices
        curves.append(StrategyCurve(name, curve, guesses, people))
    return StudyPlan(env.name, population, runs, episodes, target, baseline, curves)
