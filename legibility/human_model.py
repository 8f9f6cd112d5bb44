"""Models of how people infer the goal, fitted to their guesses.

A learned observer (the method (docs/method.md), "learned" strategy) trains the learners
against a model of the participants' goal inference instead of asking them at
every agent step. A model gives P(g | prefix) for every goal; the learners'
O-hat is its P(g* | prefix). Both families here are Markov in the cell the
prefix has reached (as the method's goal inference is), so a fitted model is one table
per environment and the compiled step loop trains against it unchanged.

Families
- ``boltzmann``: the method's goal inference with a fitted rationality and lapse,
  P(g) = (1 - lapse) softmax_g(rationality (d(s0,g) - d(q,g)) + log P(g)) + lapse / G.
  Rationality 1 and lapse 0 is Q-OBS-P's observer itself.
- ``logit``: a multinomial logit over goals on features of the prefix's cell
  (:data:`LOGIT_FEATURES`), fitted by L2-penalised maximum likelihood. It can
  represent people who read the agent otherwise, e.g. "the goal nearest the
  agent" (a large weight on straight-line proximity).

The family is chosen by held-out log-likelihood (K-fold, fixed folds).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import optimize, special

from legibility.environment import Environment
from legibility.observers import CellTables, Observer

Family = Literal["boltzmann", "logit"]
FAMILIES: tuple[Family, ...] = ("boltzmann", "logit")

#: Per (cell q, goal g) features of the logit family.
LOGIT_FEATURES: tuple[str, ...] = (
    "progress",  # d(s0, g) - d(q, g): path-length progress towards g (the method's utility)
    "proximity",  # -|q - g|: minus the straight-line distance from the agent to g
    "straight_progress",  # |s0 - g| - |q - g|: straight-line progress towards g
    "heading",  # cos of the angle between s0 -> q and s0 -> g (0 at the start)
)
MAX_RATIONALITY = 50.0
MAX_LAPSE = 0.5
#: L2 penalty of the logit weights (per guess it vanishes as data grow).
LOGIT_PENALTY = 1.0


# ------------------------------------------------------------------ guesses
@dataclass(frozen=True)
class Guesses:
    """Participants' guesses: the cell each judged prefix had reached and the goal named.

    ``cell`` is a local cell index of ``env``; ``chosen`` an index into
    ``env.goals`` (the target is ``env.target``).
    """

    cell: np.ndarray
    chosen: np.ndarray

    @classmethod
    def of(cls, cells: Sequence[int], chosen: Sequence[int]) -> Guesses:
        return cls(np.asarray(cells, dtype=np.int64), np.asarray(chosen, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.cell)

    def take(self, rows: np.ndarray) -> Guesses:
        return Guesses(self.cell[rows], self.chosen[rows])

    def counts(self, n_cells: int, n_goals: int) -> np.ndarray:
        """``counts[q, g]``: guesses naming goal g for a prefix at cell q."""
        out = np.zeros((n_cells, n_goals))
        np.add.at(out, (self.cell, self.chosen), 1.0)
        return out


# ----------------------------------------------------------------- features
@functools.lru_cache(maxsize=64)
def goal_features(env: Environment) -> np.ndarray:
    """``features[q, g, k]`` for the logit family (:data:`LOGIT_FEATURES`); cached per environment
    (environments are immutable), so do not modify the array."""
    cells, goals = env.cell_points(), env.goal_points()
    start = cells[env.start_index]
    d = env.goal_distances.astype(float)
    progress = d[env.start_index][None, :] - d
    straight = np.linalg.norm(cells[:, None, :] - goals[None, :, :], axis=2)
    straight0 = np.linalg.norm(goals - start[None, :], axis=1)
    moved = cells - start[None, :]
    towards = goals - start[None, :]
    norms = np.linalg.norm(moved, axis=1)[:, None] * np.linalg.norm(towards, axis=1)[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        heading = np.where(norms > 0, (moved @ towards.T) / norms, 0.0)
    features = np.stack([progress, -straight, straight0[None, :] - straight, heading], axis=2)
    features[env.goal_distances.min(axis=1) < 0] = 0.0  # walls: never judged
    return features


def _design_utilities(env: Environment) -> tuple[np.ndarray, np.ndarray]:
    d = env.goal_distances.astype(float)
    progress = d[env.start_index][None, :] - d
    progress[env.goal_distances.min(axis=1) < 0] = 0.0
    return progress, np.log(env.prior_weights)


def boltzmann_table(env: Environment, rationality: float, lapse: float) -> np.ndarray:
    """P(g | prefix at q) of the method's goal inference with a rationality and a lapse, ``[n_cells, G]``."""
    progress, log_prior = _design_utilities(env)
    p = special.softmax(rationality * progress + log_prior[None, :], axis=1)
    result: np.ndarray = (1.0 - lapse) * p + lapse / env.n_goals
    return result


