"""A lattice of a plane: where the grid's learners move on a continuous workspace (docs/plane.md).

The plane's learners are the grid's (legibility.learner, legibility.engines): they need a finite
set of cells and moves. A lattice lays square cells of side ``resolution`` over the plane,
anchored so that the start is a cell centre, and joins each cell to its 8 neighbours: actions 0
up, 1 down, 2 left, 3 right (the grid's), 4 up-left, 5 up-right, 6 down-left, 7 down-right. A
move is blocked (the agent stays, as on a grid) when it leaves the rectangle, ends in a cell
whose centre is inside an obstacle (``Plane.in_obstacles``: by more than a rounding error), or
its segment crosses an obstacle's interior (decided by the plane's own ``blocked``). A goal is the cell whose centre is nearest to it.

Every observer reads the agent by the plane's continuous model, never by the lattice: P(g | S -> Q)
at a cell is the plane's at the cell's centre, Q-OBS-D's distance is V_g at the centre, and the
legibility of a lattice path (Q-OBS-L's O-hat, the greedy rollouts' lambda, the frontier) is the
plane's legibility of the polyline through the centres at constant speed. Since P depends on
where the agent is only, that integral splits per segment (legibility.plane.combine_segments):
with A, B the segment's integrals of P and u P (legibility.plane.Plane.segment_integrals, computed
once per lattice edge) and d its length, a prefix of duration T that has gone through segments
k = 1..K (segment k starting at tau_k) has

    lambda = (T S0 - S1) / (T^2 / 2),   S0 = sum_k d_k A_k,   S1 = sum_k d_k (tau_k A_k + d_k B_k),

two running sums, so every step's O-hat costs O(1) however long the prefix
(legibility.inference.segment_sums).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np

from legibility.environment import Cell, Environment, InvalidEnvironment
from legibility.inference import segment_legibility, segment_sums
from legibility.plane import Plane, Point

#: (d_row, d_col) of the 8 actions: the grid's four, then the diagonals.
LATTICE_DELTAS: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))
LATTICE_ACTIONS = len(LATTICE_DELTAS)
#: At most as many cells as the largest grid (100 x 100).
MAX_LATTICE_CELLS = 10_000
#: At most this much preparation work (``lattice_work``): the edges' integrals of P take some 4-6 us
#: a unit on a shared 2-core VM, so the largest lattice allowed prepares in about 4 s
#: (benchmarks/lattice_preparation.py, benchmarks/README.md).
MAX_LATTICE_WORK = 800_000
#: ``lattice_work``'s cost of a cell apart from visibility (its quadrature), in squared targets.
_CELL_WORK = 4
#: A cell's centre is rounded to this many decimals (the start's own coordinates are decimals): what
#: the pages, the export and `legibility score` read is what the lattice uses.
CENTRE_DECIMALS = 12
#: Cells along the longer side of the rectangle when no resolution is given.
DEFAULT_CELLS_ACROSS = 16
_SQRT2 = math.sqrt(2.0)
#: Slack in deciding that a centre on the rectangle's edge is inside it (coordinates are decimals).
_EDGE = 1e-9


def default_resolution(plane: Plane) -> float:
    """The cell side when none is asked: the longer side over ``DEFAULT_CELLS_ACROSS``."""
    return max(plane.width, plane.height) / DEFAULT_CELLS_ACROSS


def _layout(plane: Plane, resolution: float) -> tuple[int, int, Cell]:
    """(rows, cols, the start's cell) of the lattice of side ``resolution`` anchored at the start."""
    sx, sy = plane.start
    r0 = math.floor((plane.height - sy) / resolution + _EDGE)
    c0 = math.floor(sx / resolution + _EDGE)
    rows = r0 + math.floor(sy / resolution + _EDGE) + 1
    cols = c0 + math.floor((plane.width - sx) / resolution + _EDGE) + 1
    return rows, cols, (r0, c0)


def lattice_work(plane: Plane, cells: int) -> int:
    """What preparing a lattice of ``cells`` costs, in units: cells x (corners + goals + 4)^2.
    Nearly all of it is the edges' integrals of P (``Lattice.edge_integrals``): per edge, each
    target (corner or goal) is tested for sight (``Plane.sight_along``), and each point of the
    quadrature weighs every corner for every goal; measured, per cell it grows as the square of
    the targets (benchmarks/lattice_preparation.py)."""
    targets = len(plane.corners) + plane.n_goals
    return cells * (targets + _CELL_WORK) ** 2


def _too_big(plane: Plane, resolution: float) -> str | None:
    """Why a lattice of ``resolution`` is over a cap (cells, or preparation work), or None."""
    rows, cols, _ = _layout(plane, resolution)
    cells = rows * cols
    if cells > MAX_LATTICE_CELLS:
        return f"{resolution:g} gives {rows} x {cols} cells, more than {MAX_LATTICE_CELLS}"
    if lattice_work(plane, cells) > MAX_LATTICE_WORK:
        targets = len(plane.corners) + plane.n_goals
        return (f"{resolution:g} gives {cells} cells; with {len(plane.corners)} corners and {plane.n_goals} goals that "
                f"is {cells} x ({targets} + {_CELL_WORK})^2 = {lattice_work(plane, cells):,} units of preparation, "
                f"more than {MAX_LATTICE_WORK:,} (some seconds)")  # fmt: skip
    return None


def _coarser_that_passes(plane: Plane, resolution: float) -> float:
    """The first resolution (2 digits) coarser than ``resolution`` within both caps."""
    coarser = resolution
    while True:  # ends: a lattice of one cell is within the caps
        coarser *= 1.02
        unit = 10.0 ** (math.floor(math.log10(coarser)) - 1)
        shown = float(f"{math.ceil(coarser / unit) * unit:.2g}")
        if _too_big(plane, shown) is None:
            return shown


def _centres(plane: Plane, resolution: float, *, cols: int, n_cells: int, start: Cell) -> np.ndarray:
    rows_, cols_ = np.divmod(np.arange(n_cells), cols)
    sx, sy = plane.start
    centres = np.column_stack([sx + (cols_ - start[1]) * resolution, sy + (start[0] - rows_) * resolution])
    # the start plus a whole number of cells, rounded: 3.4, not 3.4000000000000004, in every use alike
    return np.round(centres, CENTRE_DECIMALS)


def _nearest(point: Point, *, resolution: float, rows: int, cols: int, start: Cell, origin: Point) -> Cell:
    # a point halfway between two centres goes to the one right of it or above it
    col = start[1] + math.floor((point[0] - origin[0]) / resolution + 0.5)
    row = start[0] - math.floor((point[1] - origin[1]) / resolution + 0.5)
    return (min(max(row, 0), rows - 1), min(max(col, 0), cols - 1))


@dataclass(frozen=True, kw_only=True)
class Lattice(Environment):
    """The 8-connected lattice of side ``resolution`` of a plane: a grid ``Environment`` (cells
    (row, col), row 0 at the top; its walls the cells whose centre is inside an obstacle) whose
    moves, values and inference are the plane's, so the grid's learners and tables read it as
    they read a grid. Build it with :func:`lattice_of`."""

    plane: Plane
    resolution: float

    @classmethod
    def build(cls, plane: Plane, resolution: float) -> Lattice:
        if not (isinstance(resolution, int | float) and math.isfinite(resolution) and resolution > 0):
            raise InvalidEnvironment("resolution", f"expected a positive number, got {resolution!r}")
        resolution = float(resolution)
        problem = _too_big(plane, resolution)
        if problem is not None:
            raise InvalidEnvironment(
                "resolution", f"{problem}: use a coarser one, e.g. {_coarser_that_passes(plane, resolution):g}"
            )
        rows, cols, start = _layout(plane, resolution)
        centres = _centres(plane, resolution, cols=cols, n_cells=rows * cols, start=start)
        walls = frozenset((int(i) // cols, int(i) % cols) for i in np.flatnonzero(plane.in_obstacles(centres)))
        goals = tuple(
            _nearest(g, resolution=resolution, rows=rows, cols=cols, start=start, origin=plane.start) for g in plane.goals
        )
        return cls(name=plane.name, rows=rows, cols=cols, start=start, goals=goals, target=plane.target, walls=walls,
                   prior=plane.prior, plane=plane, resolution=resolution)  # fmt: skip

    def _validate(self) -> None:
        seen: dict[Cell, int] = {}
        for i, cell in enumerate(self.goals):
            where = f"goals[{i}] {list(self.plane.goals[i])}"
            at = f"at resolution {self.resolution:g}: use a finer one"
            if cell == self.start:
                raise InvalidEnvironment("resolution", f"{where} falls in the same lattice cell as the start {at}")
            if cell in seen:
                raise InvalidEnvironment(
                    "resolution", f"{where} falls in the same lattice cell as goals[{seen[cell]}] {at}"
                )
            if cell in self.walls or not self.reachable[self.index(cell)]:
                raise InvalidEnvironment("resolution", f"{where}: its lattice cell is blocked or out of reach {at}")
            seen[cell] = i

    def with_goals(self, known: list[int]) -> Lattice:
        """The lattice of the plane an observer who knows only ``known`` sees (``Plane.known``):
        the same cells and moves, those goals' cells, their P and V (the prior renormalised)."""
        plane = self.plane.known(known)
        return dataclasses.replace(self, goals=tuple(self.goals[g] for g in known), target=known.index(self.target),
                                   prior=plane.prior, plane=plane)  # fmt: skip

    # ------------------------------------------------------------------ layout
    @property
    def n_actions(self) -> int:
        return LATTICE_ACTIONS

    @property
    def rationality(self) -> float:
        return self.plane.rationality

    @cached_property
    def prior_weights(self) -> np.ndarray:
        """The plane's P(g), as it is (a plane's prior sums to 1 already)."""
        return self.plane.prior_weights

    def point(self, cell: Cell) -> Point:
        """The centre of a cell, in the plane's coordinates."""
        x, y = self.centres[self.index(cell)]
        return (float(x), float(y))

    @cached_property
    def centres(self) -> np.ndarray:
        """``[n_cells, 2]``: every cell's centre (x, y)."""
        result = _centres(self.plane, self.resolution, cols=self.cols, n_cells=self.n_cells, start=self.start)
        result.setflags(write=False)
        return result

    def points(self, indices: Any) -> list[list[float]]:
        """A path of cell indices as the plane's points [x, y] (what `legibility score` reads)."""
        result: list[list[float]] = self.centres[np.asarray(indices, dtype=np.int64)].tolist()
        return result

    def points_of_cells(self, cells: Any) -> list[list[float]]:
        """A path of cells [row, col] (as a run or a snippet stores it) as the plane's points."""
        return self.points([self.index((int(row), int(col))) for row, col in cells])

    def trajectory(self, indices: Any) -> list[list[float]]:  # type: ignore[override]
        """A learned trajectory in its workspace's JSON form: the plane's points."""
        return self.points(indices)

    def nearest_cell(self, point: Point) -> Cell:
        return _nearest(point, resolution=self.resolution, rows=self.rows, cols=self.cols, start=self.start,
                        origin=self.plane.start)  # fmt: skip

    @cached_property
    def free(self) -> np.ndarray:
        """Whether each cell's centre is clear of every obstacle's interior."""
        result = np.ones(self.n_cells, dtype=bool)
        result[[self.index(w) for w in self.walls]] = False
        return result

    # ------------------------------------------------------------------ moves
    @cached_property
    def transitions(self) -> np.ndarray:
        """``transitions[s, a]``: the cell reached from ``s`` by action ``a`` (``s`` when blocked)."""
        n = self.n_cells
        rows, cols = np.divmod(np.arange(n), self.cols)
        table = np.repeat(np.arange(n)[:, None], LATTICE_ACTIONS, axis=1)
        for a, (dr, dc) in enumerate(LATTICE_DELTAS):
            r, c = rows + dr, cols + dc
            inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
            candidate = np.where(inside, r * self.cols + c, 0)
            ok = inside & self.free & self.free[candidate]
            sources = np.flatnonzero(ok)
            crossed = self.plane.blocked(self.centres[sources], self.centres[candidate[sources]])
            ok[sources[crossed >= 0]] = False
            table[ok, a] = candidate[ok]
        table.setflags(write=False)
        return table

    @cached_property
    def durations(self) -> np.ndarray:
        """``[n_cells, 8]``: the length of each move's segment (0 for a blocked move, which stays)."""
        moved = self.transitions != np.arange(self.n_cells)[:, None]
        step = np.where(np.arange(LATTICE_ACTIONS) < 4, 1.0, math.sqrt(2.0)) * self.resolution
        result: np.ndarray = np.where(moved, step[None, :], 0.0)
        result.setflags(write=False)
        return result

    def move(self, cell: Cell, action: int) -> Cell:
        return self.cell(int(self.transitions[self.index(cell), action]))

    @cached_property
    def reachable(self) -> np.ndarray:
        """Whether each cell can be reached from the start by lattice moves."""
        result: np.ndarray = self.moves_from_start() >= 0
        return result

    # ------------------------------------------------------------------ values
    @cached_property
    def goal_distances(self) -> np.ndarray:
        """``[n_cells, G]``: V_g at each cell's centre (the plane's); -1 where a cell is blocked or
        out of reach (the grid's mark: those rows are NaN in the probability tables)."""
        table = np.full((self.n_cells, self.n_goals), -1.0)
        usable = np.flatnonzero(self.reachable)
        values = self.plane.goal_values(self.centres[usable])
        table[usable] = np.where(np.isfinite(values), values, -1.0)
        table.setflags(write=False)
        return table

    @cached_property
    def edge_integrals(self) -> np.ndarray:
        """``[n_cells, 8, 2]``: (A, B) of each move's segment (``segments_integrals``), once per
        lattice edge: the way back a -> b of b -> a has A' = A and B' = int_0^1 u P(q(1 - u)) du
        = A - B. A blocked move (a point) has (P, P / 2), as ``Plane.segment_integrals`` gives."""
        n = self.n_cells
        table = np.zeros((n, LATTICE_ACTIONS, 2))
        with np.errstate(invalid="ignore"):  # blocked cells: every V is inf, the row is NaN
            p = self.plane.probabilities_of_values(np.where(self.goal_distances < 0, np.inf, self.goal_distances))
        stay = np.nan_to_num(p[:, self.target])
        table[:, :, 0], table[:, :, 1] = stay[:, None], stay[:, None] / 2.0
        sources, actions = np.nonzero(self.reachable[:, None] & (self.transitions > np.arange(n)[:, None]))
        ends = self.transitions[sources, actions]  # each edge once, from its lower end
        integrals = segments_integrals(self.plane, self.centres[sources], self.centres[ends])
        table[sources, actions] = integrals
        reverse = np.array([1, 0, 3, 2, 7, 6, 5, 4])
        table[ends, reverse[actions], 0] = integrals[:, 0]
        table[ends, reverse[actions], 1] = integrals[:, 0] - integrals[:, 1]
        table.setflags(write=False)
        return table

    def path_legibility(self, indices: Any) -> float:
        """lambda of a lattice path (cell indices from the start): ``segment_sums`` over its moves."""
        cells = np.asarray(indices, dtype=np.int64)
        if len(cells) < 2:
            return 1.0
        actions = self.actions_of(cells)
        time, s0, s1 = 0.0, 0.0, 0.0
        for s, a in zip(cells[:-1], actions, strict=True):
            time, s0, s1 = segment_sums(time, s0, s1, duration=float(self.durations[s, a]),
                                        integrals=self.edge_integrals[s, a])  # fmt: skip
        return float(segment_legibility(time, s0, s1))

    def sampled_legibility(self, p_target: np.ndarray, cells: Any) -> float:
        """lambda of a lattice path for an observer known only at the cells' centres (``p_target``
        per cell, e.g. a fitted model of people): the polyline's, its P linear along each move
        between the centres' values (A = (p0 + p1) / 2, B = p0 / 6 + p1 / 3)."""
        cells = np.asarray(cells, dtype=np.int64)
        time, s0, s1 = 0.0, 0.0, 0.0
        for s, c, a in zip(cells[:-1], cells[1:], self.actions_of(cells), strict=True):
            p0, p1 = float(p_target[s]), float(p_target[c])
            time, s0, s1 = segment_sums(time, s0, s1, duration=float(self.durations[s, a]),
                                        integrals=np.array([(p0 + p1) / 2.0, p0 / 6.0 + p1 / 3.0]))  # fmt: skip
        return float(segment_legibility(time, s0, s1))

    def cell_points(self) -> np.ndarray:
        return np.array(self.centres)

    def goal_points(self) -> np.ndarray:
        return np.array(self.plane.goals, dtype=float)

    def actions_of(self, cells: np.ndarray) -> list[int]:
        """The action of each move of a path of cells (a stay: the first action that stays)."""
        actions = []
        for s, c in itertools.pairwise(cells):
            found = np.flatnonzero(self.transitions[s] == c)
            if not len(found):
                raise ValueError(f"path: {list(self.cell(s))} -> {list(self.cell(c))} is not a lattice move")
            actions.append(int(found[0]))
        return actions

    def length_of(self, straight: int, diagonal: int) -> float:
        """The length of a lattice path of ``straight`` and ``diagonal`` moves: h (straight + sqrt(2) diagonal)."""
        return self.resolution * (straight + _SQRT2 * diagonal)

    def to_dict(self) -> dict[str, Any]:
        return {**self.plane.to_dict(), "resolution": self.resolution}

    def describe(self) -> dict[str, Any]:
        """What results say of the lattice: its resolution and size."""
        return {"resolution": self.resolution, "rows": self.rows, "cols": self.cols}


def lattice_of(plane: Plane, resolution: float | None = None) -> Lattice:
    """The lattice of a plane at ``resolution`` (``default_resolution`` when None)."""
    return Lattice.build(plane, default_resolution(plane) if resolution is None else resolution)


# ------------------------------------------------------ every edge's integrals at once
#: Gauss-Legendre rules of 20 and 10 nodes on [-1, 1]: a piece's integral is the 20-node one,
#: its error bounded by the difference of the two (the 20-node rule is far better than that).
_NODES_20, _WEIGHTS_20 = np.polynomial.legendre.leggauss(20)
_NODES_10, _WEIGHTS_10 = np.polynomial.legendre.leggauss(10)
#: Halvings at most before a piece is taken as it is (never reached on a lattice's short edges).
_MAX_ROUNDS = 40


def segment_kinks(plane: Plane, starts: np.ndarray, ends: np.ndarray, *, sight: np.ndarray | None = None) -> list[list[float]]:
    """``Plane.kinks`` of every segment starts[k] -> ends[k] at once: the same samples (KINK_SAMPLES
    along each) and the same bisection to KINK_WIDTH, each round one ``routes`` call for all
    (``sight``: ``plane.sight_along(starts, ends)``, computed here when None)."""
    from legibility.plane import KINK_SAMPLES, KINK_WIDTH

    m = len(starts)
    sight = plane.sight_along(starts, ends) if sight is None else sight
    u = np.linspace(0.0, 1.0, KINK_SAMPLES)
    along = starts[:, None, :] + u[None, :, None] * (ends - starts)[:, None, :]
    labels = plane.routes(along.reshape(-1, 2), sight=np.repeat(sight, KINK_SAMPLES, axis=0))[1]
    labels = labels.reshape(m, KINK_SAMPLES, -1)
    edge, i = np.nonzero(np.any(labels[:, 1:] != labels[:, :-1], axis=2))
    lo, hi, low_label = u[i].copy(), u[i + 1].copy(), labels[edge, i]
    while len(edge) and (hi - lo).max() > KINK_WIDTH:
        mid = (lo + hi) / 2.0
        here = plane.routes(starts[edge] + mid[:, None] * (ends - starts)[edge], sight=sight[edge])[1]
        same = np.all(here == low_label, axis=1)
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    breaks: list[list[float]] = [[] for _ in range(m)]
    for e, a, b in zip(edge.tolist(), lo.tolist(), hi.tolist(), strict=True):
        breaks[e] += [a, b]
    return breaks


def segments_integrals(plane: Plane, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``[m, 2]``: ``Plane.segment_integrals`` of every segment starts[k] -> ends[k] at once.

    The plane's adaptive quadrature asks for P one point per call (half a millisecond each, some
    80 points a segment: 17 s for the 400 edges of a 10 x 11 lattice); this one evaluates every
    piece of every edge in one call per round: each segment is split at its kinks
    (``segment_kinks``), each piece integrated by 20-node Gauss-Legendre and halved until it
    agrees with the 10-node rule within QUADRATURE_TOLERANCE times its width (so each integral
    is within QUADRATURE_TOLERANCE, as the plane's). tests/core/test_lattice.py holds lattice
    paths' lambda to the plane's own quadrature within 1e-9.
    """
    from legibility.plane import QUADRATURE_TOLERANCE

    m = len(starts)
    result = np.zeros((m, 2))
    sight = plane.sight_along(starts, ends)  # per edge, not per point (the work is visibility)
    cuts = [sorted({0.0, 1.0, *b}) for b in segment_kinks(plane, starts, ends, sight=sight)]
    edge = np.concatenate([np.full(len(c) - 1, k) for k, c in enumerate(cuts)]).astype(np.int64)
    lo = np.concatenate([c[:-1] for c in cuts])
    hi = np.concatenate([c[1:] for c in cuts])
    nodes = np.concatenate([_NODES_20, _NODES_10])
    for round_ in range(_MAX_ROUNDS):
        if not len(edge):
            break
        half = (hi - lo) / 2.0
        u = (lo + hi)[:, None] / 2.0 + half[:, None] * nodes[None, :]
        points = starts[edge][:, None, :] + u[..., None] * (ends - starts)[edge][:, None, :]
        values = plane.goal_values(points.reshape(-1, 2), sight=np.repeat(sight[edge], len(nodes), axis=0))
        p = plane.probabilities_of_values(values)[:, plane.target].reshape(len(edge), len(nodes))
        f = np.stack([p, u * p], axis=2)  # [pieces, nodes, (P, u P)]
        fine = half[:, None] * np.einsum("n,pnk->pk", _WEIGHTS_20, f[:, :20])
        coarse = half[:, None] * np.einsum("n,pnk->pk", _WEIGHTS_10, f[:, 20:])
        done = np.abs(fine - coarse).max(axis=1) <= QUADRATURE_TOLERANCE * (hi - lo)
        if round_ == _MAX_ROUNDS - 1:
            done[:] = True
        np.add.at(result, edge[done], fine[done])
        mid = (lo + hi) / 2.0
        keep = ~done
        edge = np.concatenate([edge[keep], edge[keep]])
        lo, hi = np.concatenate([lo[keep], mid[keep]]), np.concatenate([mid[keep], hi[keep]])
    return result


# ------------------------------------------------------------------ the frontier
@dataclass(frozen=True)
class LatticeFrontierPoint:
    """The most legible lattice path with ``straight`` straight and ``diagonal`` diagonal moves
    (so of length h (straight + sqrt(2) diagonal)), first reaching the target at its end."""

    straight: int
    diagonal: int
    length: float
    legibility: float
    path: tuple[int, ...]
    """Cell indices from the start."""

    def to_dict(self, lattice: Lattice) -> dict[str, Any]:
        return {"length": self.length, "straight": self.straight, "diagonal": self.diagonal,
                "steps": self.straight + self.diagonal, "legibility": self.legibility,
                "path": lattice.points(self.path)}  # fmt: skip


#: Actions by kind of move: the straight ones, then the diagonals (the walk back tries them in this order).
_KINDS = ((0, range(4), 1.0), (1, range(4, 8), _SQRT2))


def move_counts(lattice: Lattice, cells: Any) -> tuple[int, int]:
    """(straight, diagonal) moves of a lattice path (a stay is neither)."""
    cells = np.asarray(cells, dtype=np.int64)
    actions = np.asarray(lattice.actions_of(cells), dtype=np.int64)
    moved = cells[1:] != cells[:-1]
    return int((moved & (actions < 4)).sum()), int((moved & (actions >= 4)).sum())


def _edge_weight(lattice: Lattice, sources: Any, action: int, *, total: float, begin: float, duration: float) -> Any:
    """A move's share of int P(g*) (T - t) dt: d ((T - tau) A - d B) (``combine_segments``' term)."""
    integrals = lattice.edge_integrals[sources, action]
    return duration * ((total - begin) * integrals[..., 0] - duration * integrals[..., 1])


def _layers(lattice: Lattice, straight: int, diagonal: int) -> np.ndarray:
    """``score[a, b, c]``: the best share of a prefix at cell c after a straight and b diagonal
    moves, of a path of ``straight`` and ``diagonal`` in all (its T fixed); -inf where none."""
    h, n, target = lattice.resolution, lattice.n_cells, lattice.target_index
    total = lattice.length_of(straight, diagonal)
    moved = lattice.transitions != np.arange(n)[:, None]
    score = np.full((straight + 1, diagonal + 1, n), -np.inf)
    score[0, 0, lattice.start_index] = 0.0
    for steps in range(1, straight + diagonal + 1):
        for a in range(max(0, steps - diagonal), min(straight, steps) + 1):
            b, layer = steps - a, score[a, steps - a]
            for kind, actions, unit in _KINDS:
                pa, pb = (a - 1, b) if kind == 0 else (a, b - 1)
                if pa < 0 or pb < 0:
                    continue
                before = score[pa, pb].copy()
                before[target] = -np.inf  # the target ends a path: nothing continues from it
                begin = h * (pa + _SQRT2 * pb)
                for action in actions:
                    sources = np.flatnonzero(moved[:, action] & np.isfinite(before))
                    weight = _edge_weight(lattice, sources, action, total=total, begin=begin, duration=unit * h)
                    np.maximum.at(layer, lattice.transitions[sources, action], before[sources] + weight)
    return score


@lru_cache(maxsize=4096)
def best_lattice_path(lattice: Lattice, straight: int, diagonal: int) -> LatticeFrontierPoint | None:
    """The highest-lambda lattice path of ``straight`` and ``diagonal`` moves that first reaches
    the target at its end (None when there is none): exact, a dynamic programme over (cell,
    straight moves, diagonal moves), since the share of each move depends on where it starts in
    time only (a prefix's time is its counts of each kind). Among equally legible paths the walk
    back takes straight moves first, then the action order, then the lowest cell."""
    score = _layers(lattice, straight, diagonal)
    h, target = lattice.resolution, lattice.target_index
    if not np.isfinite(score[straight, diagonal, target]):
        return None
    total = lattice.length_of(straight, diagonal)
    cells, (a, b) = [target], (straight, diagonal)
    while (a, b) != (0, 0):
        here, found = cells[-1], None
        for kind, actions, unit in _KINDS:
            pa, pb = (a - 1, b) if kind == 0 else (a, b - 1)
            if found is not None or pa < 0 or pb < 0:
                continue
            begin = h * (pa + _SQRT2 * pb)
            for action in actions:
                sources = np.flatnonzero((lattice.transitions[:, action] == here) & (np.arange(lattice.n_cells) != here))
                sources = sources[(sources != target) & np.isfinite(score[pa, pb, sources])]
                weight = _edge_weight(lattice, sources, action, total=total, begin=begin, duration=unit * h)
                hit = np.flatnonzero(score[pa, pb, sources] + weight == score[a, b, here])
                if len(hit):
                    found = (int(sources[hit[0]]), pa, pb)
                    break
        assert found is not None  # the max is one of its candidates, exactly
        cells.append(found[0])
        a, b = found[1], found[2]
    path = tuple(reversed(cells))
    return LatticeFrontierPoint(straight, diagonal, total, lattice.path_legibility(path), path)


@lru_cache(maxsize=256)
def shortest_lattice_path(lattice: Lattice) -> tuple[int, ...]:
    """A shortest lattice path from the start to the target (moves of length h and sqrt(2) h)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    n = lattice.n_cells
    moved = lattice.transitions != np.arange(n)[:, None]
    rows = np.repeat(np.arange(n), lattice.n_actions).reshape(n, -1)[moved]
    graph = csr_matrix((lattice.durations[moved], (rows, lattice.transitions[moved])), shape=(n, n))
    _, predecessors = dijkstra(graph, indices=lattice.start_index, return_predecessors=True)
    cells = [lattice.target_index]
    while cells[-1] != lattice.start_index:
        cells.append(int(predecessors[cells[-1]]))
    return tuple(reversed(cells))


def lattice_frontier(lattice: Lattice, *, extra: int = 6) -> list[LatticeFrontierPoint]:
    """The most legible path of every mix of moves whose length is from the shortest to the
    shortest + ``extra`` steps h, by length (the mixes no path has are left out)."""
    if extra < 0:
        raise ValueError("extra: must be at least 0")
    shortest = move_counts(lattice, shortest_lattice_path(lattice))
    low = shortest[0] + _SQRT2 * shortest[1]
    high = low + extra + 1e-9
    mixes = [(a, b) for b in range(int(high / _SQRT2) + 1) for a in range(int(high - _SQRT2 * b) + 1)
             if a + _SQRT2 * b >= low - 1e-9]  # fmt: skip
    mixes.sort(key=lambda m: (m[0] + _SQRT2 * m[1], m[1]))
    return [point for a, b in mixes if (point := best_lattice_path(lattice, a, b)) is not None]


def lattice_standing(lattice: Lattice, cells: Any) -> tuple[float, float, float]:
    """Where a learned lattice trajectory that reaches the target stands: (the shortest lattice
    length, the best lambda of a path of its own mix of moves, so of its length, and the gap)."""
    straight, diagonal = move_counts(lattice, cells)
    shortest = lattice.length_of(*move_counts(lattice, shortest_lattice_path(lattice)))
    best = best_lattice_path(lattice, straight, diagonal)
    value = lattice.path_legibility(cells)
    frontier = float("nan") if best is None else best.legibility
    return shortest, frontier, frontier - value


def lattice_trajectory_standing(lattice: Lattice, cells: Any, *, reached: bool) -> tuple[float, float, float, float]:
    """A learned lattice trajectory's (length, shortest lattice length, frontier lambda, gap): its
    length is the polyline's (moves of h and sqrt(2) h), and it stands against the best lattice
    path of its own mix of moves (``lattice_standing``); NaN but the length when it does not reach."""
    length = lattice.length_of(*move_counts(lattice, cells))
    if not reached:
        nan = float("nan")
        return length, nan, nan, nan
    return (length, *lattice_standing(lattice, cells))
