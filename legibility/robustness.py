"""How legible learned trajectories stay to observers who know only some of the goals.

The paper's observers know every goal; its discussion names "the robustness of the
legibility if the observer has only partial knowledge of the goals" as open. An
observer who knows the target and a subset of the other goals computes P(g) over
those goals alone, the prior renormalised over them (``inference.known_environment``);
:func:`robustness` scores trajectories under every such observer: 2^(G-1) of them. On a plane's
lattice that observer is the plane with those goals alone (``Plane.known``, laid out as the same
lattice by ``Lattice.with_goals``), and a trajectory's lambda is that plane's continuous lambda of
the polyline through the cells' centres (``Lattice.path_legibility``), never the lattice's cells.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from legibility.environment import N_ACTIONS, Cell, Environment
from legibility.inference import (
    known_environment,
    legibility_of_probabilities,
    path_indices,
    target_probability_table,
)

Known = tuple[int, ...]


def partial_observers(env: Environment) -> list[Known]:
    """Every set of known goals with the target in it: by size, then in index order (the last
    one knows every goal)."""
    others = [g for g in range(env.n_goals) if g != env.target]
    sets = [
        tuple(sorted((env.target, *chosen)))
        for size in range(len(others) + 1)
        for chosen in itertools.combinations(others, size)
    ]
    return sets


@dataclass(frozen=True)
class StrategyRobustness:
    """One strategy's trajectories under every partial observer."""

    strategy: str
    trajectories: int
    """How many trajectories (reaching the target) the means are over."""
    by_observer: list[float]
    """Mean lambda of the trajectories to each observer, in the order of ``partial_observers``."""

    @property
    def mean(self) -> float:
        return float(np.mean(self.by_observer)) if self.by_observer else float("nan")

    @property
    def worst(self) -> float:
        return float(np.min(self.by_observer)) if self.by_observer else float("nan")

    def to_dict(self) -> dict[str, object]:
        return {"strategy": self.strategy, "trajectories": self.trajectories, "mean": self.mean,
                "worst": self.worst, "by_observer": list(self.by_observer)}  # fmt: skip


def observer_scorer(env: Environment, known: Known) -> Callable[[np.ndarray], float]:
    """lambda of a path (cell indices from the start) to the observer who knows ``known``: on a
    grid from its table of P(g*) per cell, on a plane's lattice the plane's continuous model of
    those goals along the polyline through the centres."""
    if env.n_actions != N_ACTIONS:
        from legibility.lattice import Lattice  # here: a grid's robustness does not load shapely

        seen = known_environment(env, known)
        assert isinstance(seen, Lattice)
        return seen.path_legibility
    table = target_probability_table(env, known)
    return lambda cells: legibility_of_probabilities(table[cells])


def robustness(
    env: Environment, strategies: Mapping[str, Sequence[Sequence[Cell]]], observers: Sequence[Known] | None = None
) -> list[StrategyRobustness]:
    """Per strategy (a name and its trajectories, each from the start to the target, as cells of a
    grid or of a plane's lattice), the mean lambda of its trajectories to each observer of
    ``observers`` (every partial observer by default). A strategy without trajectories has NaN
    everywhere."""
    observers = partial_observers(env) if observers is None else list(observers)
    scorers = [observer_scorer(env, known) for known in observers]
    result = []
    for name, paths in strategies.items():
        indices = [path_indices(env, [(r, c) for r, c in path]) for path in paths]
        by_observer = [
            float(np.mean([score(cells) for cells in indices])) if indices else float("nan") for score in scorers
        ]
        result.append(StrategyRobustness(name, len(indices), by_observer))
    return result
