"""The most legible path on a plane within a length budget (docs/plane.md, `legibility legible`).

In the spirit of Dragan & Srinivasa's constrained legibility optimisation: K free interior
waypoints between the start and the target, lambda maximised subject to length <= (1 + slack) L0
(L0 the shortest length), waypoints inside the rectangle (bounds; the rectangle is convex, so the
segments stay in it too) and segments clear of the obstacles (a path that crosses one scores
worse than any clear path). SLSQP from the shortest path first (the plain waypoint optimiser),
then from copies of it perturbed by a seeded Generator; the best clear path that keeps the
budget wins, and the shortest path itself when nothing beats it.

Inside the optimiser lambda is a fixed Gauss-Legendre rule per segment: a smooth function of the
waypoints, cheap to differentiate by finite differences. What is returned is scored again by the
adaptive quadrature of ``Plane.legibility``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize

from legibility.plane import Plane, PlanePath, combine_segments, segment_lengths

#: Free interior waypoints of `legible` by default, and at most.
DEFAULT_WAYPOINTS = 6
MAX_WAYPOINTS = 32
#: The slack s of the length budget (1 + s) L0, at most.
MAX_SLACK = 10.0
#: Optimiser runs: from the shortest path, then from perturbed copies of it.
RESTARTS = 4
#: Standard deviation of a restart's perturbation of each waypoint, as a share of L0 (halved
#: until the perturbed path is clear of the obstacles).
PERTURBATION = 0.05
#: Gauss-Legendre nodes per segment inside the optimiser (exact to the last digits on smooth
#: stretches; kinks of V cost it little accuracy and nothing in smoothness that matters here).
GAUSS_NODES = 16
#: The optimiser aims this much inside the budget, so that its last iterate keeps it exactly.
BUDGET_MARGIN = 1e-9
MAX_ITERATIONS = 200

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(GAUSS_NODES)
_U = (_NODES + 1.0) / 2.0  # on [0, 1]
_W = _WEIGHTS / 2.0


@dataclass(frozen=True)
class LegiblePath:
    """What `legibility legible --json` prints."""

    path: PlanePath
    legibility: float
    length: float
    shortest_length: float
    shortest_legibility: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": [list(p) for p in self.path.points],
            "legibility": self.legibility,
            "length": self.length,
            "shortest_length": self.shortest_length,
            "shortest_legibility": self.shortest_legibility,
        }


def rule_integrals(plane: Plane, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Each segment's (A, B) of ``combine_segments`` by the fixed Gauss-Legendre rule."""
    nodes = starts[:, None, :] + _U[None, :, None] * (ends - starts)[:, None, :]
    p = plane.probabilities_at(nodes.reshape(-1, 2))[:, plane.target].reshape(len(starts), GAUSS_NODES)
    return np.stack([p @ _W, p @ (_W * _U)], axis=1)


def rule_legibility(plane: Plane, points: np.ndarray) -> float:
    """lambda of the constant-speed polyline ``points`` by the fixed Gauss-Legendre rule."""
    return combine_segments(rule_integrals(plane, points[:-1], points[1:]), segment_lengths(points))


def initial_waypoints(shortest: np.ndarray, count: int) -> np.ndarray:
    """``count`` interior waypoints on the shortest polyline: its corners (all of them, even past
    ``count``: without one the path would cut through an obstacle) and the rest spread over its
    pieces in proportion to their lengths, evenly along each."""
    pieces = segment_lengths(shortest)
    extra = max(count - (len(shortest) - 2), 0)
    # largest remainder: each piece gets its share of the extra points, rounded so they add up
    share = extra * pieces / pieces.sum()
    per_piece = np.floor(share).astype(int)
    per_piece[np.argsort(per_piece - share)[: extra - per_piece.sum()]] += 1
    waypoints: list[np.ndarray] = []
    for j, n in enumerate(per_piece):
        a, b = shortest[j], shortest[j + 1]
        waypoints += [a + (b - a) * (i / (n + 1)) for i in range(1, n + 1)]
        if j + 1 < len(shortest) - 1:
            waypoints.append(b)  # the corner the piece ends on
    return np.asarray(waypoints, dtype=float).reshape(-1, 2)