@functools.cache
def identifiable_features(env: Environment) -> tuple[int, ...]:
    """The :data:`LOGIT_FEATURES` (indices, in order) whose weights this environment can tell
    apart. A logit sees only differences between goals, so a feature whose goal contrasts are
    a combination of earlier ones' is the same regressor (in env1 both goals are equally far
    from the start, so straight-line progress is proximity plus a constant): it is left out,
    its weight 0, instead of splitting one weight between two names."""
    features = goal_features(env)
    reachable = [q for q in range(env.n_cells) if (env.goal_distances[q] >= 0).all()]
    contrasts = (features[reachable, 1:, :] - features[reachable, :1, :]).reshape(-1, features.shape[2])
    kept: list[int] = []
    for k in range(features.shape[2]):
        if np.linalg.matrix_rank(contrasts[:, [*kept, k]]) > len(kept):
            kept.append(k)
    return tuple(kept)


def logit_table(env: Environment, weights: np.ndarray) -> np.ndarray:
    """P(g | prefix at q) of the logit family with these feature weights, ``[n_cells, G]``."""
    result: np.ndarray = special.softmax(goal_features(env) @ np.asarray(weights, dtype=float), axis=1)
    return result


# --------------------------------------------------------------------- fits
@dataclass(frozen=True)
class FittedModel:
    """One fitted model of the participants' goal inference."""

    family: Family
    parameters: dict[str, float]
    intervals: dict[str, tuple[float, float]]
    """95 % intervals: profile likelihood (boltzmann rationality), Wald (logit weights)."""
    log_likelihood: float
    n: int
    """Guesses it was fitted to."""
    table: np.ndarray = field(repr=False, compare=False)
    """P(g | prefix at q), ``[n_cells, G]``."""

    def target_table(self, env: Environment) -> np.ndarray:
        """O-hat per cell: the model's P(g* | prefix at q)."""
        return self.table[:, env.target]


def log_likelihood_of(table: np.ndarray, guesses: Guesses) -> float:
    return float(np.log(table[guesses.cell, guesses.chosen]).sum())


@dataclass(frozen=True)
class _LapseProfile:
    """The Boltzmann family's negative log-likelihood profiled over the lapse: for a rationality,
    the best lapse and the NLL there. ``progress`` and ``log_prior`` are the design utilities of
    the cells guessed at; ``answered`` marks the (cell, goal) pairs with guesses, ``n`` their counts."""

    progress: np.ndarray
    log_prior: np.ndarray
    answered: np.ndarray
    n: np.ndarray
    n_goals: int

    def _reading(self, rationality: float) -> tuple[np.ndarray, np.ndarray]:
        """P = a + lapse * b of the answered (cell, goal) pairs: a = p, b = 1/G - p."""
        a = special.softmax(rationality * self.progress + self.log_prior, axis=1)[self.answered]
        return a, 1.0 / self.n_goals - a

    def nll(self, rationality: float, lapse: float) -> float:
        """The negative log-likelihood at this rationality and lapse."""
        a, b = self._reading(rationality)
        return -float(np.dot(self.n, np.log(a + lapse * b)))

    def __call__(self, rationality: float) -> tuple[float, float]:
        """The lapse that maximises the likelihood at this rationality, and the NLL there.

        The log-likelihood sum n log(a + lapse b), a = p, b = 1/G - p, is concave in
        the lapse: its maximum on [0, MAX_LAPSE] is a bound or the root of the
        (decreasing) derivative, found by Brent's method on the bracket. (Newton steps
        from inside stall where a cell's p is tiny: the curvature there is huge.)
        """
        a, b = self._reading(rationality)
        n = self.n

        def slope(e: float) -> float:
            with np.errstate(divide="ignore"):
                return float(np.dot(n, b / (a + e * b)))

        # a cell where p underflows to 0 makes the slope at 0 infinite: bracket from just above
        low = 0.0 if math.isfinite(slope(0.0)) else 1e-15
        if slope(low) <= 0:
            lapse = low
        elif slope(MAX_LAPSE) >= 0:
            lapse = MAX_LAPSE
        else:
            lapse = float(optimize.brentq(slope, low, MAX_LAPSE, xtol=1e-14, rtol=1e-12, maxiter=200))
        return lapse, -float(np.dot(n, np.log(a + lapse * b)))


