"""A continuous workspace: legibility on a plane with polygon obstacles (docs/plane.md).

The rectangle [0, width] x [0, height] (x to the right, y up) holds a start, goals and polygon
obstacles. The agent moves at constant speed, so a trajectory's cost is its length (the paper's
sum of squared unit steps is the length of a grid path), and V_g(Q), the cost of the best
trajectory from Q to goal g, is the shortest obstacle-avoiding length. A shortest path among
polygons bends only at their corners, so the visibility graph over the corners gives V_g exactly:
D_g(c), the shortest length from corner c to g, is precomputed per goal (Dijkstra), and

    V_g(Q) = min( |Q g| if g is visible from Q,  min over visible corners c of |Q c| + D_g(c) ).

"Visible" means the open segment crosses no obstacle's interior: touching a corner or sliding
along an edge is allowed. Goal inference is the grid's with V_g for d(., g):

    P(g | S -> Q) = P(g) exp(-a (V_g(Q) - V_g(S))) / sum_h P(h) exp(-a (V_h(Q) - V_h(S)))

and the legibility of a trajectory xi of duration T is

    lambda = integral_0^T P(g* | S -> xi(t)) (T - t) dt / (T^2 / 2).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from scipy.integrate import quad_vec
from scipy.sparse.csgraph import csgraph_from_dense, dijkstra
from shapely.validation import explain_validity

from legibility.colours import GOAL_COLOURS
from legibility.environment import Environment, IllegalPath, InvalidEnvironment
from legibility.inference import check_known_goals, on_every_goal, softmax
from legibility.observers import ObserverName

Point = tuple[float, float]

# ------------------------------------------------------------------ caps and tolerances, in one place
#: At most as many goals as the participant pages have colours (legibility.colours.GOAL_COLOURS).
MAX_GOALS = len(GOAL_COLOURS)
#: Obstacles and corners (all obstacles together): the visibility graph has (corners + goals)^2
#: edges to test, so these bound the work of loading a workspace (well under a second).
MAX_OBSTACLES = 32
MAX_CORNERS = 512
#: A prior sums to 1 within this.
PRIOR_TOLERANCE = 1e-9
#: A path starts at the start within this distance (coordinates arrive as JSON decimals).
START_TOLERANCE = 1e-9
#: Absolute error asked of the quadrature of each of a segment's two integrals; lambda's error is
#: at most 4 times this (see _combine), far below the 1e-6 the spec asks.
QUADRATURE_TOLERANCE = 1e-10
#: A segment crosses an obstacle when it comes more than this inside its edges (``Plane.blocked``):
#: far below any coordinate's meaning, far above the rounding of a point placed on an edge.
INTERIOR_MARGIN = 1e-9
#: Points sampled along a segment to find where the route to a goal changes (V_g's kinks), and
#: the width to which each change is bisected before it is handed to the quadrature as a break.
KINK_SAMPLES = 33
KINK_WIDTH = 1e-7
#: ``Plane.sight_along``: how far (a share of the segment) its triangles stretch past each end, and
#: below what share of the plane's size a triangle is flat or a corner too near its target to read.
SIGHT_STRETCH = 1e-6
SIGHT_NEAR = 1e-6
#: A goal's disc on a participant's page, as a share of the plane's shorter side: a stop-mode
#: playback ends where the agent reaches the disc of the goal it ends on (the goal itself would
#: name the answer outright, as a grid's last cell would).
GOAL_RADIUS_SHARE = 0.045

KNOWN_FIELDS = (
    "kind",
    "name",
    "width",
    "height",
    "start",
    "goals",
    "target",
    "prior",
    "obstacles",
    "rationality",
)


class IllegalSegment(IllegalPath):
    """A segment of a path leaves the rectangle or crosses an obstacle. Segment i joins path[i-1]
    to path[i] (so it is named by the index of its end point)."""

    def __init__(self, index: int, message: str) -> None:
        ValueError.__init__(self, f"segment {index} {message}")
        self.index = index


@dataclass(frozen=True)
class PlanePath:
    """A polyline from the start; with ``times`` (t0 = 0 < t1 < ...) a timed path, linear in time
    between its points, else traversed at constant speed (its times are its arc lengths)."""

    points: tuple[Point, ...]
    times: tuple[float, ...] | None = None

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.points, dtype=float).reshape(-1, 2)

    @property
    def length(self) -> float:
        return float(segment_lengths(self.array).sum())

    @property
    def durations(self) -> np.ndarray:
        """How long each segment takes: its length at constant speed, else its own times."""
        if self.times is None:
            return segment_lengths(self.array)
        return np.diff(np.asarray(self.times, dtype=float))

    def points_at(self, fractions: np.ndarray) -> np.ndarray:
        """Where the agent is after each fraction f of the path's duration, (n, 2): at time f T
        along its times (at constant speed: after f of its length), linear between points."""
        fractions = np.asarray(fractions, dtype=float).reshape(-1)
        if ((fractions < 0.0) | (fractions > 1.0) | ~np.isfinite(fractions)).any():
            raise ValueError("fraction: expected numbers from 0 to 1")
        clock = np.concatenate([[0.0], np.cumsum(self.durations)])
        if clock[-1] <= 0.0:  # a path that goes nowhere is at the start all along
            return np.repeat(self.array[:1], len(fractions), axis=0)
        when = fractions * clock[-1]
        points = self.array
        return np.column_stack([np.interp(when, clock, points[:, 0]), np.interp(when, clock, points[:, 1])])

    @property
    def duration(self) -> float:
        """T: the length at constant speed, else the last time."""
        return float(self.durations.sum())

    def to_json(self) -> list[list[float]]:
        """The JSON form ``Plane.read_path`` reads: [[x, y], ...], or [[x, y, t], ...] when timed."""
        if self.times is None:
            return [[x, y] for x, y in self.points]
        return [[x, y, t] for (x, y), t in zip(self.points, self.times, strict=True)]

    def cut(self, fraction: float) -> PlanePath:
        """The prefix that ends at ``fraction`` (0..1) of the path's duration (of its length at
        constant speed): its points up to there and the point reached, linear in between."""
        durations = self.durations
        total = float(durations.sum())
        if fraction >= 1.0 or total <= 0.0:
            return self
        tau = float(max(fraction, 0.0) * total)
        begins = np.concatenate([[0.0], np.cumsum(durations)])
        j = min(int(np.searchsorted(begins, tau, side="right")) - 1, len(durations) - 1)
        u = float((tau - begins[j]) / durations[j]) if durations[j] > 0 else 0.0
        a, b = self.points[j], self.points[j + 1]
        kept = self.points[: j + 1]
        times = None if self.times is None else self.times[: j + 1]
        if u > 0.0:  # else the prefix ends on a point of the path
            kept += ((a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])),)
            times = None if times is None else (*times, float(tau))
        return PlanePath(points=kept, times=times)


def segment_lengths(points: np.ndarray) -> np.ndarray:
    """|q_{i+1} - q_i| of a polyline given as an (n, 2) array."""
    result: np.ndarray = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return result


def combine_segments(integrals: np.ndarray, durations: np.ndarray) -> float:
    """lambda from each segment's A_j = int_0^1 P(q_j(u)) du and B_j = int_0^1 u P(q_j(u)) du.

    Segment j runs from time tau_j for d_j, so its share of int P(g*) (T - t) dt is
    d_j ((T - tau_j) A_j - d_j B_j); A and B depend on the segment's ends only, so the
    constant-speed and the timed path share them. The quadrature errors e_A, e_B move lambda by
    at most 2 (e_A + e_B): sum_j d_j (T - tau_j) <= T^2 and sum_j d_j^2 <= T^2.
    """
    total = float(durations.sum())
    if total <= 0.0:
        return 1.0  # a path that goes nowhere leaves no doubt to weigh
    begins = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    share = durations * ((total - begins) * integrals[:, 0] - durations * integrals[:, 1])
    return float(share.sum() / (total * total / 2.0))


@dataclass(frozen=True)
class Plane:
    """The rectangle [0, width] x [0, height] with a start, goals, a prior and polygon obstacles."""

    name: str
    width: float
    height: float
    start: Point
    goals: tuple[Point, ...]
    target: int = 0
    obstacles: tuple[tuple[Point, ...], ...] = field(default_factory=tuple)
    prior: tuple[float, ...] | None = None
    rationality: float = 1.0

    def __post_init__(self) -> None:
        self._validate()

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dict(cls, data: Any) -> Plane:
        """Build from the JSON form of docs/plane.md, refusing what breaks a rule by its field."""
        if not isinstance(data, dict):
            raise InvalidEnvironment("environment", "expected a JSON object")
        unknown = sorted(set(data) - set(KNOWN_FIELDS))
        if unknown:
            raise InvalidEnvironment(unknown[0], "unknown field")
        if data.get("kind", "plane") != "plane":
            raise InvalidEnvironment("kind", f"expected 'plane', got {data['kind']!r}")
        for key in ("width", "height", "start", "goals"):
            if key not in data:
                raise InvalidEnvironment(key, "missing")
        name = data.get("name", "custom")
        if not isinstance(name, str) or not name:
            raise InvalidEnvironment("name", "expected a non-empty string")
        goals = _list(data["goals"], "goals", "points [x, y]")
        if not 1 <= len(goals) <= MAX_GOALS:
            raise InvalidEnvironment(
                "goals", f"expected 1 to {MAX_GOALS} goals (the pages' colours), got {len(goals)}"
            )
        obstacles = _list(data.get("obstacles", []), "obstacles", "polygons [[x, y], ...]")
        if len(obstacles) > MAX_OBSTACLES:
            raise InvalidEnvironment("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(obstacles)}")
        target = data.get("target", 0)
        if not isinstance(target, int) or isinstance(target, bool):
            raise InvalidEnvironment("target", f"expected an integer goal index, got {target!r}")
        prior = data.get("prior")
        return cls(
            name=name,
            width=_positive(data["width"], "width"),
            height=_positive(data["height"], "height"),
            start=_point(data["start"], "start"),
            goals=tuple(_point(g, f"goals[{i}]") for i, g in enumerate(goals)),
            target=target,
            obstacles=tuple(_polygon(o, f"obstacles[{i}]") for i, o in enumerate(obstacles)),
            prior=None
            if prior is None
            else tuple(_number(p, "prior") for p in _list(prior, "prior", "numbers")),
            rationality=_positive(data.get("rationality", 1.0), "rationality"),
        )

    @classmethod
    def from_grid(cls, env: Environment, *, rationality: float = 1.0) -> Plane:
        """A grid's layout as a plane of the same size, one unit a cell: cell (row, col) becomes the
        point at its centre (col + 1/2, rows - row - 1/2) (rows count down, y up), the walls the
        unit squares they cover, merged where they share an edge (a path may slide along an
        obstacle's edge, not between two walls), the goals, target and prior as they are.
        Distances become Euclidean, so V_g and lambda are the plane's, not the grid's; walls that
        meet at a corner only leave a diagonal way through that the grid's 4 moves do not."""

        def centre(cell: tuple[int, int]) -> Point:
            return (cell[1] + 0.5, env.rows - cell[0] - 0.5)

        squares = [shapely.box(x - 0.5, y - 0.5, x + 0.5, y + 0.5) for x, y in map(centre, sorted(env.walls))]
        merged = shapely.get_parts(shapely.unary_union(squares)) if squares else []
        if any(len(part.interiors) for part in merged):
            raise InvalidEnvironment("walls", "walls that enclose free cells are not a plane obstacle (no holes)")
        obstacles = tuple(
            tuple((float(x), float(y)) for x, y in part.simplify(0.0).exterior.coords[:-1]) for part in merged
        )
        return cls(
            name=env.name, width=float(env.cols), height=float(env.rows), start=centre(env.start),
            goals=tuple(centre(g) for g in env.goals), target=env.target, obstacles=obstacles, prior=env.prior,
            rationality=rationality,
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {"kind": "plane", **self.drawing(), "rationality": self.rationality}
        if self.prior is not None:
            data["prior"] = list(self.prior)
        return data

    def drawing(self) -> dict[str, Any]:
        """What a page draws: the rectangle, the start, the goals (which is the target) and the obstacles."""
        return {
            "kind": "plane",
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "start": list(self.start),
            "goals": [list(g) for g in self.goals],
            "target": self.target,
            "obstacles": [[list(c) for c in o] for o in self.obstacles],
        }

    # ---------------------------------------------------------------- validation
    def _validate(self) -> None:
        total = sum(len(o) for o in self.obstacles)
        if total > MAX_CORNERS:
            raise InvalidEnvironment("obstacles", f"at most {MAX_CORNERS} corners in all, got {total}")
        for i, polygon in enumerate(self._polygons):
            corners = self.obstacles[i]
            if len(corners) < 3:
                raise InvalidEnvironment(
                    f"obstacles[{i}]", f"a polygon needs at least 3 corners, got {len(corners)}"
                )
            for corner in corners:
                if not self._inside(corner):
                    raise InvalidEnvironment(
                        f"obstacles[{i}]", f"corner {list(corner)} is {self._outside_text}"
                    )
            if not polygon.is_valid:
                reason = explain_validity(polygon)
                raise InvalidEnvironment(f"obstacles[{i}]", f"not a simple polygon ({reason})")
        for name, point in [("start", self.start)] + [(f"goals[{i}]", g) for i, g in enumerate(self.goals)]:
            if not self._inside(point):
                raise InvalidEnvironment(name, f"point {list(point)} is {self._outside_text}")
            inside = self._containing_obstacle(point)
            if inside is not None:
                raise InvalidEnvironment(name, f"point {list(point)} is inside obstacles[{inside}]")
        self._validate_goals()
        if self.prior is not None:
            self._validate_prior(self.prior)
        if not (math.isfinite(self.rationality) and self.rationality > 0):
            raise InvalidEnvironment("rationality", f"expected a positive number, got {self.rationality!r}")
        for i, value in enumerate(self.start_values):
            if not math.isfinite(value):
                raise InvalidEnvironment(
                    f"goals[{i}]", f"point {list(self.goals[i])} is unreachable from the start"
                )

    def _validate_goals(self) -> None:
        seen: dict[Point, int] = {}
        for i, goal in enumerate(self.goals):
            if goal in seen:
                raise InvalidEnvironment(f"goals[{i}]", f"duplicate of goals[{seen[goal]}] {list(goal)}")
            if goal == self.start:
                raise InvalidEnvironment(f"goals[{i}]", "a goal cannot be the start")
            seen[goal] = i
        if not 0 <= self.target < len(self.goals):
            raise InvalidEnvironment(
                "target", f"index {self.target} is not a goal index (0..{len(self.goals) - 1})"
            )

    def _validate_prior(self, prior: tuple[float, ...]) -> None:
        if len(prior) != len(self.goals):
            raise InvalidEnvironment(
                "prior", f"expected {len(self.goals)} weights, one per goal, got {len(prior)}"
            )
        if any(not math.isfinite(p) or p < 0 for p in prior):
            raise InvalidEnvironment("prior", "weights must be finite and not negative")
        if abs(math.fsum(prior) - 1.0) > PRIOR_TOLERANCE:
            raise InvalidEnvironment(
                "prior", f"weights must sum to 1 (within {PRIOR_TOLERANCE}), got {math.fsum(prior)!r}"
            )

    @property
    def _outside_text(self) -> str:
        return f"outside the rectangle [0, {self.width:g}] x [0, {self.height:g}]"

    def _inside(self, point: Point) -> bool:
        return 0.0 <= point[0] <= self.width and 0.0 <= point[1] <= self.height

    def in_obstacles(self, points: np.ndarray) -> np.ndarray:
        """Whether each point is inside an obstacle by more than INTERIOR_MARGIN (``_interiors``):
        a point a rounding error inside an edge is on it, free space, as ``blocked`` has it (a
        lattice centre the start plus whole cells from an edge lands either side of it)."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        result = np.zeros(len(points), dtype=bool)
        for interior in self._interiors:
            result |= shapely.contains_xy(interior, points[:, 0], points[:, 1])
        return result

    def _containing_obstacle(self, point: Point) -> int | None:
        """The first obstacle whose interior holds the point (its boundary is free space)."""
        for i, polygon in enumerate(self._polygons):
            if polygon.contains(shapely.Point(point)):
                return i
        return None

    # ------------------------------------------------------------------ geometry
    @property
    def kind(self) -> str:
        return "plane"

    @property
    def n_goals(self) -> int:
        return len(self.goals)

    @cached_property
    def prior_weights(self) -> np.ndarray:
        """P(g); uniform unless the workspace gives a prior."""
        weights = (
            np.full(self.n_goals, 1.0 / self.n_goals)
            if self.prior is None
            else np.asarray(self.prior, dtype=float)
        )
        weights.setflags(write=False)
        return weights

    @cached_property
    def _polygons(self) -> np.ndarray:
        polygons = np.array(
            [shapely.Polygon(o) if len(o) >= 3 else shapely.Polygon() for o in self.obstacles], dtype=object
        )
        shapely.prepare(polygons)  # the predicates below are asked many times of the same polygons
        return polygons

    @cached_property
    def _interiors(self) -> np.ndarray:
        """Each obstacle less a margin of INTERIOR_MARGIN inside its edges: what a segment must meet
        to cross it. A point a segment reaches on an edge may land a rounding error inside the
        polygon (a lattice move along an edge does); against the polygon itself every segment from
        it would then cross, and the point would see no goal."""
        interiors: np.ndarray = shapely.buffer(self._polygons, -INTERIOR_MARGIN, join_style="mitre")
        shapely.prepare(interiors)
        return interiors

    @cached_property
    def _tree(self) -> shapely.STRtree:
        return shapely.STRtree(self._interiors)

    @cached_property
    def corners(self) -> np.ndarray:
        """Every obstacle's corners, (N, 2): the only places where a shortest path bends."""
        return np.asarray([c for o in self.obstacles for c in o], dtype=float).reshape(-1, 2)

    @cached_property
    def _goal_array(self) -> np.ndarray:
        return np.asarray(self.goals, dtype=float).reshape(-1, 2)

    def blocked(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """For segments starts[k] -> ends[k]: the first obstacle whose interior the open segment
        crosses, or -1. Touching a corner or sliding along an edge does not count: the segment
        must come INTERIOR_MARGIN inside the obstacle (``_interiors``)."""
        result = np.full(len(starts), -1, dtype=np.int64)
        if not self.obstacles or not len(starts):
            return result
        lines = shapely.linestrings(np.stack([starts, ends], axis=1))
        hit_line, hit_obstacle = self._tree.query(lines, predicate="intersects")  # met the interior
        # a segment of length 0 is a point of free space: it crosses nothing
        crossing = np.any(starts[hit_line] != ends[hit_line], axis=1)
        first = np.full(len(starts), len(self.obstacles), dtype=np.int64)
        np.minimum.at(first, hit_line[crossing], hit_obstacle[crossing])
        result[first < len(self.obstacles)] = first[first < len(self.obstacles)]
        return result

    def cut_length(self, starts: np.ndarray, ends: np.ndarray) -> float:
        """How much of the segments lies inside the obstacles they cross: how far a path is from
        clear (the optimiser's penalty; 0 for a clear path)."""
        crossed = self.blocked(starts, ends)
        hits = crossed >= 0
        lines = shapely.linestrings(np.stack([starts[hits], ends[hits]], axis=1))
        return float(shapely.length(shapely.intersection(lines, self._polygons[crossed[hits]])).sum())

    def visible(self, points: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """``visible[m, k]``: whether targets[k] is in sight from points[m] (no interior crossed)."""
        m, k = len(points), len(targets)
        starts = np.repeat(points, k, axis=0)
        ends = np.tile(targets, (m, 1))
        result: np.ndarray = (self.blocked(starts, ends) < 0).reshape(m, k)
        return result

    @cached_property
    def corner_values(self) -> np.ndarray:
        """``corner_values[c, g]`` = D_g(c): the shortest obstacle-avoiding length from corner c to
        goal g (inf where none), by Dijkstra over the visibility graph of corners and goals."""
        nodes = np.vstack([self.corners, self._goal_array])
        lengths = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)
        edges = np.where(self.visible(nodes, nodes), lengths, np.inf)
        # inf marks "no edge", so two nodes at the same place (a goal on a corner) keep their edge of length 0
        graph = csgraph_from_dense(edges, null_value=np.inf)
        n = len(self.corners)
        distances = dijkstra(graph, directed=False, indices=np.arange(n, n + self.n_goals))
        table = np.ascontiguousarray(distances[:, :n].T)
        table.setflags(write=False)
        return table

    def sight_along(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """``[m, N + G]`` int8, of each segment starts[m] -> ends[m] and each corner (then goal):
        1 when it is in sight from every point of the segment, -1 when from none, 0 when that
        depends on the point (``routes`` then asks point by point). A lattice's preparation asks
        V at some 60 points of every edge; this asks per edge instead (docs/plane.md).

        Every sight line from the segment to a target t lies in the triangle (a', b', t), the
        segment stretched by SIGHT_STRETCH at each end: when the triangle meets no obstacle's
        interior (``_interiors``), t is in sight from all of it. A connected piece of an interior
        in the triangle that reaches both of its sides through t separates t from the whole
        segment, so every sight line crosses it: t is in sight from none. A piece reaches a side
        when seen from t it covers the stretch beyond a (or b); only its corners farther than
        SIGHT_NEAR from t are read (nearer, where they fall is a rounding error's guess)."""
        targets = np.vstack([self.corners, self._goal_array])
        m, k = len(starts), len(targets)
        result = np.ones((m, k), dtype=np.int8)
        if not self.obstacles or not m:
            return result
        a, c = np.repeat(starts, k, axis=0), np.tile(targets, (m, 1))
        span = np.repeat(ends - starts, k, axis=0)
        lo, hi = a - SIGHT_STRETCH * span, a + (1.0 + SIGHT_STRETCH) * span
        area = np.abs(_cross(span, c - a))
        flat = area <= SIGHT_NEAR * np.linalg.norm(span, axis=1) * self._scale
        result.reshape(-1)[flat] = 0
        whole = np.flatnonzero(~flat)
        triangles = shapely.polygons(np.stack([lo[whole], hi[whole], c[whole], lo[whole]], axis=1))
        hit, obstacle = self._tree.query(triangles, predicate="intersects")
        pair = whole[hit]
        result.reshape(-1)[pair] = 0
        parts, part_of = shapely.get_parts(shapely.intersection(triangles[hit], self._interiors[obstacle]),
                                           return_index=True)  # fmt: skip
        xy, vertex_of = shapely.get_coordinates(parts, return_index=True)
        owner = pair[part_of[vertex_of]]
        x = xy - c[owner]
        far = np.linalg.norm(x, axis=1) > SIGHT_NEAR * self._scale
        u = _cross(x, a[owner] - c[owner]) / np.where(far, _cross(span[owner], x), 1.0)
        low = np.full(len(parts), np.inf)
        high = np.full(len(parts), -np.inf)
        np.minimum.at(low, vertex_of[far], u[far])
        np.maximum.at(high, vertex_of[far], u[far])
        covers = (low <= -SIGHT_STRETCH / 2.0) & (high >= 1.0 + SIGHT_STRETCH / 2.0)
        result.reshape(-1)[pair[part_of[covers]]] = -1
        return result

    @cached_property
    def _scale(self) -> float:
        """The plane's size: what SIGHT_NEAR is a share of."""
        return max(self.width, self.height)

    def routes(self, points: np.ndarray, *, sight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """V_g at each point (M, G), and the route each takes: the index of the first corner on its
        way to g, or N (the number of corners) when g is in sight. Where the route changes along a
        trajectory V_g may have a kink. ``sight`` (``[M, N + G]``, as ``sight_along`` gives for
        points on its segments) says which targets are known in sight (1) or hidden (-1): only
        the others are tested."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        n = len(self.corners)
        known = np.zeros((len(points), n + self.n_goals), dtype=np.int8) if sight is None else sight
        to_goal = np.linalg.norm(points[:, None, :] - self._goal_array[None, :, :], axis=2)
        in_sight = known[:, n:] > 0
        ask = np.nonzero(known[:, n:] == 0)
        in_sight[ask] = self.blocked(points[ask[0]], self._goal_array[ask[1]]) < 0
        values = np.where(in_sight, to_goal, np.inf)
        labels = np.full(values.shape, n, dtype=np.int64)
        # a goal in sight is reached straight (no route through a corner is shorter): only the
        # points that miss one need their corners, which is most of the work
        hidden = np.flatnonzero(~in_sight.all(axis=1))
        if len(hidden) and n:
            values[hidden], labels[hidden] = self._corner_routes(points[hidden], values[hidden], known=known[hidden, :n])
        return values, labels

    def _corner_routes(self, points: np.ndarray, direct: np.ndarray, *, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``routes`` of points that miss a goal: per goal the cheapest of |Q c| + D_g(c) over the
        corners c in sight, or ``direct`` (|Q g|, inf when g is hidden; label N), the lowest label
        among equals. Tested cheapest first: a corner's visibility is asked only while it is some
        goal's cheapest candidate not yet known (``known``: 1 in sight, -1 hidden, 0 not known),
        so a point tests a few corners, not all (the visibility tests are nearly all of a
        lattice's preparation)."""
        h = len(points)
        to_corner = np.linalg.norm(points[:, None, :] - self.corners[None, :, :], axis=2)
        candidates = np.concatenate([to_corner[:, :, None] + self.corner_values[None, :, :], direct[:, None, :]], axis=1)
        # the direct candidate is known: inf where its goal is hidden
        known = np.concatenate([known, np.ones((h, 1), dtype=np.int8)], axis=1)
        candidates[known < 0] = np.inf
        cost = np.empty(direct.shape)
        best = np.empty(direct.shape, dtype=np.int64)
        active = np.arange(h)  # the points some goal of which is still pending; ``candidates`` holds their rows
        while len(active):
            choice = candidates.argmin(axis=1)  # [active, G]: the first of the cheapest
            best[active] = choice
            cost[active] = np.take_along_axis(candidates, choice[:, None, :], axis=1)[:, 0, :]
            pending = (known[active[:, None], choice] == 0) & np.isfinite(cost[active])
            row, goal = np.nonzero(pending)
            asked = np.unique(np.column_stack([row, choice[row, goal]]), axis=0)
            hidden = self.blocked(points[active[asked[:, 0]]], self.corners[asked[:, 1]]) >= 0
            known[active[asked[:, 0]], asked[:, 1]] = np.where(hidden, -1, 1)
            candidates[asked[hidden, 0], asked[hidden, 1]] = np.inf
            still = pending.any(axis=1)
            active, candidates = active[still], candidates[still]
        return cost, best

    def goal_values(self, points: np.ndarray, *, sight: np.ndarray | None = None) -> np.ndarray:
        """V_g(Q) for every point (rows) and goal (columns) (``sight``: as ``routes`` takes it)."""
        return self.routes(points, sight=sight)[0]

    @cached_property
    def start_values(self) -> np.ndarray:
        """V_g(S), which every posterior is measured from."""
        values: np.ndarray = self.goal_values(np.asarray([self.start], dtype=float))[0]
        values.setflags(write=False)
        return values

    # ----------------------------------------------------------------- inference
    def probabilities_at(self, points: np.ndarray) -> np.ndarray:
        """P(g | S -> Q) for every point Q (rows) and goal g (columns): the travelled cost is the
        same for every goal and cancels, so the posterior depends on where the agent is only."""
        return self.probabilities_of_values(self.goal_values(points))

    def probabilities_of_values(self, values: np.ndarray) -> np.ndarray:
        return softmax(self.goal_logits(values, rationality=self.rationality))

    def goal_logits(self, values: np.ndarray, *, rationality: float) -> np.ndarray:
        """log P(g) - a (V_g(Q) - V_g(S)) per point (rows) and goal (columns): the posterior's
        logits at rationality a (the workspace's own, or one fitted to people's guesses)."""
        with np.errstate(divide="ignore"):  # a goal of prior 0 has logit -inf: probability 0
            log_prior = np.log(self.prior_weights)
        logits: np.ndarray = -rationality * (values - self.start_values[None, :]) + log_prior[None, :]
        return logits

    def goal_probabilities(self, path: PlanePath) -> np.ndarray:
        """P(g | S -> q_i) at each point of the path (rows) and goal (columns)."""
        return self.probabilities_at(path.array)

    def _target_probability(self, u: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        p = self.probabilities_at((a + u * (b - a))[None, :])[0, self.target]
        return np.array([p, u * p])

    def kinks(self, a: np.ndarray, b: np.ndarray) -> list[float]:
        """Brackets (u, u') of width KINK_WIDTH around the places on a -> b where a goal's route
        changes: the quadrature splits there, so each of its pieces is smooth. Found by sampling,
        so two changes closer than 1 / KINK_SAMPLES may be missed (the adaptive quadrature still
        resolves them, only with more evaluations)."""
        u = np.linspace(0.0, 1.0, KINK_SAMPLES)
        labels = self.routes(a[None, :] + u[:, None] * (b - a)[None, :])[1]
        breaks: list[float] = []
        for i in np.flatnonzero(np.any(labels[1:] != labels[:-1], axis=1)):
            lo, hi, low_label = float(u[i]), float(u[i + 1]), labels[i]
            while hi - lo > KINK_WIDTH:
                mid = (lo + hi) / 2.0
                if np.array_equal(self.routes((a + mid * (b - a))[None, :])[1][0], low_label):
                    lo = mid
                else:
                    hi = mid
            breaks += [lo, hi]
        return breaks

    def segment_integrals(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(A, B) = (int_0^1 P(g* | S -> q(u)) du, int_0^1 u P(g* | S -> q(u)) du), q(u) = a + u (b - a),
        by adaptive Gauss-Kronrod quadrature split at V's kinks."""
        if np.array_equal(a, b):
            p = float(self.probabilities_at(a[None, :])[0, self.target])
            return np.array([p, p / 2.0])
        value, _ = quad_vec(
            self._target_probability, 0.0, 1.0, args=(a, b), epsabs=QUADRATURE_TOLERANCE,
            epsrel=QUADRATURE_TOLERANCE, norm="max", points=self.kinks(a, b) or None,
        )  # fmt: skip
        result: np.ndarray = np.asarray(value, dtype=float)
        return result

    def legibility(self, path: PlanePath) -> float:
        """lambda of a path (a whole path or a prefix), at constant speed or on its own times."""
        points = path.array
        if len(points) < 2:
            return 1.0
        integrals = np.array([self.segment_integrals(a, b) for a, b in itertools.pairwise(points)])
        return combine_segments(integrals, path.durations)

    # --------------------------------------------------------------------- paths
    def read_path(self, raw: Any) -> PlanePath:
        """A path from its JSON form, [[x, y], ...] or timed [[x, y, t], ...], refused at its first
        bad point or segment: it starts at the start and stays in the rectangle, clear of obstacles."""
        if not isinstance(raw, list) or not raw:
            raise IllegalPath(0, "expected a non-empty list of points [x, y] (or [x, y, t])")
        width = len(raw[0]) if isinstance(raw[0], list) else 0
        if width not in (2, 3):
            raise IllegalPath(0, f"expected a point [x, y] or [x, y, t], got {raw[0]!r}")
        rows = []
        for i, value in enumerate(raw):
            if not isinstance(value, list) or len(value) != width:
                raise IllegalPath(
                    i, f"expected {'[x, y, t]' if width == 3 else '[x, y]'} like path[0], got {value!r}"
                )
            try:
                rows.append(tuple(_number(v, f"path[{i}]") for v in value))
            except InvalidEnvironment as exc:
                raise IllegalPath(i, exc.message) from None
        points = tuple((r[0], r[1]) for r in rows)
        if math.dist(points[0], self.start) > START_TOLERANCE:
            raise IllegalPath(0, f"a path starts at the start {list(self.start)}, not {list(points[0])}")
        times = None
        if width == 3:
            times = tuple(r[2] for r in rows)
            if times[0] != 0.0 or any(t1 <= t0 for t0, t1 in itertools.pairwise(times)):
                raise IllegalPath(0, "times must start at 0 and increase (t0 = 0 < t1 < ...)")
        self._check_segments(points)
        return PlanePath(points=points, times=times)

    def _check_segments(self, points: Sequence[Point]) -> None:
        for i in range(1, len(points)):
            a, b = points[i - 1], points[i]
            if not (self._inside(a) and self._inside(b)):
                raise IllegalSegment(
                    i,
                    f"({_show(a)} -> {_show(b)}) leaves the {self._outside_text.removeprefix('outside the ')}",
                )
        array = np.asarray(points, dtype=float)
        crossed = self.blocked(array[:-1], array[1:])
        for i in np.flatnonzero(crossed >= 0)[:1]:
            a, b = points[i], points[i + 1]
            raise IllegalSegment(int(i) + 1, f"({_show(a)} -> {_show(b)}) crosses obstacle {crossed[i]}")

    def known(self, known_goals: Sequence[int] | None) -> Plane:
        """The plane as an observer who knows only ``known_goals`` sees it (as the grid's
        ``inference.known_environment``): those goals alone, in their order, the target among
        them, the prior restricted to them and renormalised. ``self`` when every goal is known."""
        check_known_goals(self, known_goals)
        if known_goals is None or len(set(known_goals)) == self.n_goals:
            return self
        known = sorted(set(int(g) for g in known_goals))
        prior = None
        if self.prior is not None:
            total = math.fsum(self.prior[g] for g in known)
            if total <= 0.0:
                raise ValueError("known_goals: the known goals' prior weights sum to 0")
            prior = tuple(self.prior[g] / total for g in known)
        return Plane(name=self.name, width=self.width, height=self.height, start=self.start,
                     goals=tuple(self.goals[g] for g in known), target=known.index(self.target),
                     obstacles=self.obstacles, prior=prior, rationality=self.rationality)  # fmt: skip

    def score(self, path: PlanePath, *, known_goals: Sequence[int] | None = None) -> dict[str, Any]:
        """What `legibility score --json` prints for a path on a plane, for an observer who knows
        ``known_goals`` only (None: every goal): as a grid's, each goal's P at each point (0 for a
        goal the observer does not know)."""
        seen = self.known(known_goals)
        known_probabilities = seen.goal_probabilities(path)
        columns, probabilities = on_every_goal(known_probabilities, known_goals, n_goals=self.n_goals)
        return {
            **({} if known_goals is None else {"known_goals": columns}),
            "legibility": seen.legibility(path),
            "target_probability": known_probabilities[:, seen.target].tolist(),
            "goal_probabilities": probabilities.tolist(),
            "length": path.length,
        }

    def shortest_path(self) -> PlanePath:
        """A shortest path from the start to the target: straight to it when in sight, else through
        the corners of the visibility graph (Dijkstra's predecessors from the target)."""
        n = len(self.corners)
        nodes = np.vstack([self.corners, self._goal_array])
        lengths = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=2)
        graph = csgraph_from_dense(np.where(self.visible(nodes, nodes), lengths, np.inf), null_value=np.inf)
        _, predecessors = dijkstra(graph, directed=False, indices=n + self.target, return_predecessors=True)
        first = int(self.routes(np.asarray([self.start], dtype=float))[1][0, self.target])
        points = [self.start]
        node = first
        while node != n + self.target and node != n:
            points.append((float(nodes[node, 0]), float(nodes[node, 1])))
            node = int(predecessors[node])
        points.append(self.goals[self.target])
        return PlanePath(points=tuple(points))

    # -------------------------------------------------------- what people are shown
    @property
    def goal_radius(self) -> float:
        """The radius of a goal's disc on a participant's page (rounded as the lattice's centres:
        0.2745 on the page, not 0.27449999999999997)."""
        return round(GOAL_RADIUS_SHARE * min(self.width, self.height), 12)

    def shown(self) -> dict[str, Any]:
        """What a participant's page draws: the plane without its target (the task lists the goals
        in the participant's own order), and the goals' radius."""
        drawing = self.drawing()
        del drawing["target"], drawing["goals"]
        return {**drawing, "goal_radius": self.goal_radius}

    def path_json(self, path: PlanePath) -> list[list[float]]:
        return path.to_json()

    def duration(self, path: PlanePath) -> float:
        return path.duration

    def prefixes(self, path: PlanePath, fractions: Sequence[float]) -> list[tuple[float, PlanePath]]:
        """The prefixes shown at these fractions of the path's duration, each with its fraction."""
        return [(f, path.cut(f)) for f in sorted(set(fractions))]

    def prefix(self, path: PlanePath, fraction: float) -> PlanePath:
        return path.cut(fraction)

    def played(self, path: PlanePath) -> PlanePath:
        """What a stop-mode task plays of a whole path: all of it but its arrival on a goal, which
        would name the answer (it stops ``goal_radius`` short of a goal it ends on)."""
        end = path.points[-1]
        if len(path.points) < 2 or not any(math.dist(end, g) <= START_TOLERANCE for g in self.goals):
            return path
        durations = path.durations
        last = float(segment_lengths(path.array[-2:])[0])
        keep = 1.0 - min(self.goal_radius / last, 1.0) if last > 0 else 0.0
        tau = float(durations[:-1].sum() + keep * durations[-1])
        return path.cut(tau / path.duration) if path.duration > 0 else path

    def goal_utilities(self, path: PlanePath, model: str, *, sigma: float = 0.3) -> np.ndarray:
        """Per goal, the utility u_g of an observer that has seen the path (softmax(u) is its
        belief): Q-OBS-P -a (V_g(q) - V_g(S)) + log P(g), the goal inference; Q-OBS-D -sigma V_g(q)."""
        values = self.goal_values(path.array[-1:])[0]
        if model == ObserverName.Q_OBS_P:
            with np.errstate(divide="ignore"):
                result: np.ndarray = -self.rationality * (values - self.start_values) + np.log(self.prior_weights)
            return result
        if model == ObserverName.Q_OBS_D:
            return np.asarray(-sigma * values, dtype=float)
        raise ValueError(f"model: {model!r} on a plane; choose Q-OBS-P or Q-OBS-D")


def _cross(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The z of p x q, row by row."""
    result: np.ndarray = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    return result


def _show(point: Point) -> str:
    return "[" + ", ".join(f"{v:g}" for v in point) + "]"


def _list(value: Any, field_name: str, of: str) -> list[Any]:
    if not isinstance(value, list):
        raise InvalidEnvironment(field_name, f"expected a list of {of}")
    return value


def _number(value: Any, field_name: str) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise InvalidEnvironment(field_name, f"expected a finite number, got {value!r}")
    return float(value)


def _positive(value: Any, field_name: str) -> float:
    number = _number(value, field_name)
    if number <= 0:
        raise InvalidEnvironment(field_name, f"expected a positive number, got {value!r}")
    return number


def _point(value: Any, field_name: str) -> Point:
    if not isinstance(value, list) or len(value) != 2:
        raise InvalidEnvironment(field_name, f"expected a point [x, y] of two numbers, got {value!r}")
    return (_number(value[0], field_name), _number(value[1], field_name))


def _polygon(value: Any, field_name: str) -> tuple[Point, ...]:
    corners = _list(value, field_name, "corners [x, y]")
    return tuple(_point(c, f"{field_name}[{i}]") for i, c in enumerate(corners))
