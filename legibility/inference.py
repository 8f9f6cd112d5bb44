"""Goal inference and legibility (the paper's eq. 3-8; the method (docs/method.md)).

With a fixed start s0 the goal posterior of a prefix that is now at q depends
on q only (the prefix's own cost cancels), so it is one table per environment:

    P(g | xi_{s0->q}) = exp(d(s0,g) - d(q,g)) P(g) / sum_h exp(d(s0,h) - d(q,h)) P(h)

Legibility of s_0..s_T weights P(g* | xi_{s0->s_t}) by f(t) = T - t.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from legibility.environment import Cell, Environment


def softmax(logits: np.ndarray, rationality: float = 1.0) -> np.ndarray:
    """softmax(rationality * logits) over the last axis: the one Boltzmann choice of
    the project (goal inference, the analysis' observer models, the bots).

    Subtracting the maximum changes nothing mathematically and keeps exp() finite;
    a logit of -inf gets probability 0. A row whose logits are all -inf (no choice has any
    weight: a point of a plane from which no goal can be reached, e.g. inside an obstacle) has
    no distribution: NaN throughout, as the grid's tables mark a wall's row, quietly.
    """
    logits = np.asarray(logits, dtype=float)
    # 0 * -inf is nan: at rationality 0 a logit of -inf (a goal not shown) still gets P = 0
    z = rationality * logits if rationality != 0 else np.where(np.isneginf(logits), -np.inf, 0.0)
    top = z.max(axis=-1, keepdims=True)
    # -inf - -inf would be NaN with a RuntimeWarning: a row of no weight is NaN by choice
    z = np.where(np.isneginf(top), np.nan, z - np.where(np.isneginf(top), 0.0, top))
    weights = np.exp(z)
    result: np.ndarray = weights / weights.sum(axis=-1, keepdims=True)
    return result


def goal_probability_table(env: Environment) -> np.ndarray:
    """``table[q, g]`` = P(g | a prefix from the start that is now at cell q).

    Rows of cells that cannot be reached (walls) are NaN.
    """
    d = env.goal_distances.astype(float)
    d0 = d[env.start_index]
    # times the rationality: 1 on a grid (x 1.0 changes no bit), a plane's own on its lattice;
    # a goal of prior 0 (a plane allows it) has logit -inf
    with np.errstate(divide="ignore"):
        logits = env.rationality * (d0[None, :] - d) + np.log(env.prior_weights)[None, :]
    unreachable = (env.goal_distances < 0).any(axis=1)
    logits[unreachable] = 0.0
    table = softmax(logits)
    table[unreachable] = np.nan
    return table


class HasGoals(Protocol):
    """What a set of known goals is checked against: a grid, or a plane (legibility.plane)."""

    @property
    def name(self) -> str: ...
    @property
    def n_goals(self) -> int: ...
    @property
    def target(self) -> int: ...


def check_known_goals(env: HasGoals, known_goals: Sequence[int] | None, *, name: str = "known_goals") -> None:
    """Refuse a set of known goals that is not indices of ``env``'s goals with the target among them."""
    if known_goals is None:
        return
    for g in known_goals:
        if not isinstance(g, int | np.integer) or isinstance(g, bool) or not 0 <= g < env.n_goals:
            raise ValueError(f"{name}: {g!r} is not a goal index of {env.name} (0..{env.n_goals - 1})")
    if env.target not in known_goals:
        raise ValueError(f"{name}: must include the target, goal {env.target} of {env.name}")


def on_every_goal(
    known_probabilities: np.ndarray, known_goals: Sequence[int] | None, *, n_goals: int
) -> tuple[list[int], np.ndarray]:
    """An observer's P over the goals it knows (columns in sorted order, ``known_goals``; None:
    every goal) as one column per goal of the workspace, 0 for a goal it does not know; and the
    known goals' columns."""
    columns = list(range(n_goals)) if known_goals is None else sorted(set(int(g) for g in known_goals))
    probabilities = np.zeros((len(known_probabilities), n_goals))
    probabilities[:, columns] = known_probabilities
    return columns, probabilities


def known_environment(env: Environment, known_goals: Sequence[int] | None) -> Environment:
    """The environment as an observer who knows only ``known_goals`` sees it: those goals alone
    (in their order), the target among them, the prior restricted to them (``prior_weights``
    renormalises it). ``env`` itself when every goal is known (or ``known_goals`` is None)."""
    check_known_goals(env, known_goals)
    if known_goals is None:
        return env
    known = sorted(set(int(g) for g in known_goals))
    if len(known) == env.n_goals:
        return env
    return env.with_goals(known)


def target_probability_table(env: Environment, known_goals: Sequence[int] | None = None) -> np.ndarray:
    """P(g* | a prefix now at cell q) per cell q, for an observer who knows ``known_goals`` only."""
    seen = known_environment(env, known_goals)
    result: np.ndarray = goal_probability_table(seen)[:, seen.target]
    return result


def path_indices(env: Environment, path: Sequence[Cell]) -> np.ndarray:
    return np.fromiter((env.index(c) for c in path), dtype=np.int64, count=len(path))


def goal_probabilities(env: Environment, path: Sequence[Cell]) -> np.ndarray:
    """P(g | xi_{s0->s_t}) for every point t of the path (rows) and goal g (columns)."""
    result: np.ndarray = goal_probability_table(env)[path_indices(env, path)]
    return result


def legibility_of_probabilities(p_target: np.ndarray) -> float:
    """lambda of a trajectory given P(g* | prefix) at each of its T+1 points."""
    p_target = np.asarray(p_target, dtype=float)
    horizon = len(p_target) - 1
    if horizon <= 0:
        return 1.0
    weights = horizon - np.arange(horizon + 1, dtype=float)
    return float(np.dot(p_target, weights) / weights.sum())


def sampled_legibility(p_target: ArrayLike, steps: ArrayLike, *, length: int) -> float:
    """lambda of a trajectory of ``length`` steps known only at some points: P(g* | prefix) at
    each of ``steps`` (the start, step 0, among them), weighted by (T - t) as in
    ``legibility_of_probabilities``, over those points alone. How people's answers at a few
    prefix lengths give a human lambda beside the model's at the same points."""
    weights = length - np.asarray(steps, dtype=float)
    return float(np.dot(np.asarray(p_target, dtype=float), weights) / weights.sum())


def legibility(env: Environment, path: Sequence[Cell], *, known_goals: Sequence[int] | None = None) -> float:
    """The legibility lambda of a trajectory (a list of cells from the start), to an observer
    who knows ``known_goals`` (every goal by default)."""
    seen = known_environment(env, known_goals)
    return legibility_of_probabilities(goal_probabilities(seen, path)[:, seen.target])


def prefix_legibility(steps: np.ndarray, *, p_sum: np.ndarray, kp_sum: np.ndarray) -> np.ndarray:
    """Legibility of prefixes s_0..s_K (K = ``steps`` >= 1) in O(1) from running sums.

    With S0 = sum_k P_k and S1 = sum_k k P_k (``p_sum``, ``kp_sum``), the
    numerator sum_k P_k (K - k) is K S0 - S1 and the denominator is K (K + 1) / 2.
    Q-OBS-L's O-hat (``legibility.observers.LegibilityObserver``); the compiled
    loop repeats this expression and the bit-for-bit tests hold it to this one.
    """
    k = np.asarray(steps).astype(np.float64)
    result: np.ndarray = (k * p_sum - kp_sum) / (k * (k + 1.0) / 2.0)
    return result


def segment_sums(time: Any, s0: Any, s1: Any, *, duration: Any, integrals: Any) -> tuple[Any, Any, Any]:
    """The running sums of a polyline prefix one segment on, the continuous twin of
    ``prefix_legibility``'s (a plane's lattice, legibility.lattice): (T, S0, S1) ->
    (T + d, S0 + d A, S1 + d (T A + d B)) for a segment of duration d starting at T whose
    ``integrals`` (last axis) are A = int_0^1 P du and B = int_0^1 u P du. Mirrors
    ``legibility.plane.combine_segments`` term for term: its share d ((T_end - tau) A - d B),
    summed, is T_end S0 - S1. Arrays or floats alike."""
    a, b = integrals[..., 0], integrals[..., 1]
    return time + duration, s0 + duration * a, s1 + duration * (time * a + duration * b)


def segment_legibility(time: Any, s0: Any, s1: Any) -> Any:
    """lambda of a polyline prefix of duration T from its running sums (``segment_sums``):
    (T S0 - S1) / (T^2 / 2); 1 for a prefix that has not moved (as ``combine_segments``)."""
    t = np.asarray(time, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(t > 0.0, (t * s0 - s1) / (t * t / 2.0), 1.0)
    return float(value) if value.ndim == 0 else value
