"""Grid environments: layout, validation, shortest-path distances and presets.

Cells are ``(row, col)``, row 0 at the top; actions are 0 up, 1 down, 2 left,
3 right. A move off the grid or into a wall leaves the agent where it is.
Everything the learners need per step (transitions, distances, goal
probabilities) is precomputed once here as small numpy tables, so that the
batched fast path and the step-by-step learner read the very same numbers.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Any

import numpy as np

Cell = tuple[int, int]

#: (d_row, d_col) of actions 0 up, 1 down, 2 left, 3 right.
ACTION_DELTAS: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))
N_ACTIONS = 4


class InvalidEnvironment(ValueError):
    """An environment definition is invalid; ``field`` names the offending field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class IllegalPath(ValueError):
    """A path is not a sequence of legal moves; ``index`` is the first bad point."""

    def __init__(self, index: int, message: str) -> None:
        super().__init__(f"path[{index}]: {message}")
        self.index = index


def _cell(value: Any, field_name: str) -> Cell:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise InvalidEnvironment(field_name, f"expected a cell [row, col] of two integers, got {value!r}")
    return (int(value[0]), int(value[1]))


def read_json_file(path: str | Path) -> Any:
    """The JSON of an environment (or workspace) file; a file that cannot be read or parsed is
    refused as field ``file``."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InvalidEnvironment("file", f"cannot read {path}: {exc.strerror}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidEnvironment("file", f"{path} is not valid JSON: {exc.msg} (line {exc.lineno})") from None


@dataclass(frozen=True)
class Environment:
    """A grid with a start, goals (one of them the target), walls and a goal prior."""

    name: str
    rows: int
    cols: int
    start: Cell
    goals: tuple[Cell, ...]
    target: int = 0
    walls: frozenset[Cell] = field(default_factory=frozenset)
    prior: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        self._validate()

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dict(cls, data: Any) -> Environment:
        """Build from the JSON form of the method (docs/method.md), validating every field."""
        if not isinstance(data, dict):
            raise InvalidEnvironment("environment", "expected a JSON object")
        known = {"name", "rows", "cols", "start", "goals", "target", "walls", "prior"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidEnvironment(unknown[0], "unknown field")
        for key in ("rows", "cols", "start", "goals"):
            if key not in data:
                raise InvalidEnvironment(key, "missing")
        name = data.get("name", "custom")
        if not isinstance(name, str) or not name:
            raise InvalidEnvironment("name", "expected a non-empty string")
        for key in ("rows", "cols"):
            value = data[key]
            if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= 100:
                raise InvalidEnvironment(key, f"expected an integer from 1 to 100, got {value!r}")
        goals_raw = data["goals"]
        if not isinstance(goals_raw, list) or len(goals_raw) < 1:
            raise InvalidEnvironment("goals", "expected a non-empty list of cells")
        goals = tuple(_cell(g, f"goals[{i}]") for i, g in enumerate(goals_raw))
        walls_raw = data.get("walls", [])
        if not isinstance(walls_raw, list):
            raise InvalidEnvironment("walls", "expected a list of cells")
        walls = frozenset(_cell(w, f"walls[{i}]") for i, w in enumerate(walls_raw))
        target = data.get("target", 0)
        if not isinstance(target, int) or isinstance(target, bool):
            raise InvalidEnvironment("target", f"expected an integer goal index, got {target!r}")
        prior = data.get("prior")
        if prior is not None:
            if not isinstance(prior, list) or not all(
                isinstance(p, int | float) and not isinstance(p, bool) for p in prior
            ):
                raise InvalidEnvironment("prior", "expected a list of numbers, one per goal")
            prior = tuple(float(p) for p in prior)
        return cls(
            name=name,
            rows=data["rows"],
            cols=data["cols"],
            start=_cell(data["start"], "start"),
            goals=goals,
            target=target,
            walls=walls,
            prior=prior,
        )

    @classmethod
    def from_file(cls, path: str | Path) -> Environment:
        return cls.from_dict(read_json_file(path))

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "name": self.name,
            "rows": self.rows,
            "cols": self.cols,
            "start": list(self.start),
            "goals": [list(g) for g in self.goals],
            "target": self.target,
            "walls": [list(w) for w in sorted(self.walls)],
        }
        if self.prior is not None:
            data["prior"] = list(self.prior)
        return data

    # ---------------------------------------------------------------- validation
    def _inside(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.rows and 0 <= cell[1] < self.cols

    def _validate(self) -> None:
        for name, cell in [("start", self.start)] + [(f"goals[{i}]", g) for i, g in enumerate(self.goals)]:
            if not self._inside(cell):
                raise InvalidEnvironment(
                    name, f"cell {list(cell)} is outside the {self.rows}x{self.cols} grid"
                )
        for wall in sorted(self.walls):
            if not self._inside(wall):
                raise InvalidEnvironment(
                    "walls", f"cell {list(wall)} is outside the {self.rows}x{self.cols} grid"
                )
        if self.start in self.walls:
            raise InvalidEnvironment("start", f"cell {list(self.start)} is a wall")
        seen: dict[Cell, int] = {}
        for i, goal in enumerate(self.goals):
            if goal in self.walls:
                raise InvalidEnvironment(f"goals[{i}]", f"cell {list(goal)} is a wall")
            if goal in seen:
                raise InvalidEnvironment(f"goals[{i}]", f"duplicate of goals[{seen[goal]}] {list(goal)}")
            if goal == self.start:
                raise InvalidEnvironment(f"goals[{i}]", "a goal cannot be the start cell")
            seen[goal] = i
        if not 0 <= self.target < len(self.goals):
            raise InvalidEnvironment(
                "target", f"index {self.target} is not a goal index (0..{len(self.goals) - 1})"
            )
        if self.prior is not None:
            if len(self.prior) != len(self.goals):
                raise InvalidEnvironment(
                    "prior", f"expected {len(self.goals)} weights, one per goal, got {len(self.prior)}"
                )
            if any(not np.isfinite(p) or p <= 0 for p in self.prior):
                raise InvalidEnvironment("prior", "weights must be finite and positive")
        distances = self._bfs(self.start)
        for i, goal in enumerate(self.goals):
            if distances[self.index(goal)] < 0:
                raise InvalidEnvironment(f"goals[{i}]", f"cell {list(goal)} is unreachable from the start")

    # --------------------------------------------------------------- geometry
    @property
    def n_actions(self) -> int:
        """Moves per cell (a plane's lattice, legibility.lattice, has 8): the learners size Q by it."""
        return N_ACTIONS

    @property
    def rationality(self) -> float:
        """The goal inference's rationality: 1 on a grid (the method's); a plane's own on its lattice."""
        return 1.0

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    @property
    def n_goals(self) -> int:
        return len(self.goals)

    def index(self, cell: Cell) -> int:
        return cell[0] * self.cols + cell[1]

    def cell(self, index: int) -> Cell:
        return (int(index) // self.cols, int(index) % self.cols)

    @cached_property
    def goal_indices(self) -> frozenset[int]:
        """Cell indices of the goals (a readable prefix never ends on one)."""
        return frozenset(self.index(g) for g in self.goals)

    @property
    def start_index(self) -> int:
        return self.index(self.start)

    @property
    def target_index(self) -> int:
        """Cell index of the target goal."""
        return self.index(self.goals[self.target])

    def move(self, cell: Cell, action: int) -> Cell:
        dr, dc = ACTION_DELTAS[action]
        nxt = (cell[0] + dr, cell[1] + dc)
        if not self._inside(nxt) or nxt in self.walls:
            return cell
        return nxt

    @cached_property
    def transitions(self) -> np.ndarray:
        """``transitions[s, a]``: the cell index reached from cell ``s`` by action ``a``."""
        table = np.empty((self.n_cells, N_ACTIONS), dtype=np.int64)
        for s in range(self.n_cells):
            for a in range(N_ACTIONS):
                table[s, a] = self.index(self.move(self.cell(s), a))
        table.setflags(write=False)
        return table

    def _bfs(self, source: Cell) -> np.ndarray:
        """Moves from ``source`` to each cell (-1: out of reach), by the workspace's own moves
        (``transitions``: a grid's 4, a plane's lattice's 8)."""
        dist = np.full(self.n_cells, -1, dtype=np.int64)
        dist[self.index(source)] = 0
        queue = deque([self.index(source)])
        while queue:
            s = queue.popleft()
            for nxt in self.transitions[s]:
                if dist[nxt] < 0:
                    dist[nxt] = dist[s] + 1
                    queue.append(int(nxt))
        return dist

    def moves_from_start(self) -> np.ndarray:
        """Moves from the start to each cell (-1: out of reach)."""
        return self._bfs(self.start)

    @cached_property
    def goal_distances(self) -> np.ndarray:
        """``goal_distances[s, g]``: shortest-path length d(s, g); -1 where unreachable."""
        table = np.stack([self._bfs(g) for g in self.goals], axis=1)
        table.setflags(write=False)
        return table

    def with_goals(self, known: list[int]) -> Environment:
        """The environment with the goals ``known`` alone (sorted indices, the target among them),
        the prior restricted to them: what ``inference.known_environment`` gives an observer who
        knows only those (a plane's lattice gives the lattice of the plane that observer sees)."""
        return Environment(
            name=self.name, rows=self.rows, cols=self.cols, start=self.start, goals=tuple(self.goals[g] for g in known),
            target=known.index(self.target), walls=self.walls,
            prior=None if self.prior is None else tuple(self.prior[g] for g in known),
        )

    @cached_property
    def prior_weights(self) -> np.ndarray:
        """P(g), normalised; uniform unless the environment gives a prior."""
        weights = np.ones(self.n_goals) if self.prior is None else np.asarray(self.prior, dtype=float)
        weights = np.asarray(weights / weights.sum())
        weights.setflags(write=False)
        return weights

    def cell_points(self) -> np.ndarray:
        """``[n_cells, 2]``: where each cell is, for straight-line features (a grid: (row, col);
        a plane's lattice: its centres in the plane's coordinates)."""
        return np.array([self.cell(i) for i in range(self.n_cells)], dtype=float)

    def goal_points(self) -> np.ndarray:
        """``[G, 2]``: where the goals are, in ``cell_points``' coordinates."""
        return np.array(self.goals, dtype=float)

    def trajectory(self, indices: Any) -> list[list[int]]:
        """A learned trajectory (cell indices) in its JSON form: cells [row, col]."""
        result: list[list[int]] = np.column_stack(np.divmod(np.asarray(indices, dtype=np.int64), self.cols)).tolist()
        return result

    def is_legal_step(self, a: Cell, b: Cell) -> bool:
        """Whether ``b`` can follow ``a``: an action leads there (staying only when blocked)."""
        return any(self.move(a, action) == b for action in range(self.n_actions))

    def validate_path(self, path: Any) -> list[Cell]:
        """Check that ``path`` starts at the start and each step is a legal move."""
        if not isinstance(path, list) or not path:
            raise IllegalPath(0, "expected a non-empty list of cells [row, col]")
        cells: list[Cell] = []
        for i, value in enumerate(path):
            try:
                cell = _cell(value, f"path[{i}]")
            except InvalidEnvironment:
                raise IllegalPath(i, f"expected a cell [row, col] of two integers, got {value!r}") from None
            if not self._inside(cell):
                raise IllegalPath(i, f"cell {list(cell)} is outside the {self.rows}x{self.cols} grid")
            if cell in self.walls:
                raise IllegalPath(i, f"cell {list(cell)} is a wall")
            if i == 0 and cell != self.start:
                raise IllegalPath(0, f"a path starts at the start {list(self.start)}, not {list(cell)}")
            if i > 0 and not self.is_legal_step(cells[-1], cell):
                raise IllegalPath(i, f"{list(cells[-1])} -> {list(cell)} is not a legal move")
            cells.append(cell)
        return cells


@lru_cache(maxsize=128)
def _environment_from_json(text: str) -> Environment:
    return Environment.from_dict(json.loads(text))


def cached_environment(data: dict[str, Any]) -> Environment:
    """``Environment.from_dict`` for data seen before, without validating it again.

    Environments are immutable, and their tables (distances, transitions) are
    computed once per instance: a server restoring learners step after step
    reuses one instance.
    """
    return _environment_from_json(json.dumps(data, sort_keys=True))


def _preset(name: str, target: Cell, alternatives: list[Cell]) -> Environment:
    return Environment(name=name, rows=9, cols=9, start=(8, 4), goals=(target, *alternatives), target=0)


#: The five environments of the paper, reconstructed from its text (the method, docs/method.md).
PRESETS: dict[str, Environment] = {
    env.name: env
    for env in (
        _preset("env1", (2, 7), [(2, 1)]),
        _preset("env2", (2, 7), [(2, 1), (0, 4)]),
        _preset("env3", (5, 8), [(2, 1), (0, 4)]),
        _preset("env4", (0, 1), [(2, 1), (0, 4)]),
        _preset("env5", (1, 4), [(4, 1), (4, 7)]),
    )
}


def get_preset(name: str) -> Environment:
    try:
        return PRESETS[name]
    except KeyError:
        raise InvalidEnvironment(
            "env", f"unknown environment {name!r}; presets are {', '.join(PRESETS)}"
        ) from None
