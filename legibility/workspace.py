"""A workspace: where the agent moves, of one of two kinds, behind one interface.

A grid (legibility.environment.Environment, the paper's) or a plane with polygon obstacles
(legibility.plane.Plane). Either gives its goals, the values V_g, goal inference, legibility,
the score of a path and what a page draws; ``load_workspace`` reads a file's ``kind`` (absent for
a grid) once, and nothing past it asks which kind it has. The grid's own fast paths (the tables
of legibility.inference) answer for grids, bit for bit.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from legibility.environment import (
    PRESETS,
    Cell,
    Environment,
    InvalidEnvironment,
    cached_environment,
    read_json_file,
)
from legibility.inference import (
    goal_probabilities,
    known_environment,
    legibility,
    legibility_of_probabilities,
    on_every_goal,
    path_indices,
)
from legibility.observers import goal_utilities as observer_utilities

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

    def shown(self) -> dict[str, Any]:
        """What a participant's page draws: the drawing without the target and the goals (a task
        lists the goals in the participant's own order and colours)."""
        ...

    def path_json(self, path: PathT) -> list[Any]:
        """The JSON form ``read_path`` reads back."""
        ...

    def duration(self, path: PathT) -> float:
        """How long the path takes: a grid path's steps, a plane path's length (or its last time)."""
        ...

    def prefixes(self, path: PathT, fractions: Sequence[float]) -> list[tuple[float, PathT]]:
        """The distinct prefixes a judgement study shows at these fractions of the path, each
        with the fraction of the path it shows."""
        ...

    def prefix(self, path: PathT, fraction: float) -> PathT:
        """The part of the path shown at ``fraction`` (0..1) of it."""
        ...

    def played(self, path: PathT) -> PathT:
        """What a stop-mode task plays of a whole path: all but its arrival on a goal."""
        ...

    def goal_utilities(self, path: PathT, model: str, *, sigma: float = 0.3) -> np.ndarray:
        """Per goal, the utility of an observer (Q-OBS-P, Q-OBS-D) who has seen the path:
        softmax(u) is its belief."""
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
        columns, probabilities = on_every_goal(known_probabilities, known_goals, n_goals=env.n_goals)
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

    def shown(self) -> dict[str, Any]:
        env = self.env
        return {"kind": "grid", "rows": env.rows, "cols": env.cols,
                "walls": [list(w) for w in sorted(env.walls)], "start": list(env.start)}  # fmt: skip

    def path_json(self, path: Sequence[Cell]) -> list[Any]:
        return [list(c) for c in path]

    def duration(self, path: Sequence[Cell]) -> float:
        return float(len(path) - 1)

    def prefixes(self, path: Sequence[Cell], fractions: Sequence[float]) -> list[tuple[float, list[Cell]]]:
        """Each fraction's number of steps rounded (at least one step), each length once."""
        steps = len(path) - 1
        lengths = sorted({max(1, round(f * steps)) for f in fractions})
        return [(k / steps if steps else 1.0, list(path[: k + 1])) for k in lengths]

    def prefix(self, path: Sequence[Cell], fraction: float) -> list[Cell]:
        return list(path[: round(fraction * (len(path) - 1)) + 1])

    def played(self, path: Sequence[Cell]) -> list[Cell]:
        """The path without its last cell when that is a goal (it would name the answer)."""
        return list(path[:-1]) if len(path) > 1 and tuple(path[-1]) in self.env.goals else list(path)

    def goal_utilities(self, path: Sequence[Cell], model: str, *, sigma: float = 0.3) -> np.ndarray:
        return observer_utilities(self.env, path, model, sigma=sigma)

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


def target_probability_at(
    workspace: Workspace[Any], path: Any, fraction: float, *, shown_goals: Sequence[int] | None = None
) -> float:
    """P(g* | S -> xi(fraction T)): the model's belief in the target once the path has been seen
    up to ``fraction`` of its duration (what a judgement's answer is set beside), for a
    participant shown ``shown_goals`` only (None: every goal; ``shown_target_probability``)."""
    shown = workspace.prefix(path, fraction)
    return shown_target_probability(workspace.goal_probabilities(shown)[-1], target=workspace.target,
                                    shown_goals=shown_goals)  # fmt: skip


def shown_target_probability(probabilities: np.ndarray, *, target: int, shown_goals: Sequence[int] | None) -> float:
    """P(g*) for an observer shown only ``shown_goals`` (None: every goal): the posterior
    ``probabilities`` (one per goal) renormalised over them. The same as masking the others'
    logits to -inf (``legibility.plane_fit.Answers``, the analysis' fit) and as the prior
    restricted to them and renormalised (``Plane.known``, ``inference.known_environment``)."""
    if shown_goals is None:
        return float(probabilities[target])
    return float(probabilities[target] / probabilities[list(shown_goals)].sum())


@lru_cache(maxsize=128)
def _workspace_from_json(text: str) -> Workspace[Any]:
    return load_workspace(json.loads(text))


def cached_workspace(data: str | dict[str, Any]) -> Workspace[Any]:
    """The workspace of a preset's name or of a JSON object seen before, without validating it
    again (workspaces are immutable; a plane's visibility graph is built once). A grid is the
    one ``cached_environment`` keeps, so grids share their tables with the code that reads them."""
    if isinstance(data, str):
        return GridWorkspace(PRESETS[data])
    if data.get("kind", "grid") == "grid":
        return GridWorkspace(cached_environment({k: v for k, v in data.items() if k != "kind"}))
    return _workspace_from_json(json.dumps(data, sort_keys=True))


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


def cached_learning_environment(data: dict[str, Any]) -> Environment:
    """The environment a learner's state names (``Environment.to_dict``, or a lattice's: its
    plane's with its ``resolution``), one instance per data seen (``cached_environment``'s
    rule: a server restoring learners step after step reuses one, and its tables)."""
    if data.get("kind", "grid") == "grid":
        return cached_environment({k: v for k, v in data.items() if k != "kind"})
    return _lattice_from_json(json.dumps(data, sort_keys=True))


@lru_cache(maxsize=64)
def _lattice_from_json(text: str) -> Environment:
    data = json.loads(text)
    resolution = data.pop("resolution", None)
    return learning_environment(cached_workspace(data), resolution=resolution)
