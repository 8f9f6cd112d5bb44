"""The learning rule, one definition for every learner (the method, docs/method.md).

The numpy lockstep engine (``legibility.engines.lockstep``) evaluates the
array forms below. A single learner (:class:`legibility.learner.StepLearner`)
takes one step at a time, where numpy's per-call cost is most of the work, so
each array form has a twin on Python floats right below it (``*_one``): the
same expressions in the same order, IEEE double either way, and
``tests/core/test_rule.py`` holds each twin to its array form bit for bit (NaN
and signed zeros included). The compiled loop (``legibility/engines/_kernel.c``)
cannot call Python: it repeats them expression for expression, and
``tests/core/test_learner.py`` holds it to these functions bit for bit.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from legibility.environment import N_ACTIONS
from legibility.parameters import SHAPINGS, Shaping


class FloatTable(Protocol):
    """A flat table of floats read and written by index: a list, or a memoryview of a Q-table."""

    def __getitem__(self, index: int, /) -> float: ...

    def __setitem__(self, index: int, value: float, /) -> None: ...


def step_reward(terminated: Any, revisit: Any, *, r_goal: Any, r_step: Any, r_revisit: Any) -> Any:
    """The environment's reward r: r_g on the target, r_p2 on an already visited cell, r_p otherwise."""
    return np.where(terminated, r_goal, np.where(revisit, r_revisit, r_step))


def step_reward_one(terminated: bool, revisit: bool, *, r_goal: float, r_step: float, r_revisit: float) -> float:
    """:func:`step_reward` of one step, on Python floats."""
    return r_goal if terminated else (r_revisit if revisit else r_step)


def shaped_reward(
    shaping: str,
    reward: Any,
    *,
    o_hat: Any,
    beta: Any,
    gamma: Any,
    o_hat_here: Any = 0.0,
    terminated: Any = False,
) -> Any:
    """The shaped reward r' of entering s' (``LearningParameters.shaping``).

    ``o_hat`` is O-hat of the step into s'; ``o_hat_here`` the observer's value of
    the cell s the step leaves (read only by ``"potential"``, as is ``terminated``:
    Phi of the terminal target is 0).
    """
    if shaping == Shaping.PAPER:
        return reward + beta * o_hat
    if shaping == Shaping.COST:
        return reward - beta * (1.0 - o_hat)
    if shaping == Shaping.POTENTIAL:
        phi_next = np.where(terminated, 0.0, beta * o_hat)
        return reward + (gamma * phi_next - beta * o_hat_here)
    if shaping == Shaping.POLICY:  # feedback shapes the action choice, never the reward
        # + 0.0: the bits of Q-L's paper form r + beta * 0 (a -0.0 reward becomes +0.0 there too)
        return np.asarray(reward, dtype=np.float64) + 0.0
    raise ValueError(f"shaping: unknown {shaping!r}; choose from {', '.join(SHAPINGS)}")


def shaped_reward_one(
    shaping: str,
    reward: float,
    *,
    o_hat: float,
    beta: float,
    gamma: float,
    o_hat_here: float = 0.0,
    terminated: bool = False,
) -> float:
    """:func:`shaped_reward` of one step, on Python floats."""
    if shaping == Shaping.PAPER:
        return reward + beta * o_hat
    if shaping == Shaping.COST:
        return reward - beta * (1.0 - o_hat)
    if shaping == Shaping.POTENTIAL:
        phi_next = 0.0 if terminated else beta * o_hat
        return reward + (gamma * phi_next - beta * o_hat_here)
    if shaping == Shaping.POLICY:  # feedback shapes the action choice, never the reward
        return reward + 0.0
    raise ValueError(f"shaping: unknown {shaping!r}; choose from {', '.join(SHAPINGS)}")


def maximum_one(a: float, b: float) -> float:
    """``np.maximum`` of two floats: NaN if either is NaN, else the larger, ``b`` on a tie
    (so ``maximum_one(0.0, -0.0)`` is -0.0, as numpy gives)."""
    return a if a > b or a != a else b


def row_max(values: np.ndarray) -> np.ndarray:
    """Maximum of each row of an ``[n, 4]`` array (exact, like ``max(axis=1)``).

    numpy's reductions along a short last axis are slow; four columns are not.
    A lattice's 8 columns (legibility.lattice) take numpy's reduction.
    """
    if values.shape[1] != N_ACTIONS:
        result_n: np.ndarray = values.max(axis=1)
        return result_n
    c = values.T
    result: np.ndarray = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    return result


