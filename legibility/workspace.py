"""A workspace: where the agent moves, of one of two kinds, behind one interface.

A grid (legibility.environment.Environment, the paper's) or a plane with polygon obstacles
(legibility.plane.Plane). Either gives its goals, the values V_g, goal inference, legibility,
the score of a path and what a page draws; ``load_workspace`` reads a file's ``kind`` (absent for
a grid) once, and nothing past it asks which kind it has. The grid's own fast paths (the tables
of legibility.inference) answer for grids, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from legibility.environment import Cell, Environment, InvalidEnvironment, read_json_file
from legibility.inference import (
    goal_probabilities,
    known_environment,
    legibility,
    legibility_of_probabilities,
    path_indices,
)

PathT = TypeVar("PathT")


class Workspace(Protocol[PathT]):
    """What every kind of workspace answers; ``PathT`` is its kind of path."""

    @property
    def kind(self) -> str: ...
    @property
    def name(self) -> str: ...
    @property
    def target(self) -> int: ...
    @property
    def n_goals(self) -> int: ...
    @property
    def prior_weights(self) -> np.ndarray: ...

    def read_path(self, raw: Any) -> PathT:
        """A path from its JSON form, or IllegalPath naming the first bad point or segment."""
        ...

    def goal_values(self, points: Any) -> np.ndarray:
        """V_g at each point (rows) for each goal (columns)."""
        ...

    def goal_probabilities(self, path: PathT) -> np.ndarray:
        """P(g | start -> point) at each point of the path (rows) for each goal (columns)."""
        ...

    def legibility(self, path: PathT) -> float: ...

    def score(self, path: PathT, *, known_goals: Sequence[int] | None = None) -> dict[str, Any]:
        """What `legibility score --json` prints for the path, for an observer who knows
        ``known_goals`` only (None: every goal)."""
        ...

    def drawing(self) -> dict[str, Any]:
        """What a page draws: the workspace's shape, start, goals (the target among them), obstacles."""
        ...

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class GridWorkspace:
    """A grid environment as a workspace: every answer is the grid's own code."""

    env: Environment

    @property
    def kind(self) -> str:
        return "grid"

    @property
    def name(self) -> str:
        return self.env.name

    @property
    def target(self) -> int:
        return self.env.target

    @property
    def n_goals(self) -> int:
        return self.env.n_goals

    @property
    def prior_weights(self) -> np.ndarray:
        return self.env.prior_weights

    def read_path(self, raw: Any) -> list[Cell]:
        return self.env.validate_path(raw)

    def goal_values(self, points: Any) -> np.ndarray:
        """d(s, g), the grid's shortest-path lengths, at each cell."""
        result: np.ndarray = self.env.goal_distances[path_indices(self.env, points)]
        return result

    def goal_probabilities(self, path: Sequence[Cell]) -> np.ndarray:
        return goal_probabilities(self.env, path)

    def legibility(self, path: Sequence[Cell]) -> float:
        return legibility(self.env, path)

    def score(self, path: Sequence[Cell], *, known_goals: Sequence[int] | None = None) -> dict[str, Any]:
        env = self.env
        seen = known_environment(env, known_goals)
        known_probabilities = goal_probabilities(seen, path)
        target_probability = known_probabilities[:, seen.target]
        # one column per goal of the environment: 0 for a goal the observer does not know
        columns = list(range(env.n_goals)) if known_goals is None else sorted(set(known_goals))
        probabilities = np.zeros((len(path), env.n_goals))
        probabilities[:, columns] = known_probabilities
        return {
            "env": env.name,
            **({} if known_goals is None else {"known_goals": columns}),
            "legibility": legibility_of_probabilities(target_probability),
            "target_probability": target_probability.tolist(),
            "goal_probabilities": probabilities.tolist(),
            "length": len(path) - 1,
            "path": [list(c) for c in path],
        }

    def drawing(self) -> dict[str, Any]:
        env = self.env
        return {
            "kind": "grid",
            "name": env.name,
            "rows": env.rows,
            "cols": env.cols,
            "start": list(env.start),
            "goals": [list(g) for g in env.goals],
            "target": env.target,
            "walls": [list(w) for w in sorted(env.walls)],
        }

    def to_dict(self) -> dict[str, Any]:
        return self.env.to_dict()


def _grid(data: dict[str, Any]) -> Workspace[Any]:
    return GridWorkspace(Environment.from_dict({k: v for k, v in data.items() if k != "kind"}))


def _plane(data: dict[str, Any]) -> Workspace[Any]:
    # imported here so that the grid commands do not pay for shapely and scipy's quadrature
    from legibility.plane import Plane

    return Plane.from_dict(data)


#: The kinds of workspace, by the file's ``kind`` (a file without one is a grid).
KINDS: dict[str, Callable[[dict[str, Any]], Workspace[Any]]] = {"grid": _grid, "plane": _plane}


def load_workspace(data: Any) -> Workspace[Any]:
    """The workspace a JSON object describes, validated by its kind's rules."""
    if not isinstance(data, dict):
        raise InvalidEnvironment("environment", "expected a JSON object")
    kind = data.get("kind", "grid")
    if kind not in KINDS:
        raise InvalidEnvironment(
            "kind", f"expected one of {', '.join(map(repr, KINDS))} (none for a grid), got {kind!r}"
        )
    return KINDS[kind](data)


def load_workspace_file(path: str | Path) -> Workspace[Any]:
    return load_workspace(read_json_file(path))


def learning_environment(workspace: Workspace[Any], *, resolution: float | None = None) -> Environment:
    """Where the learners (legibility.engines.train_sessions) move in a workspace: a grid's own
    cells, or a plane's lattice of cells of side ``resolution`` (legibility.lattice; its default
    when None), which the observers read by the plane's continuous model. ``resolution`` on a
    grid is refused: it has its cells. InvalidEnvironment names the field (``resolution`` for a
    lattice that cannot be laid)."""
    if isinstance(workspace, GridWorkspace):
        if resolution is not None:
            raise InvalidEnvironment("resolution", "a grid has its own cells; a resolution is for a plane's lattice")
        return workspace.env
    from legibility.lattice import lattice_of
    from legibility.plane import Plane

    if not isinstance(workspace, Plane):
        raise InvalidEnvironment("kind", f"no learners on a {workspace.kind}")
    return lattice_of(workspace, resolution)