#: The rationalities the profile is first evaluated at (then refined between neighbours).
_RATIONALITY_GRID = np.concatenate([[0.0], np.geomspace(0.02, MAX_RATIONALITY, 36)])
#: chi2(1) 95 % quantile: a profile-likelihood interval is where 2 (NLL - min) stays below it.
_CHI2_1_95 = 3.841458820694124


def _minimise_over_rationality(nll: Callable[[float], float]) -> tuple[float, float]:
    """The rationality minimising ``nll`` (a grid, then bounded Brent between the best point's
    neighbours), and the minimum."""
    grid = _RATIONALITY_GRID
    values = np.array([nll(b) for b in grid])
    i = int(np.argmin(values))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = optimize.minimize_scalar(nll, bounds=(lo, hi), method="bounded", options={"xatol": 1e-7})
    return (float(res.x), float(res.fun)) if res.fun <= values[i] else (float(grid[i]), float(values[i]))


def fit_boltzmann(env: Environment, guesses: Guesses, *, intervals: bool = True) -> FittedModel:
    """Maximum-likelihood rationality and lapse (bounded), each with its 95 % profile-likelihood
    interval (the other parameter maximised out; none with ``intervals=False``)."""
    counts = guesses.counts(env.n_cells, env.n_goals)
    seen = counts.sum(axis=1) > 0
    counts = counts[seen]
    progress, log_prior = _design_utilities(env)
    best_lapse = _LapseProfile(progress[seen], log_prior, counts > 0, counts[counts > 0], env.n_goals)
    rationality, _ = _minimise_over_rationality(lambda b: best_lapse(b)[1])
    lapse, nll = best_lapse(rationality)
    bounds = {
        "rationality": _profile_interval(
            lambda b: best_lapse(b)[1], estimate=rationality, nll=nll, bounds=(0.0, MAX_RATIONALITY)
        ),
        "lapse": _profile_interval(
            lambda e: _minimise_over_rationality(lambda b: best_lapse.nll(b, e))[1],
            estimate=lapse, nll=nll, bounds=(0.0, MAX_LAPSE),
        ),
    } if intervals else {}  # fmt: skip
    table = boltzmann_table(env, rationality, lapse)
    return FittedModel("boltzmann", {"rationality": rationality, "lapse": lapse}, bounds, -nll, len(guesses), table)


def _profile_interval(
    profile: Callable[[float], float], *, estimate: float, nll: float, bounds: tuple[float, float]
) -> tuple[float, float]:
    """A parameter's 95 % profile-likelihood interval: where ``profile`` (the NLL with the other
    parameter maximised out) stays within chi2(1)/2 of the minimum ``nll``. The lower bound of
    the parameter is a real one (an interval may start there); NaN where the interval runs into
    the upper search bound."""
    threshold = nll + 0.5 * _CHI2_1_95

    def crossing(a: float, b: float) -> float:
        if (profile(a) - threshold) * (profile(b) - threshold) > 0:
            return float("nan")  # the interval runs into the bound
        return float(optimize.brentq(lambda x: profile(x) - threshold, a, b, xtol=1e-6))

    low_bound, high_bound = bounds
    low = low_bound if profile(low_bound) <= threshold else crossing(low_bound, estimate)
    return low, crossing(estimate, high_bound)