def first_argmax(values: np.ndarray) -> np.ndarray:
    """Index of the first maximal entry of each row of an ``[n, 4]`` array (like ``argmax``).

    A knock-out between the pairs (0, 1) and (2, 3); strict comparisons keep
    the lower index on ties (a lattice's 8 columns: one comparison per column, as strict).
    """
    c = values.T
    if len(c) != N_ACTIONS:
        best, index = c[0], np.zeros(len(values), dtype=np.int64)
        for a in range(1, len(c)):
            better = c[a] > best
            best, index = np.where(better, c[a], best), np.where(better, a, index)
        return index
    low = np.where(c[1] > c[0], 1, 0)
    high = np.where(c[3] > c[2], 3, 2)
    return np.where(np.maximum(c[2], c[3]) > np.maximum(c[0], c[1]), high, low)


def first_argmax_one(q: FloatTable, row: int, actions: int = N_ACTIONS) -> int:
    """:func:`first_argmax` of row ``row`` of a flat ``[rows * actions]`` table (e.g. a memoryview
    of Q; a lattice's 8 columns: one strict comparison per column, as the numpy form)."""
    if actions != N_ACTIONS:
        base = row * actions
        best, index = q[base], 0
        for a in range(1, actions):
            if q[base + a] > best:
                best, index = q[base + a], a
        return index
    base = row * N_ACTIONS
    c0, c1, c2, c3 = q[base], q[base + 1], q[base + 2], q[base + 3]
    low = 1 if c1 > c0 else 0
    high = 3 if c3 > c2 else 2
    # maximum_one(c2, c3) > maximum_one(c0, c1), written out: no call in the learner's step
    return high if (c2 if c2 > c3 or c2 != c2 else c3) > (c0 if c0 > c1 or c0 != c0 else c1) else low


def q_update(
    q: np.ndarray,
    rows: np.ndarray,
    *,
    actions: np.ndarray,
    next_rows: np.ndarray,
    shaped: Any,
    terminated: Any,
    alpha: Any,
    gamma: Any,
) -> None:
    """One-step Q-learning on a batch, in place on ``q`` (``[rows, 4]``, C-contiguous):

    Q(s, a) <- Q(s, a) + alpha (y - Q(s, a)), y = r' on the target, r' + gamma max_a' Q(s', a') otherwise.

    ``rows`` / ``next_rows`` are the rows of s and s'; no row may appear twice.
    """
    if not q.flags.c_contiguous:
        raise ValueError("q: must be C-contiguous (the update writes through a flat view)")
    next_max = row_max(np.take(q, next_rows, axis=0))
    target = np.where(terminated, shaped, shaped + gamma * next_max)
    flat_q = q.reshape(-1)  # a view: flat indexing is numpy's fastest gather / scatter
    flat = rows * q.shape[1] + actions  # 4 actions a cell on a grid, 8 on a plane's lattice
    old = np.take(flat_q, flat)
    flat_q[flat] = old + alpha * (target - old)


def q_update_one(
    q: FloatTable,
    row: int,
    *,
    action: int,
    next_row: int,
    shaped: float,
    terminated: bool,
    alpha: float,
    gamma: float,
    actions: int = N_ACTIONS,
) -> None:
    """:func:`q_update` of one step, in place on a flat ``[rows * actions]`` table (a memoryview of Q)."""
    if actions != N_ACTIONS:  # a lattice's 8 columns: numpy's max, NaN-propagating as it is
        base = next_row * actions
        next_max = q[base]
        for a in range(1, actions):
            value = q[base + a]
            next_max = next_max if next_max > value or next_max != next_max else value
        target = shaped if terminated else shaped + gamma * next_max
        flat = row * actions + action
        old = q[flat]
        q[flat] = old + alpha * (target - old)
        return
    base = next_row * N_ACTIONS
    c0, c1, c2, c3 = q[base], q[base + 1], q[base + 2], q[base + 3]
    # maximum_one(maximum_one(c0, c1), maximum_one(c2, c3)) (row_max), written out
    low = c0 if c0 > c1 or c0 != c0 else c1
    high = c2 if c2 > c3 or c2 != c2 else c3
    next_max = low if low > high or low != low else high
    target = shaped if terminated else shaped + gamma * next_max
    flat = row * N_ACTIONS + action
    old = q[flat]
    q[flat] = old + alpha * (target - old)


