"""The learning rule, one definition for every learner (DESIGN section 3).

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
    raise ValueError(f"shaping: unknown {shaping!r}; choose from {', '.join(SHAPINGS)}")


def maximum_one(a: float, b: float) -> float:
    """``np.maximum`` of two floats: NaN if either is NaN, else the larger, ``b`` on a tie
    (so ``maximum_one(0.0, -0.0)`` is -0.0, as numpy gives)."""
    return a if a > b or a != a else b


def row_max(values: np.ndarray) -> np.ndarray:
    """Maximum of each row of an ``[n, 4]`` array (exact, like ``max(axis=1)``).

    numpy's reductions along a short last axis are slow; four columns are not.
    """
    c = values.T
    result: np.ndarray = np.maximum(np.maximum(c[0], c[1]), np.maximum(c[2], c[3]))
    return result


def first_argmax(values: np.ndarray) -> np.ndarray:
    """Index of the first maximal entry of each row of an ``[n, 4]`` array (like ``argmax``).

    A knock-out between the pairs (0, 1) and (2, 3); strict comparisons keep
    the lower index on ties.
    """
    c = values.T
    low = np.where(c[1] > c[0], 1, 0)
    high = np.where(c[3] > c[2], 3, 2)
    return np.where(np.maximum(c[2], c[3]) > np.maximum(c[0], c[1]), high, low)


def first_argmax_one(q: FloatTable, row: int) -> int:
    """:func:`first_argmax` of row ``row`` of a flat ``[rows * 4]`` table (e.g. a memoryview of Q)."""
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
    flat = rows * N_ACTIONS + actions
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
) -> None:
    """:func:`q_update` of one step, in place on a flat ``[rows * 4]`` table (a memoryview of Q)."""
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