def fit_logit(env: Environment, guesses: Guesses, *, penalty: float = LOGIT_PENALTY) -> FittedModel:
    """L2-penalised maximum-likelihood weights of the logit family (Newton trust region on the
    exact Hessian: the objective is convex), with Wald intervals."""
    counts = guesses.counts(env.n_cells, env.n_goals)
    seen = counts.sum(axis=1) > 0
    kept = list(identifiable_features(env))
    counts, features = counts[seen], goal_features(env)[seen][:, :, kept]
    total = counts.sum(axis=1)

    def probabilities(w: np.ndarray) -> np.ndarray:
        result: np.ndarray = special.softmax(features @ w, axis=1)
        return result

    def objective(w: np.ndarray) -> tuple[float, np.ndarray]:
        logits = features @ w
        log_p = logits - special.logsumexp(logits, axis=1, keepdims=True)
        nll = -float((counts * log_p).sum()) + 0.5 * penalty * float(w @ w)
        # d/dw: sum_q sum_g (n_q p_qg - n_qg) x_qgk
        grad = np.einsum("qg,qgk->k", total[:, None] * np.exp(log_p) - counts, features) + penalty * w
        return nll, grad

    def hessian(w: np.ndarray) -> np.ndarray:
        # sum_q n_q (X' diag(p) X - X' p p' X) + penalty I
        p = probabilities(w)
        mean_x = np.einsum("qg,qgk->qk", p, features)
        second = np.einsum("qg,qgk,qgl->qkl", p, features, features) - np.einsum("qk,ql->qkl", mean_x, mean_x)
        result: np.ndarray = np.einsum("q,qkl->kl", total, second) + penalty * np.eye(len(w))
        return result

    w = optimize.minimize(objective, np.zeros(len(kept)), jac=True, hess=hessian, method="trust-exact").x
    se = np.sqrt(np.diag(np.linalg.pinv(hessian(w))))
    weights = np.zeros(len(LOGIT_FEATURES))
    weights[kept] = w
    table = logit_table(env, weights)
    names = [LOGIT_FEATURES[k] for k in kept]
    return FittedModel(
        "logit",
        {name: float(v) for name, v in zip(names, w, strict=True)},
        {name: (float(v - 1.96 * s), float(v + 1.96 * s)) for name, v, s in zip(names, w, se, strict=True)},
        log_likelihood_of(table, guesses),
        len(guesses),
        table,
    )  # fmt: skip


def fit(env: Environment, guesses: Guesses, family: Family, *, intervals: bool = True) -> FittedModel:
    """The family's fit; ``intervals=False`` leaves the Boltzmann profile intervals out (the
    bootstrap needs only the tables)."""
    if family == "boltzmann":
        return fit_boltzmann(env, guesses, intervals=intervals)
    if family == "logit":
        return fit_logit(env, guesses)
    raise ValueError(f"family: unknown {family!r}; choose from {', '.join(FAMILIES)}")


# ---------------------------------------------------------------- selection
@dataclass(frozen=True)
class Selection:
    """The family chosen by held-out log-likelihood, refitted on all guesses."""

    model: FittedModel
    held_out: dict[str, float]
    """Per family: mean held-out log-likelihood per guess (K-fold)."""


def held_out_log_likelihood(
    env: Environment, guesses: Guesses, family: Family, *, folds: int = 5, seed: int = 0
) -> float:
    """Mean log-likelihood per guess of held-out guesses (K-fold, folds fixed by ``seed``)."""
    n = len(guesses)
    order = np.random.default_rng(np.random.SeedSequence(seed)).permutation(n)
    total = 0.0
    for k in range(min(folds, n)):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        model = fit(env, guesses.take(train), family, intervals=False)
        total += log_likelihood_of(model.table, guesses.take(test))
    return total / n


def select_model(
    env: Environment,
    guesses: Guesses,
    *,
    families: Sequence[Family] = FAMILIES,
    folds: int = 5,
    seed: int = 0,
) -> Selection:
    """Fit every family, keep the one with the best held-out log-likelihood.

    With fewer guesses than folds the simplest family (boltzmann) is kept.
    """
    if len(guesses) < 2 * folds:
        return Selection(fit(env, guesses, families[0]), {})
    scores: dict[str, float] = {f: held_out_log_likelihood(env, guesses, f, folds=folds, seed=seed) for f in families}
    best = max(families, key=lambda f: scores[f])  # ties: the first (simplest) family
    return Selection(fit(env, guesses, best), scores)