# ------------------------------------------------------------ policy shaping
# Advise (Griffith et al. 2013): the action is drawn from the learner's own policy times the
# feedback policy pi_F(a | s) ~ C^Delta(s,a) (1 - C)^(sum_{j != a} Delta(s,j)). Dividing every
# action's value by the common factor C^Dmax (1 - C)^(S - Dmax) (S the row's sum, Dmax its largest
# Delta) gives rho^(Dmax - Delta(s,a)) with rho = (1 - C) / C: the same policy once normalised, in
# [0, 1] without overflow, and an integer power, so every learner computes it with the same
# multiplications (exponentiation by squaring) and no libm call that could round differently.


#: Two O-hats closer than this are a tie: Q-OBS-L's running sums round (its one-step prefix
#: (P0 + P1) - P1 is P0 give or take an ulp), and rounding is no observer's opinion.
LABEL_TIE = 1e-12


def policy_label(o_after: Any, o_before: Any) -> Any:
    """The simulated observer's label of a step: +1 when O-hat rises along it, -1 when it falls,
    0 on a tie (within :data:`LABEL_TIE`, or a NaN)."""
    rise = np.asarray(o_after > o_before + LABEL_TIE, dtype=np.int64)
    return rise - np.asarray(o_after < o_before - LABEL_TIE, dtype=np.int64)


def policy_label_one(o_after: float, o_before: float) -> int:
    """:func:`policy_label` of one step."""
    return int(o_after > o_before + LABEL_TIE) - int(o_after < o_before - LABEL_TIE)


def _integer_power(base: np.ndarray, exponent: np.ndarray) -> np.ndarray:
    """base ** exponent for integers exponent >= 0, by squaring (the order of :func:`_integer_power_one`)."""
    result = np.ones(np.shape(exponent))
    base = np.broadcast_to(np.asarray(base, dtype=np.float64), np.shape(exponent)).copy()
    exponent = np.asarray(exponent, dtype=np.int64).copy()
    while (exponent > 0).any():
        result = np.where(exponent & 1, result * base, result)
        base = base * base
        exponent >>= 1
    return result


def _integer_power_one(base: float, exponent: int) -> float:
    result = 1.0
    while exponent > 0:
        if exponent & 1:
            result = result * base
        base = base * base
        exponent >>= 1
    return result


#: exp of a non-positive z (:func:`exp_nonpositive`): z = k ln 2 + r, |r| <= ln 2 / 2 (Cody and
#: Waite's two-part ln 2), e^r by its Taylor polynomial of degree 11 (relative error below 1e-14),
#: times 2^k exactly (ldexp). Only + and * and exact operations: numpy, Python and C round each
#: the same way, which a libm exp (numpy's own SIMD one, or glibc's) does not promise.
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_EXP_COEFFICIENTS = (1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0, 1.0 / 40320.0, 1.0 / 5040.0,
                     1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0)  # fmt: skip
#: Below this e^z is taken as 0 (e^-700 is 1e-304: 2^k stays a normal number, so ldexp is exact).
EXP_FLOOR = -700.0


def exp_nonpositive(z: np.ndarray) -> np.ndarray:
    """e^z for z <= 0, the same bits in every learner (0 below :data:`EXP_FLOOR`)."""
    z = np.asarray(z, dtype=np.float64)
    low = z < EXP_FLOOR
    z = np.where(low, 0.0, z)
    k = np.floor(z * _LOG2E + 0.5)
    r = (z - k * _LN2_HI) - k * _LN2_LO
    p = np.full(np.shape(z), _EXP_COEFFICIENTS[0])
    for c in _EXP_COEFFICIENTS[1:]:
        p = p * r + c
    result: np.ndarray = np.where(low, 0.0, np.ldexp(p, k.astype(np.int32)))
    return result


def exp_nonpositive_one(z: float) -> float:
    """:func:`exp_nonpositive` of one number."""
    if z < EXP_FLOOR:
        return 0.0
    k = float(math.floor(z * _LOG2E + 0.5))
    r = (z - k * _LN2_HI) - k * _LN2_LO
    p = _EXP_COEFFICIENTS[0]
    for c in _EXP_COEFFICIENTS[1:]:
        p = p * r + c
    return math.ldexp(p, int(k))


def _row_sums(w: np.ndarray) -> np.ndarray:
    """Sum of each column of ``w`` (``[actions, n]``, a policy transposed), left to right:
    ((w0 + w1) + w2) + ... in every learner, whatever the number of actions."""
    total: np.ndarray = w[0]
    for a in range(1, len(w)):
        total = total + w[a]
    return total


