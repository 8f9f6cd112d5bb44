"""The paper's simulated observers behind one vectorised interface.

An observer gives O-hat for the transition into s', judging the prefix
s_0..s_K that ends in s' (K >= 1). Observers see a batch of such prefixes at
once (:class:`Prefixes`); the step-by-step learner passes a batch of one, so
both learners evaluate the very same expressions on the very same
precomputed tables and agree bit for bit.

The human observer of the study server is not a model: its O-hat arrives
from participants' guesses and enters the learner through the same place
(``StepLearner.feedback``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from legibility.environment import Cell, Environment
from legibility.inference import (
    goal_probability_table,
    known_environment,
    legibility_of_probabilities,
    path_indices,
    prefix_legibility,
    segment_legibility,
    softmax,
    target_probability_table,
)

KnownGoals = tuple[int, ...] | None
"""The goals an observer knows (indices into each environment's goals, the target among them); None: all."""


class CellTables:
    """Per-cell tables of one or more environments stacked end to end.

    Cell ``c`` of environment ``e`` has global index ``offsets[e] + c``; one
    batch of learners can then mix environments.
    """

    def __init__(self, envs: Sequence[Environment]) -> None:
        self.envs = list(envs)
        sizes = [env.n_cells for env in self.envs]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.n_cells = int(sum(sizes))
        #: P(g* | prefix now at the cell), per global cell.
        self.p_target = np.concatenate([goal_probability_table(env)[:, env.target] for env in self.envs])
        #: next cell (local index) per global cell and action.
        self.transitions = np.concatenate([env.transitions for env in self.envs])
        #: O-hat of an observer that says nothing (Q-L), per global cell.
        self.zeros = np.zeros(self.n_cells)
        self._distance_feedback: dict[tuple[float, KnownGoals], np.ndarray] = {}
        self._p_target_known: dict[KnownGoals, np.ndarray] = {None: self.p_target}
        self._segments: tuple[np.ndarray, np.ndarray] | None = None
        self._known_integrals: dict[KnownGoals, np.ndarray] = {}

    @property
    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        """Per global cell and action, the move's duration and its segment's (A, B) (``[cells, 8]``,
        ``[cells, 8, 2]``): what Q-OBS-L's running sums read on a plane's lattice
        (legibility.lattice; computed on first use, the one costly table)."""
        if self._segments is None:
            from legibility.lattice import Lattice  # here: a grid's learners do not load shapely

            durations, integrals = [], []
            for env in self.envs:
                if not isinstance(env, Lattice):
                    raise ValueError(f"env: {env.name} is a grid; segments are a plane's lattice's")
                durations.append(env.durations)
                integrals.append(env.edge_integrals)
            self._segments = (np.concatenate(durations), np.concatenate(integrals))
        return self._segments

    def segment_integrals(self, known_goals: KnownGoals) -> np.ndarray:
        """The (A, B) of ``segments`` (``[cells, 8, 2]``) for an observer who knows ``known_goals``:
        the integrals of its P along each move (the lattice of the plane it sees)."""
        if known_goals is None:
            return self.segments[1]
        if known_goals not in self._known_integrals:
            from legibility.lattice import Lattice

            parts = []
            for env in self.envs:
                seen = known_environment(env, known_goals)
                if not isinstance(seen, Lattice):
                    raise ValueError(f"env: {env.name} is a grid; segments are a plane's lattice's")
                parts.append(seen.edge_integrals)
            self._known_integrals[known_goals] = np.concatenate(parts)
        return self._known_integrals[known_goals]

    def distance_feedback(self, sigma: float, known_goals: KnownGoals = None) -> np.ndarray:
        """exp(-sigma d(s', g*)) / sum_g exp(-sigma d(s', g)) per global cell (Q-OBS-D), the
        sum over the goals the observer knows."""
        key = (sigma, known_goals)
        if key not in self._distance_feedback:
            parts = []
            for env in self.envs:
                seen = known_environment(env, known_goals)
                d = seen.goal_distances.astype(float)
                with np.errstate(invalid="ignore"):  # walls: every distance is -1, the row is NaN
                    parts.append(softmax(-sigma * np.where(d < 0, np.inf, d))[:, seen.target])
            self._distance_feedback[key] = np.concatenate(parts)
        return self._distance_feedback[key]

    def p_target_known(self, known_goals: KnownGoals) -> np.ndarray:
        """P(g* | prefix now at the cell) per global cell, to an observer who knows ``known_goals``."""
        if known_goals not in self._p_target_known:
            self._p_target_known[known_goals] = np.concatenate(
                [target_probability_table(env, known_goals) for env in self.envs]
            )
        return self._p_target_known[known_goals]


def running_sums(p_sum: Any, kp_sum: Any, *, steps: Any, p: Any) -> tuple[Any, Any]:
    """The running sums of :class:`Prefixes` one step on, into a cell where
    P(g* | prefix) = ``p`` at step K = ``steps``: (S0 + p, S1 + K p).

    Every learner advances its sums with this (the compiled loop with the same
    two additions, held to it by the bit-for-bit tests).
    """
    return p_sum + p, kp_sum + steps * p


@dataclass(frozen=True)
class Prefixes:
    """A batch of prefixes s_0..s_K, each ending in the cell just entered."""

    tables: CellTables
    cell: np.ndarray
    """Global cell index of s' (the last point of each prefix)."""
    steps: np.ndarray
    """K, the number of steps of each prefix (>= 1)."""
    p_sum: np.ndarray
    """sum_{k=0..K} P(g* | xi_{s0->s_k}), s' included."""
    kp_sum: np.ndarray
    """sum_{k=0..K} k P(g* | xi_{s0->s_k}), s' included."""
    time: np.ndarray | None = None
    """On a plane's lattice, the prefix's duration T, and ``p_sum``, ``kp_sum`` are then the
    polyline's S0, S1 (``inference.segment_sums``); None on a grid."""


class ObserverName(StrEnum):
    """Who infers the goal: a person (the study server's human condition) or one of the
    paper's four model observers. The values are the names of the paper, the API and the export."""

    HUMAN = "human"
    Q_L = "Q-L"
    Q_OBS_D = "Q-OBS-D"
    Q_OBS_P = "Q-OBS-P"
    Q_OBS_L = "Q-OBS-L"


class Observer:
    """A simulated observer: ``feedback(prefixes)`` returns O-hat per prefix.

    An observer whose O-hat depends on the cell just entered alone says so
    with ``cell_table``; the compiled fast path then reads that table.
    """

    name: str = "observer"

    def feedback(self, prefixes: Prefixes) -> np.ndarray:
        table = self.cell_table(prefixes.tables)
        if table is None:
            raise NotImplementedError(f"{type(self).__name__} must define feedback() or cell_table()")
        result: np.ndarray = table[prefixes.cell]
        return result

    def cell_table(self, tables: CellTables) -> np.ndarray | None:
        """O-hat per global cell s' when it is a function of s' alone; None otherwise."""
        return None

    def belief_table(self, tables: CellTables) -> np.ndarray:
        """The P(g* | prefix) per global cell whose running sums :class:`Prefixes` carry for this
        observer (its known goals' one; every goal's unless it knows fewer)."""
        return tables.p_target

    def label_feedback(self, prefixes: Prefixes) -> np.ndarray:
        """What policy shaping's label compares along a step (``rule.policy_label``): the
        observer's value of the prefix ending in the cell the step entered. O-hat itself unless
        the observer's O-hat gives that cell no weight (:class:`LegibilityObserver`)."""
        return self.feedback(prefixes)

    def start_feedback(self, tables: CellTables, cells: np.ndarray) -> np.ndarray:
        """O-hat of the prefix s_0 alone (no step yet) at global cells ``cells``: what policy
        shaping compares an episode's first step with. A per-cell observer's table at s_0;
        NaN (no label on the first step) for an observer that says nothing of a 0-step prefix."""
        table = self.cell_table(tables)
        if table is None:
            return np.full(len(cells), np.nan)
        result: np.ndarray = table[cells]
        return result

    def __repr__(self) -> str:
        known = getattr(self, "known_goals", None)
        sigma = getattr(self, "sigma", None)
        fields = ([] if sigma is None else [f"sigma={sigma!r}"]) + ([] if known is None else [f"known_goals={known!r}"])
        return f"{type(self).__name__}({', '.join(fields)})"


class NoObserver(Observer):
    """Q-L: plain Q-learning, O-hat = 0."""

    name = ObserverName.Q_L

    def cell_table(self, tables: CellTables) -> np.ndarray:
        return tables.zeros


@dataclass(frozen=True, repr=False)
class DistanceObserver(Observer):
    """Q-OBS-D: a softmax over the (known) goals of -sigma times the distance from s'."""

    sigma: float = 0.3
    known_goals: KnownGoals = None
    name = ObserverName.Q_OBS_D

    def cell_table(self, tables: CellTables) -> np.ndarray:
        return tables.distance_feedback(self.sigma, self.known_goals)


@dataclass(frozen=True, repr=False)
class ProbabilityObserver(Observer):
    """Q-OBS-P: the goal-inference probability P(g* | xi_{s0->s'}) over the goals it knows."""

    known_goals: KnownGoals = None
    name = ObserverName.Q_OBS_P

    def cell_table(self, tables: CellTables) -> np.ndarray:
        return tables.p_target_known(self.known_goals)


@dataclass(frozen=True, repr=False)
class LegibilityObserver(Observer):
    """Q-OBS-L: the legibility of the prefix, O(1) from running sums.

    sum_{k=0..K} P_k (K - k) = K * sum P_k - sum k P_k over K (K + 1) / 2.
    The compiled fast path evaluates this same expression. P is over the goals it
    knows (``belief_table``: the running sums are of that P).
    """

    known_goals: KnownGoals = None
    name = ObserverName.Q_OBS_L

    def feedback(self, prefixes: Prefixes) -> np.ndarray:
        if prefixes.time is not None:  # a plane's lattice: the polyline's lambda at constant speed
            result: np.ndarray = segment_legibility(prefixes.time, prefixes.p_sum, prefixes.kp_sum)
            return result
        return prefix_legibility(prefixes.steps, p_sum=prefixes.p_sum, kp_sum=prefixes.kp_sum)

    def label_feedback(self, prefixes: Prefixes) -> np.ndarray:
        """P(g* | prefix), the estimate its legibility is made of (over the goals it knows).

        Not O-hat: the prefix legibility gives the cell just entered weight 0, so its change along
        s_K -> s_{K+1} speaks of the step before; and credited to that step (the legibility one
        step on, (K + 1) S0 - S1 over (K + 1) (K + 2) / 2) it rises whenever P stays above the
        prefix's early-weighted mean, going back and forth near the target included: such a
        cycle collected Delta in the tens of thousands (docs/policy-shaping.md)."""
        result: np.ndarray = self.belief_table(prefixes.tables)[prefixes.cell]
        return result

    def belief_table(self, tables: CellTables) -> np.ndarray:
        return tables.p_target_known(self.known_goals)

    def start_feedback(self, tables: CellTables, cells: np.ndarray) -> np.ndarray:
        """P(g* | s_0): :meth:`label_feedback` of the start alone, what the first step's label compares with."""
        result: np.ndarray = self.belief_table(tables)[cells]
        return result


def prefix_legibility_one(steps: int, *, p_sum: float, kp_sum: float) -> float:
    """``inference.prefix_legibility`` of one prefix, on Python floats (the single learner's
    Q-OBS-L; ``tests/core/test_rule.py`` holds it to the array form bit for bit)."""
    k = float(steps)
    return (k * p_sum - kp_sum) / (k * (k + 1.0) / 2.0)


#: The paper's algorithms: Q-learning with each model observer (the order of its figures).
ALGORITHMS: tuple[ObserverName, ...] = (
    ObserverName.Q_L, ObserverName.Q_OBS_D, ObserverName.Q_OBS_P, ObserverName.Q_OBS_L
)


def make_observer(name: str, *, sigma: float = 0.3, known_goals: Sequence[int] | None = None) -> Observer:
    """The simulated observer of one of the paper's algorithms, knowing ``known_goals`` (all by default)."""
    known = None if known_goals is None else tuple(sorted(set(int(g) for g in known_goals)))
    if name == ObserverName.Q_L:
        return NoObserver()
    if name == ObserverName.Q_OBS_D:
        return DistanceObserver(sigma=sigma, known_goals=known)
    if name == ObserverName.Q_OBS_P:
        return ProbabilityObserver(known_goals=known)
    if name == ObserverName.Q_OBS_L:
        return LegibilityObserver(known_goals=known)
    raise ValueError(f"algorithm: unknown {name!r}; choose from {', '.join(ALGORITHMS)}")


#: The observers whose belief over all goals has a closed form: what the analysis
#: fits to people's guesses and what the simulated participants follow.
GOAL_MODELS: tuple[ObserverName, ...] = (ObserverName.Q_OBS_P, ObserverName.Q_OBS_D, ObserverName.Q_OBS_L)


def goal_utilities(env: Environment, path: Sequence[Cell], model: str, *, sigma: float = 0.3) -> np.ndarray:
    """Per goal, the utility u_g of an observer that has seen the prefix ``path``.

    ``softmax(u)`` (rationality 1) is the observer's belief over the goals:
    Q-OBS-P: d(s0, g) - d(q, g) + log P(g), so the softmax is the goal inference;
    Q-OBS-D: -sigma d(q, g), the distance observer with the study's sigma;
    Q-OBS-L: the prefix's legibility computed with g as the target (1 for the start alone).
    """
    row, col = path[-1]
    here = env.index((row, col))
    d = env.goal_distances.astype(float)
    if model == ObserverName.Q_OBS_P:
        return np.asarray(d[env.start_index] - d[here] + np.log(env.prior_weights), dtype=float)
    if model == ObserverName.Q_OBS_D:
        return np.asarray(-sigma * d[here], dtype=float)
    if model == ObserverName.Q_OBS_L:
        p = goal_probability_table(env)[path_indices(env, [(r, c) for r, c in path])]  # [K+1, G]
        return np.array([legibility_of_probabilities(p[:, g]) for g in range(env.n_goals)])
    raise ValueError(f"model: unknown {model!r}; choose from {', '.join(GOAL_MODELS)}")
