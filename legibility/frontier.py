"""The legibility frontier: the most legible path of each length, exactly.

Under the method's goal inference (and Q-OBS-D's) P(g* | prefix) depends only on
the prefix's last cell, so the legibility of s_0..s_T,

    lambda = sum_t P(g* | s_t) (T - t) / sum_t (T - t),

is a sum of per-cell terms whose weight depends on the step alone. For each
length T the best path is then a dynamic programme over (cell, step): the
best weighted sum of a prefix that is at cell c after t steps is the best of
its predecessors' plus P(g* | c) (T - t). Paths are legal moves (a blocked
move stays in place, as in the environment) that reach the target first at
step T: the target is never left once entered.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from legibility.environment import Cell, Environment
from legibility.inference import goal_probability_table, legibility


@dataclass(frozen=True)
class FrontierPoint:
    """The most legible path of one length (None when no path has that length)."""

    length: int
    legibility: float | None
    path: tuple[Cell, ...] | None

    def to_dict(self) -> dict[str, object]:
        return {
            "length": self.length,
            "legibility": self.legibility,
            "path": [list(c) for c in self.path] if self.path is not None else None,
        }


def shortest_length(env: Environment) -> int:
    """d(start, target): the number of steps of a shortest path to the target."""
    return int(env.goal_distances[env.start_index, env.target])


@lru_cache(maxsize=256)
def _predecessors(env: Environment) -> np.ndarray:
    """``[cells, k]``: the cells one move leads from into each cell, padded with ``n_cells``
    (an extra entry of score -inf), so that one gather and one max do a whole DP step."""
    n = env.n_cells
    lists: list[list[int]] = [[] for _ in range(n)]
    for source in range(n):
        for destination in env.transitions[source]:
            lists[int(destination)].append(source)
    width = max(len(x) for x in lists)
    table = np.full((n, width), n, dtype=np.int64)
    for cell, sources in enumerate(lists):
        table[cell, : len(sources)] = sources
    return table


@lru_cache(maxsize=4096)
def best_path(env: Environment, length: int) -> FrontierPoint:
    """The highest-lambda legal path of exactly ``length`` steps that first reaches the target at its end.

    Among equally legible paths it returns the one whose predecessors come
    first in the move order (deterministic). ``legibility`` is recomputed from
    the path with :func:`legibility.inference.legibility`, so it is the very
    number ``legibility score`` prints for it.
    """
    if length < shortest_length(env):
        return FrontierPoint(length, None, None)
    n, target = env.n_cells, env.target_index
    p = np.nan_to_num(goal_probability_table(env)[:, env.target], nan=0.0)
    predecessors = _predecessors(env)
    # scores[t, c]: the best sum_k P(g* | s_k) (T - k) of a prefix at cell c after t steps
    scores = np.full((length + 1, n + 1), -np.inf)
    scores[0, env.start_index] = p[env.start_index] * length
    for t in range(1, length + 1):
        scores[t - 1, target] = -np.inf  # the target ends a path: nothing continues from it
        scores[t, :n] = scores[t - 1, predecessors].max(axis=1) + p * (length - t)
    if not np.isfinite(scores[length, target]):
        return FrontierPoint(length, None, None)
    # Walk back: a predecessor whose score is the best one (the max is one of them, exactly).
    indices = [target]
    for t in range(length, 0, -1):
        candidates = predecessors[indices[-1]]
        best = scores[t - 1, candidates]
        indices.append(int(candidates[int(np.argmax(best))]))
    path = tuple(env.cell(c) for c in reversed(indices))
    return FrontierPoint(length, legibility(env, list(path)), path)


def frontier(env: Environment, *, extra: int = 6) -> list[FrontierPoint]:
    """The best path of every length from the shortest to the shortest + ``extra``."""
    if extra < 0:
        raise ValueError("extra: must be at least 0")
    shortest = shortest_length(env)
    return [best_path(env, length) for length in range(shortest, shortest + extra + 1)]


def frontier_legibility(env: Environment, length: int) -> float:
    """The frontier's lambda at ``length`` steps; NaN when no path has that length."""
    value = best_path(env, int(length)).legibility
    return float("nan") if value is None else value


def standing(env: Environment, path: Sequence[Cell]) -> dict[str, float | int | None]:
    """Where a learned trajectory stands: its length, lambda, the frontier at that length and the gap.

    A trajectory that does not end at the target has no lambda and no gap.
    """
    cells = [(r, c) for r, c in path]
    length = len(cells) - 1
    if not cells or cells[-1] != env.goals[env.target]:
        return {"length": length, "legibility": None, "frontier_legibility": None, "frontier_gap": None}
    value = legibility(env, cells)
    best = best_path(env, length).legibility
    return {
        "length": length,
        "legibility": value,
        "frontier_legibility": best,
        "frontier_gap": None if best is None else best - value,
    }