def boltzmann_policy(q_rows: np.ndarray, temperature: Any) -> np.ndarray:
    """The learner's own policy under policy shaping, per row of Q (``[n, actions]``: 4 on a grid,
    8 on a plane's lattice): Boltzmann's exp(Q(s, a) / tau) / sum_b exp(Q(s, b) / tau), tau =
    ``temperature`` (a number or one per row), computed as exp((Q(s, a) - max_b Q(s, b)) / tau)
    so that no term overflows."""
    q_rows = np.asarray(q_rows, dtype=np.float64)
    tau = np.asarray(temperature, dtype=np.float64).reshape(-1, 1) * np.ones((len(q_rows), 1))
    top = row_max(q_rows)[:, None]
    w = exp_nonpositive((q_rows - top) / tau).T
    result: np.ndarray = w.T / _row_sums(w)[:, None]
    return result


def boltzmann_policy_one(q: FloatTable, row: int, temperature: float, actions: int = N_ACTIONS) -> list[float]:
    """:func:`boltzmann_policy` of row ``row`` of a flat ``[rows * actions]`` table."""
    base = row * actions
    c = [q[base + a] for a in range(actions)]
    top = c[0]
    for value in c[1:]:  # row_max: exact, so the order of the comparisons does not change it
        top = maximum_one(top, value)
    w = [exp_nonpositive_one((x - top) / temperature) for x in c]
    total = w[0]
    for x in w[1:]:
        total = total + x
    return [x / total for x in w]


def advise_policy(q_policy: np.ndarray, delta: np.ndarray, consistency: Any) -> np.ndarray:
    """Advise's combination, per row: q_policy(a) pi_F(a) / sum_b q_policy(b) pi_F(b), with
    pi_F(a) ~ C^Delta(a) (1 - C)^(sum of the other actions' Delta), C = ``consistency``.

    ``q_policy`` and ``delta`` are ``[n, actions]`` (the learner's policy and the label balances
    of n states, over any finite set of actions); ``consistency`` a number or one per row. A row
    whose product is 0 everywhere (only when the learner's policy puts all its mass where pi_F
    underflows) is the learner's policy alone.
    """
    q_policy = np.asarray(q_policy, dtype=np.float64)
    delta = np.asarray(delta, dtype=np.int64)
    c = np.asarray(consistency, dtype=np.float64).reshape(-1, 1) * np.ones((len(delta), 1))
    rho = (1.0 - c) / c
    weights = q_policy * _integer_power(rho, delta.max(axis=1, keepdims=True) - delta)
    empty = _row_sums(weights.T) == 0.0
    weights = np.where(empty[:, None], q_policy, weights)
    result: np.ndarray = weights / _row_sums(weights.T)[:, None]
    return result


def advise_policy_one(q_policy: list[float], delta: list[int], consistency: float) -> list[float]:
    """:func:`advise_policy` of one state (as many actions as ``delta``), on Python floats."""
    rho = (1.0 - consistency) / consistency
    top = max(delta)
    weights = [q_policy[a] * _integer_power_one(rho, top - delta[a]) for a in range(len(delta))]
    total = weights[0]
    for w in weights[1:]:
        total = total + w
    if total == 0.0:
        weights = list(q_policy)
        total = weights[0]
        for w in weights[1:]:
            total = total + w
    return [w / total for w in weights]


def draw_action(policy: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The action of each row of ``policy`` (``[n, actions]``, normalised) that the uniform ``u``
    in [0, 1) selects: the first whose cumulative probability exceeds u (the last action with a
    positive probability if rounding leaves none)."""
    p = policy.T
    cumulative = p[0]
    index = (cumulative <= u).astype(np.int64)
    for a in range(1, len(p)):  # the cumulative sums of draw_action_one, in its order
        cumulative = cumulative + p[a]
        index += cumulative <= u
    last = len(p) - 1 - np.argmax(policy[:, ::-1] > 0.0, axis=1)
    result: np.ndarray = np.where(index == len(p), last, index)
    return result


def draw_action_one(policy: list[float], u: float) -> int:
    """:func:`draw_action` of one state."""
    cumulative = 0.0
    for a in range(len(policy)):
        cumulative = cumulative + policy[a]
        if u < cumulative:
            return a
    return max(a for a in range(len(policy)) if policy[a] > 0.0)
