"""The learning rule, one definition for every learner (DESIGN section 3).

The step learner (:class:`legibility.learner.StepLearner`, a batch of one)
and the numpy lockstep engine (``legibility.engines.lockstep``) evaluate these
very expressions, on Python floats or numpy arrays alike, so they agree bit
for bit. The compiled loop (``legibility/engines/_kernel.c``) cannot call
Python: it repeats them expression for expression, and
``tests/test_learner.py`` holds it to these functions bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from legibility.environment import N_ACTIONS
from legibility.parameters import SHAPINGS, Shaping


def step_reward(terminated: Any, revisit: Any, *, r_goal: Any, r_step: Any, r_revisit: Any) -> Any:
    """The environment's reward r: r_g on the target, r_p2 on an already visited cell, r_p otherwise."""
    return np.where(terminated, r_goal, np.where(revisit, r_revisit, r_step))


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