def bootstrap_target_tables(
    env: Environment, guesses: Guesses, family: Family, *, replicates: int = 16, seed: int = 0
) -> np.ndarray:
    """P(g* | prefix at q) of the family refitted on bootstrap resamples, ``[replicates, n_cells]``.

    Their spread per cell is the model's uncertainty there (used to choose queries).
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    n = len(guesses)
    return np.stack(
        [
            fit(env, guesses.take(rng.integers(0, n, n)), family, intervals=False).target_table(env)
            for _ in range(replicates)
        ]
    )


# ------------------------------------------------------------ the observer
class ModelObserver(Observer):
    """The learned observer: O-hat = a fitted model's P(g* | prefix at s'), one environment."""

    name = "learned"

    def __init__(self, env: Environment, target_table: np.ndarray) -> None:
        self.env = env
        self.target_table = np.asarray(target_table, dtype=np.float64)
        if self.target_table.shape != (env.n_cells,):
            raise ValueError(f"target_table: shape {self.target_table.shape}, expected ({env.n_cells},)")

    def cell_table(self, tables: CellTables) -> np.ndarray:
        if tables.envs != [self.env]:
            raise ValueError("a learned observer judges the one environment it was fitted in")
        return self.target_table


def query_uncertainty(env: Environment, guesses: Guesses, ensemble: np.ndarray | None) -> np.ndarray:
    """How unsure we are of P(g* | prefix at q), per cell: the standard deviation of

    * the bootstrap ensemble's P(g* | q) (``ensemble``, ``[replicates, n_cells]``;
      None before any model), the model's own uncertainty, plus
    * the variance of the share of people naming the target at q under a
      uniform prior (Laplace: (k + 1) / (n + 2) after k of n), the data's.

    The second term never reaches zero, so a model that is sure of itself (a
    fit at a bound) still has its busiest cells checked against people.
    """
    counts = guesses.counts(env.n_cells, env.n_goals)
    n = counts.sum(axis=1)
    share = (counts[:, env.target] + 1.0) / (n + 2.0)
    data_variance = share * (1.0 - share) / (n + 3.0)  # Beta(k + 1, n - k + 1) variance
    model_variance = np.zeros(env.n_cells) if ensemble is None else ensemble.var(axis=0)
    result: np.ndarray = np.sqrt(model_variance + data_variance)
    return result


@dataclass(frozen=True)
class GuessConsistency:
    """How often people name the goal the method's inference finds most likely (policy
    shaping's C estimated from people, Griffith et al. 2013: the probability that a label
    agrees with the model)."""

    consistency: float | None
    """Share of the counted guesses that name that goal (None: no guess counted)."""
    guesses: int
    """Guesses counted: those at a cell where one goal is the most likely (where the
    inference ties, as at a symmetric start, no guess can agree or disagree with it)."""


def guess_consistency(env: Environment, guesses: Guesses) -> GuessConsistency:
    """The share of guesses naming the most likely goal of the method's goal inference
    (rationality 1, lapse 0: Q-OBS-P's P(g | prefix), a function of the cell reached)."""
    table = boltzmann_table(env, 1.0, 0.0)
    rows = table[guesses.cell]
    top = rows.max(axis=1, keepdims=True)
    unique = (rows >= top - 1e-12).sum(axis=1) == 1
    if not unique.any():
        return GuessConsistency(None, 0)
    agree = rows[unique].argmax(axis=1) == guesses.chosen[unique]
    return GuessConsistency(float(agree.mean()), int(unique.sum()))


def snippet_label(*, target_guesses: int, guesses: int) -> int:
    """Policy shaping's labels of a snippet's step from people's guesses, positives minus
    negatives (what the step adds to Delta(s, a)): each guess is +1 when it names the target,
    -1 otherwise."""
    return int(target_guesses) - (int(guesses) - int(target_guesses))  # Python ints (numpy's from an export)


def target_guesses_of(o_hat: float, guesses: int) -> int:
    """How many of a snippet's ``guesses`` named the target, from its O-hat (their share,
    k / n, which gives k back exactly)."""
    return round(float(o_hat) * int(guesses))