@dataclass
class _Search:
    """One optimiser run's objective, remembering the best clear path within budget it has seen
    (SLSQP's last iterate may be worse than one it passed through, or break the budget by a hair)."""

    plane: Plane
    budget: float
    best: np.ndarray | None = None
    best_value: float = -math.inf
    cache: dict[bytes, np.ndarray] = field(default_factory=dict)

    def path(self, x: np.ndarray) -> np.ndarray:
        start = np.asarray(self.plane.start, dtype=float)
        target = np.asarray(self.plane.goals[self.plane.target], dtype=float)
        return np.vstack([start, x.reshape(-1, 2), target])

    def objective(self, x: np.ndarray) -> float:
        points = self.path(x)
        if (self.plane.blocked(points[:-1], points[1:]) >= 0).any():
            # worse than any clear path (-lambda <= 0), and the more so the deeper it cuts
            return 1.0 + self.plane.cut_length(points[:-1], points[1:])
        value = combine_segments(self._integrals(points), segment_lengths(points))
        if value > self.best_value and segment_lengths(points).sum() <= self.budget:
            self.best, self.best_value = x.copy(), value
        return -value

    def _integrals(self, points: np.ndarray) -> np.ndarray:
        """The rule's (A, B) per segment, remembered by the segment's ends: a finite-difference
        step moves one waypoint, so all but two segments are the ones just computed."""
        keys = [points[j : j + 2].tobytes() for j in range(len(points) - 1)]
        new = [j for j, key in enumerate(keys) if key not in self.cache]
        if new:
            found = rule_integrals(self.plane, points[new], points[[j + 1 for j in new]])
            self.cache.update(zip((keys[j] for j in new), found, strict=True))
        return np.array([self.cache[key] for key in keys])

    def slack(self, x: np.ndarray) -> float:
        return self.budget * (1.0 - BUDGET_MARGIN) - float(segment_lengths(self.path(x)).sum())


def optimise_waypoints(
    plane: Plane, initial: np.ndarray, *, budget: float
) -> tuple[np.ndarray | None, float]:
    """The plain waypoint optimiser: SLSQP from ``initial`` (K x 2 interior waypoints), maximising
    the rule's lambda with length <= ``budget``. The best clear path within budget it evaluated
    (interior waypoints) and its rule lambda; None when it saw none."""
    search = _Search(plane=plane, budget=budget)
    bounds = [(0.0, plane.width), (0.0, plane.height)] * len(initial)
    minimize(
        search.objective, initial.ravel(), method="SLSQP", bounds=bounds,
        constraints=[{"type": "ineq", "fun": search.slack}], options={"maxiter": MAX_ITERATIONS, "ftol": 1e-9},
    )  # fmt: skip
    return (None if search.best is None else search.best.reshape(-1, 2)), search.best_value


def _restart_points(
    plane: Plane, initial: np.ndarray, *, rng: np.random.Generator, scale: float
) -> np.ndarray:
    """``initial`` perturbed by the Generator, clipped to the rectangle, the perturbation halved
    until the path is clear (at worst ``initial`` itself). Every draw is made whatever the geometry,
    so the restarts of a seed are the same draws on any workspace of the same waypoint count."""
    noise = rng.normal(scale=scale, size=initial.shape)
    limits = np.array([plane.width, plane.height])
    search = _Search(plane=plane, budget=math.inf)
    for halving in range(6):
        candidate: np.ndarray = np.clip(initial + noise / 2.0**halving, 0.0, limits)
        points = search.path(candidate)
        if (plane.blocked(points[:-1], points[1:]) < 0).all():
            return candidate
    return initial


def most_legible_path(
    plane: Plane, *, slack: float, waypoints: int = DEFAULT_WAYPOINTS, seed: int = 0, restarts: int = RESTARTS
) -> LegiblePath:
    """The most legible path from the start to the target no longer than (1 + slack) x the
    shortest one found by ``restarts`` deterministic runs; never less legible than the shortest."""
    shortest = plane.shortest_path()
    shortest_length = shortest.length
    shortest_legibility = plane.legibility(shortest)
    budget = (1.0 + slack) * shortest_length
    initial = initial_waypoints(shortest.array, waypoints)
    rng = np.random.default_rng(seed)
    best, best_value = shortest, shortest_legibility
    for run in range(restarts):
        start = (
            initial
            if run == 0
            else _restart_points(plane, initial, rng=rng, scale=PERTURBATION * shortest_length)
        )
        found, _ = optimise_waypoints(plane, start, budget=budget)
        if found is None:
            continue
        candidate = PlanePath(
            points=tuple((float(x), float(y)) for x, y in _Search(plane, budget).path(found))
        )
        value = plane.legibility(candidate)  # the adaptive quadrature decides, not the rule
        if value > best_value and candidate.length <= budget:
            best, best_value = candidate, value
    return LegiblePath(
        path=best,
        legibility=best_value,
        length=best.length,
        shortest_length=shortest_length,
        shortest_legibility=shortest_legibility,
    )
