"""The step-by-step Q-learner the study server drives, and greedy evaluation.

One learner is one *run*: a Q-table trained over a number of episodes. The
server drives it one step at a time and may wait hours for a person between
``propose()`` (which snippet needs feedback) and ``feedback(o_hat)`` (apply
the shaped Q-update and move on). Its whole state serialises to JSON and
restores exactly; its random numbers are a pure function of
(seed, run, episode, step), so a restored learner continues as if nothing
happened, and it agrees bit for bit with the batched fast path
(``legibility.engines``).

A single learner takes one step at a time, where numpy's per-call cost would
be nearly all of the work, so it runs on Python scalars: the ``*_one`` twins
of ``legibility.rule``, ``legibility.randomness`` and
``observers.prefix_legibility_one``, Python lists of the environment's tables,
and a flat memoryview of its (numpy) Q-table. ``advance_with_model`` takes a
stretch of model-answered steps in one call (what the server's fallback
observer does between two snippets people judge).
"""

from __future__ import annotations

import binascii
import json
import sys
import threading
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import cycle, islice, pairwise
from typing import Any, NamedTuple, Protocol, TypeVar

import numpy as np

from legibility.environment import N_ACTIONS, Cell, Environment
from legibility.inference import legibility_of_probabilities, segment_legibility, segment_sums
from legibility.observers import (
    CellTables,
    DistanceObserver,
    LegibilityObserver,
    NoObserver,
    Observer,
    Prefixes,
    ProbabilityObserver,
    prefix_legibility_one,
    running_sums,
)
from legibility.parameters import SHAPINGS, LearningParameters, Shaping
from legibility.randomness import (
    explore_and_action_one,
    explore_threshold,
    initial_q_table,
    step_bits_one,
    stream_key,
)
from legibility.rule import (
    FloatTable,
    advise_policy,
    advise_policy_one,
    boltzmann_policy,
    boltzmann_policy_one,
    draw_action_one,
    first_argmax,
    first_argmax_one,
    policy_label_one,
    q_update_one,
    shaped_reward_one,
    step_reward_one,
)
from legibility.workspace import cached_learning_environment

STATE_VERSION = 1
_TWO_TO_MINUS_53 = 2.0**-53
_T = TypeVar("_T")
_LITTLE_ENDIAN = sys.byteorder == "little"


@lru_cache(maxsize=256)
def cell_tables(env: Environment) -> CellTables:
    """The per-cell tables of one environment (cached: environments are immutable)."""
    return CellTables([env])


@dataclass(frozen=True)
class Snippet:
    """The prefix s_0..s_K of the current episode that ends in the proposed cell s'."""

    episode: int
    steps: int
    """K, the number of steps (the prefix has K + 1 points)."""
    action: int
    """The action that leads from s_{K-1} to s'."""
    indices: tuple[int, ...]
    """Cell indices of s_0..s_K."""
    env: Environment = field(repr=False, compare=False)

    @property
    def cells(self) -> tuple[Cell, ...]:
        """The prefix as (row, col) cells (built on demand: model observers never need it)."""
        return tuple(self.env.cell(c) for c in self.indices)


@dataclass(frozen=True)
class GreedyRollout:
    """The greedy (epsilon = 0) evaluation of a learner."""

    cells: list[Cell]
    reached: bool
    legibility: float | None
    """lambda of the trajectory; None when it does not reach the target."""


@dataclass(frozen=True)
class StepOutcome:
    reward: float
    """The environment's reward r (without shaping)."""
    o_hat: float
    terminated: bool
    truncated: bool
    episode: int
    """The episode the step belonged to."""


class EpisodeEnd(NamedTuple):
    """How an episode ended, on the record of its last step (what the server's episode row stores)."""

    terminated: bool
    """It entered the target."""
    truncated: bool
    """It reached ``max_steps`` without entering the target."""
    trajectory: tuple[int, ...]
    """The episode's cells s_0..s_T, local indices (``env.cell`` gives (row, col))."""
    greedy: GreedyRollout
    """The greedy rollout of the Q-table right after the episode's last update."""


class StepRecord(NamedTuple):
    """One model-answered step of :meth:`StepLearner.advance_with_model` (a server feedback row)."""

    seq: int
    """``steps_trained`` before the step."""
    episode: int
    step: int
    """K: the step's prefix s_0..s_K ends in the cell it entered."""
    o_hat: float
    end: EpisodeEnd | None
    """Set on an episode's last step, None otherwise."""


class PrefixTest(Protocol):
    """``advance_with_model``'s cheap stop test of the proposed step's prefix s_0..s_K: told the
    episode, K (``steps``), whether any cell of the prefix is not s_0 (``moved``) and s_K
    (``last``, a local cell index) - what a ``Snippet`` would say, without building one (and
    its K + 1 cells) before every step."""

    def __call__(self, *, episode: int, steps: int, moved: bool, last: int) -> bool: ...


_new_tuple = tuple.__new__


def is_readable_end(env: Environment, *, cells: int, moved: bool, last: int, max_snippet_cells: int) -> bool:
    """Whether people can be shown a prefix told by what it reads (``planning.is_readable_prefix``
    of its cells): its number of ``cells`` (K + 1), whether any of them is not the start
    (``moved``), and its ``last`` cell's index (what ``advance_with_model`` tells its ``stop_at``
    test, cheaply)."""
    return 2 <= cells <= max_snippet_cells and moved and last not in env.goal_indices


def judges_step(episode: int, steps: int, *, episodes: Collection[int] | None, every_steps: int) -> bool:
    """Whether people judge step K = ``steps`` of ``episode`` (the every-step strategy): in the
    judged ``episodes`` (None: every one), K = 1, 1 + n, 1 + 2n, ... for ``every_steps`` = n."""
    if episodes is not None and episode not in episodes:
        return False
    return (steps - 1) % every_steps == 0


@dataclass(frozen=True)
class JudgedSteps:
    """A human run's :class:`PrefixTest`: the proposed step goes to people when
    :func:`judges_step` gives it to them and its prefix is readable (:func:`is_readable_end`).
    Data, not just a callable: ``advance_with_model`` runs a per-cell observer's steps between
    two judged ones in the compiled loop, which reads these fields."""

    env: Environment
    max_snippet_cells: int
    every_steps: int = 1
    episodes: frozenset[int] | None = None
    """The judged episodes; None: every one."""

    def __post_init__(self) -> None:
        if self.every_steps < 1:
            raise ValueError(f"every_steps: {self.every_steps}, expected at least 1")
        if self.max_snippet_cells < 2:
            raise ValueError(f"max_snippet_cells: {self.max_snippet_cells}, expected at least 2")

    def __call__(self, *, episode: int, steps: int, moved: bool, last: int) -> bool:
        return is_readable_end(
            self.env, cells=steps + 1, moved=moved, last=last, max_snippet_cells=self.max_snippet_cells
        ) and judges_step(episode, steps, episodes=self.episodes, every_steps=self.every_steps)


@lru_cache(maxsize=1)
def _stretch_kernel() -> Any:
    """The compiled loop's module when it has ``stretch`` (None without the extension, or from
    a build before it). Looked up on first use: ``legibility.engines`` imports this module."""
    from legibility.engines.compiled import compiled_kernel

    kernel = compiled_kernel()
    return kernel if hasattr(kernel, "stretch") else None


def _frozen(cls: type[_T], **fields: Any) -> _T:
    """``cls(**fields)`` for a frozen dataclass without defaults or ``__post_init__``, filled in one
    go, instead of its generated ``__init__`` (each field through ``object.__setattr__``): made
    every step. The tests build the same objects through ``__init__``."""
    made = object.__new__(cls)
    made.__dict__.update(fields)
    return made


def state_value_table(observer: Observer, tables: CellTables) -> np.ndarray:
    """O-hat of each cell on its own, Phi / beta of potential shaping.

    Only an observer whose O-hat is a function of the cell just entered has one
    (its ``cell_table``; Q-OBS-P's P(g* | prefix) depends on the prefix's last
    cell alone); Q-OBS-L's depends on the whole prefix, so it is refused.
    """
    table = observer.cell_table(tables)
    if table is None:
        raise ValueError(
            f"shaping: 'potential' needs an observer whose O-hat is a function of the cell; "
            f"{observer.name}'s depends on the whole prefix"
        )
    return table


def greedy_rollouts(
    tables: CellTables,
    q: np.ndarray,
    *,
    env_index: np.ndarray,
    start: np.ndarray,
    target: np.ndarray,
    max_len: np.ndarray,
    advise: AdviseTables | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Greedy (epsilon = 0) rollouts of a batch of Q-tables ``q[b, s, a]``.

    Each starts at ``start[b]`` and stops at ``target[b]`` or after
    ``max_len[b]`` steps. Returns the local cell indices of each trajectory
    and whether it reached the target. With ``advise``, its sessions follow
    the first most probable action of the policy they act by (:func:`acting_greedy`).
    """
    n = len(start)
    offsets = tables.offsets[env_index]
    longest = int(max_len.max()) if n else 0
    path = np.empty((longest + 1, n), dtype=np.int64)
    path[0] = start
    length = np.zeros(n, dtype=np.int64)
    pos = start.copy()
    moving = pos != target
    rows = np.arange(n)
    for t in range(1, longest + 1):
        moving &= t <= max_len
        if not moving.any():
            path = path[:t]
            break
        action = first_argmax(q[rows, pos])
        if advise is not None:
            action = acting_greedy(q[rows, pos], advise.delta[rows, pos], action=action, advise=advise)
        pos = np.where(moving, tables.transitions[offsets + pos, action], pos)
        length += moving
        path[t] = pos
        moving &= pos != target
    reached = path[length, rows] == target
    return [path[: length[b] + 1, b] for b in range(n)], reached


@dataclass(frozen=True)
class AdviseTables:
    """Per session of a batch, what policy shaping acts by besides Q (Advise, ``LearningParameters.shaping``)."""

    delta: np.ndarray
    """``[sessions, width, actions]``: Delta(s, a), positive minus negative labels so far."""
    policy: np.ndarray
    """Whether each session is policy-shaped (the others act by Q alone)."""
    temperature: np.ndarray
    consistency: np.ndarray


def acting_greedy(q_rows: np.ndarray, delta_rows: np.ndarray, *, action: np.ndarray, advise: AdviseTables) -> np.ndarray:
    """The evaluation action of policy-shaped sessions: the first most probable action of
    ``advise_policy(boltzmann(Q), Delta, C)``, the policy they act by; the greedy ``action``
    of the others."""
    if not advise.policy.any():
        return action
    rows = np.flatnonzero(advise.policy)
    combined = advise_policy(boltzmann_policy(q_rows[rows], advise.temperature[rows]), delta_rows[rows],
                             advise.consistency[rows])  # fmt: skip
    action = action.copy()
    action[rows] = first_argmax(combined)
    return action


def acting_greedy_one(
    q: FloatTable, delta: list[int], row: int, *, temperature: float, consistency: float, actions: int = N_ACTIONS
) -> int:
    """:func:`acting_greedy` of one policy-shaped learner at cell ``row`` (``delta`` flat, as ``q``,
    ``actions`` a cell: 4 on a grid, 8 on a plane's lattice)."""
    d = delta[row * actions : (row + 1) * actions]
    combined = advise_policy_one(boltzmann_policy_one(q, row, temperature, actions), d, consistency)
    return first_argmax_one(combined, 0, actions)


def rollout_legibility(tables: CellTables, env_index: int, *, cells: np.ndarray) -> float:
    """lambda of a trajectory of local cell indices in environment ``env_index`` (on a plane's
    lattice, the polyline's through the cells' centres)."""
    env = tables.envs[env_index]
    if env.n_actions != N_ACTIONS:
        from legibility.lattice import Lattice  # here: a grid's learners do not load shapely

        assert isinstance(env, Lattice)
        return env.path_legibility(cells)
    return legibility_of_probabilities(tables.p_target[tables.offsets[env_index] + cells])


# ------------------------------------------------------------- scalar tables
class _EnvModel:
    """One environment's tables as Python lists, for a learner that steps on scalars."""

    __slots__ = ("_lists", "_segments", "cells", "env", "goal_mask", "lattice", "moves", "n_actions", "n_cells",
                 "p_target", "p_target_array", "start", "tables", "target", "transitions")  # fmt: skip

    def __init__(self, env: Environment) -> None:
        self.env = env
        self.tables = cell_tables(env)
        self.n_actions = env.n_actions
        #: a plane's lattice (8 moves): Q-OBS-L reads the polyline's sums (CellTables.segments)
        self.lattice = self.n_actions != N_ACTIONS
        self._segments: tuple[list[float], np.ndarray] | None = None
        self.transitions: list[int] = env.transitions.reshape(-1).tolist()
        self.p_target: list[float] = self.tables.p_target.tolist()
        self.cells: tuple[Cell, ...] = tuple(env.cell(c) for c in range(env.n_cells))
        self.start, self.target, self.n_cells = env.start_index, env.target_index, env.n_cells
        self._lists: dict[int, tuple[np.ndarray, list[float]]] = {}
        # what the compiled stretch reads: the moves, P(g* | cell) and which cells are goals
        self.moves = np.ascontiguousarray(env.transitions.reshape(-1), dtype=np.int64)
        self.p_target_array = np.ascontiguousarray(self.tables.p_target, dtype=np.float64)
        self.goal_mask = bytes(int(c in env.goal_indices) for c in range(env.n_cells))

    def as_list(self, table: np.ndarray) -> list[float]:
        """A per-cell table as a list (remembered by identity: the tables live in ``CellTables``)."""
        found = self._lists.get(id(table))
        if found is None or found[0] is not table:
            if len(self._lists) > 16:  # an observer that builds a new table on every call
                self._lists.clear()
            found = (table, np.asarray(table, dtype=np.float64).tolist())
            self._lists[id(table)] = found
        return found[1]

    @property
    def segments(self) -> tuple[list[float], np.ndarray]:
        """A lattice's moves by flat (cell, action): their durations, and their segments' (A, B)
        (``CellTables.segments``, the costly table: built on first use, by Q-OBS-L only)."""
        if self._segments is None:
            durations, integrals = self.tables.segments
            self._segments = (durations.reshape(-1).tolist(), integrals.reshape(-1, 2))
        return self._segments


@lru_cache(maxsize=256)
def _env_model(env: Environment) -> _EnvModel:
    return _EnvModel(env)


class _Rule:
    """One learner's parameters as Python scalars (``LearningParameters`` is immutable)."""

    __slots__ = ("alpha", "beta", "consistency", "epsilon", "explore_at", "gamma", "max_steps", "policy",
                 "potential", "r_goal", "r_revisit", "r_step", "shaping", "shaping_code", "temperature")  # fmt: skip

    def __init__(self, params: LearningParameters) -> None:
        self.policy = params.shaping == Shaping.POLICY
        self.epsilon, self.consistency = float(params.epsilon), float(params.consistency)
        self.temperature = float(params.temperature)
        self.alpha, self.gamma, self.beta = float(params.alpha), float(params.gamma), float(params.beta)
        self.r_goal, self.r_step = float(params.reward_goal), float(params.reward_step)
        self.r_revisit, self.max_steps = float(params.reward_revisit), params.max_steps
        self.shaping: str = params.shaping
        self.shaping_code = SHAPINGS.index(params.shaping)  # the compiled loop's code of it
        self.potential = params.shaping == Shaping.POTENTIAL
        self.explore_at = int(explore_threshold(params.epsilon))


@lru_cache(maxsize=256)
def _rule_of(params: LearningParameters) -> _Rule:
    return _Rule(params)


class _Source(NamedTuple):
    """Where a model observer's O-hat comes from on the scalar path."""

    table: list[float] | None
    """O-hat per local cell s'; None for the prefix legibility (Q-OBS-L)."""
    belief: list[float] | None = None
    """The prefix legibility's P(g* | prefix) per local cell (its known goals'), or None."""
    array: np.ndarray | None = None
    """``table`` as a float64 array (what the compiled stretch reads)."""


#: The shapings the compiled stretch takes (``StepLearner._advance_compiled``).
_STRETCH_SHAPINGS = frozenset({Shaping.PAPER, Shaping.COST})
#: The paper's observers: immutable, their tables fixed per environment, so a learner may keep
#: the source it found for one of them (any other observer is asked again at every step).
_FIXED_OBSERVERS = (NoObserver, DistanceObserver, ProbabilityObserver, LegibilityObserver)


def _scalar_source(observer: Observer, model: _EnvModel) -> _Source | None:
    """The observer's O-hat as a list or the prefix legibility; None when only its own
    ``feedback(prefixes)`` can say it (a custom observer: the numpy path asks it)."""
    feedback = type(observer).feedback
    if isinstance(observer, LegibilityObserver) and feedback is LegibilityObserver.feedback:
        return _Source(None, model.as_list(observer.belief_table(model.tables)))
    if feedback is not Observer.feedback:
        return None
    table = observer.cell_table(model.tables)
    if table is None or np.shape(table) != (model.n_cells,):
        return None
    return _Source(model.as_list(table), array=np.ascontiguousarray(table, dtype=np.float64))


class StepLearner:
    """One run of one-step epsilon-greedy Q-learning with a shaped reward."""

    def __init__(
        self,
        env: Environment,
        *,
        seed: int,
        run: int,
        episodes: int,
        params: LearningParameters | None = None,
        q: np.ndarray | None = None,
    ) -> None:
        """A learner at the start of its first episode; ``q`` replaces the initial Q-table
        (kept as it is when it is C-contiguous float64 of shape (cells, actions), else copied so:
        4 actions on a grid, 8 on a plane's lattice)."""
        if episodes < 1:
            raise ValueError("episodes: must be at least 1")
        self.env = env
        self.seed = int(seed)
        self.run = int(run)
        self.episodes = int(episodes)
        self.params = params or LearningParameters()
        if q is None:
            q = initial_q_table(
                self.seed,
                self.run,
                shape=(env.n_cells, env.n_actions),
                low=self.params.q_init_low,
                high=self.params.q_init_high,
            )
        self.q = q
        self.episode = 0
        self.steps_trained = 0
        self._key = int(stream_key(self.seed, self.run))
        self._head: tuple[Any, ...] | None = None  # the state's JSON head, and what it was made of
        self._known_source: tuple[Observer, _Source | None] | None = None
        self._known_sums: tuple[list[float], int, float, float] | None = None
        self._known_segments: tuple[int, float, float, float] | None = None
        self._delta: list[int] | None = [0] * (env.n_cells * env.n_actions) if self.params.shaping == Shaping.POLICY else None
        self._start_episode()

    # ------------------------------------------------------------ attributes
    @property
    def env(self) -> Environment:
        return self._env

    @env.setter
    def env(self, env: Environment) -> None:
        # the tables of an equal environment serve (environments are immutable)
        self._env, self._model = env, _env_model(env)
        self._known_source = None  # its table is the old environment's

    @property
    def params(self) -> LearningParameters:
        return self._params

    @params.setter
    def params(self, params: LearningParameters) -> None:
        self._params, self._rule = params, _rule_of(params)

    @property
    def q(self) -> np.ndarray:
        """The Q-table ``[cells, actions]``; the scalar steps read and write it through a flat memoryview."""
        return self._q

    @q.setter
    def q(self, q: np.ndarray) -> None:
        table = np.ascontiguousarray(q, dtype=np.float64)
        if not table.flags.writeable:  # e.g. np.frombuffer of bytes: the steps write into it
            table = table.copy()
        shape = (self._model.n_cells, self._model.n_actions)
        if table.shape != shape:
            raise ValueError(f"q: shape {table.shape}, expected {shape}")
        self._q, self._qv = table, table.data.cast("B").cast("d")

    # ----------------------------------------------------------------- state
    def _start_episode(self) -> None:
        start = self._model.start
        self.trajectory: list[int] = [start]
        self._visited = {start}
        self._p_sum = self._model.p_target[start]
        self._kp_sum = 0.0
        self._moved = False  # whether a cell of the trajectory is not the start (a stop test's "moved")
        self._clear_pending()

    def _belief_sums(self, belief: list[float]) -> tuple[float, float]:
        """The running sums (S0, S1) of the current prefix over ``belief`` (an observer's P(g* | .)):
        the learner's own for every goal's P; another one's from the step just taken (remembered
        by ``_o_hat``) or replayed over the prefix, the same additions in the same order."""
        if belief is self._model.p_target:
            return self._p_sum, self._kp_sum
        trajectory = self.trajectory
        if len(trajectory) == 1:
            return belief[trajectory[0]], 0.0
        known = self._known_sums
        if known is not None and known[0] is belief and known[1] == self.steps_trained:
            return known[2], known[3]
        return _replay_sums(trajectory, belief)

    def _clear_pending(self) -> None:
        self._action = self._next = -1  # the proposed step, -1 when none is
        self._pending: Snippet | None = None

    @property
    def _tables(self) -> CellTables:
        return self._model.tables

    @property
    def step(self) -> int:
        """Steps taken so far in the current episode."""
        return len(self.trajectory) - 1

    @property
    def position(self) -> int:
        return self.trajectory[-1]

    @property
    def done(self) -> bool:
        return self.episode >= self.episodes

    # -------------------------------------------------------------- stepping
    def _choose(self) -> int:
        """Draw the next transition (the rule's tie-break when greedy); the cell it leads to."""
        pos = self.trajectory[-1]
        bits = step_bits_one(self._key, self.episode, step=len(self.trajectory) - 1)
        delta, actions = self._delta, self._model.n_actions
        if delta is not None:  # policy shaping: Advise's product of the Boltzmann and feedback policies
            rule = self._rule
            combined = advise_policy_one(boltzmann_policy_one(self._qv, pos, rule.temperature, actions),
                                         delta[pos * actions : (pos + 1) * actions], rule.consistency)  # fmt: skip
            action = draw_action_one(combined, (bits >> 11) * _TWO_TO_MINUS_53)
        else:
            explore, random_action = explore_and_action_one(bits, self._rule.explore_at, actions)
            action = random_action if explore else first_argmax_one(self._qv, pos, actions)
        self._action, self._next = action, self._model.transitions[pos * actions + action]
        return self._next

    def propose(self) -> Snippet | None:
        """The next transition, as the snippet that needs feedback; None when done.

        Idempotent: calling it again before ``feedback`` returns the same snippet.
        """
        if self.episode >= self.episodes:
            return None
        if self._pending is None:
            nxt = self._next if self._next >= 0 else self._choose()
            self._pending = _frozen(Snippet, episode=self.episode, steps=len(self.trajectory), action=self._action,
                                    indices=(*self.trajectory, nxt), env=self._env)  # fmt: skip
        return self._pending

    def _o_hat(self, source: _Source, nxt: int, *, label: bool = False) -> float:
        """O-hat of the pending step into ``nxt`` from a scalar source (with ``label``, what the
        label compares: ``Observer.label_feedback``)."""
        if source.table is not None:
            return source.table[nxt]
        belief = self._model.p_target if source.belief is None else source.belief
        if label:  # LegibilityObserver.label_feedback: its P(g* | prefix)
            return belief[nxt]
        if self._model.lattice:
            return self._segment_o_hat()
        k = len(self.trajectory)
        p_sum, kp_sum = self._belief_sums(belief)
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=belief[nxt])
        if belief is not self._model.p_target:
            self._known_sums = (belief, self.steps_trained + 1, p_sum, kp_sum)
        return prefix_legibility_one(k, p_sum=p_sum, kp_sum=kp_sum)

    def _segment_sums(self) -> tuple[float, float, float]:
        """(T, S0, S1) of the current prefix's polyline on a lattice (``inference.segment_sums``):
        remembered from the step just taken, else replayed over the prefix, the same additions in
        the same order (a blocked move lasts no time and adds nothing)."""
        trajectory = self.trajectory
        if len(trajectory) == 1:
            return 0.0, 0.0, 0.0
        known = self._known_segments
        if known is not None and known[0] == self.steps_trained:
            return known[1], known[2], known[3]
        model = self._model
        durations, integrals = model.segments
        time, s0, s1 = 0.0, 0.0, 0.0
        for pos, nxt in pairwise(trajectory):
            row = pos * model.n_actions
            edge = row + model.transitions[row : row + model.n_actions].index(nxt)
            time, s0, s1 = segment_sums(time, s0, s1, duration=durations[edge], integrals=integrals[edge])
        return float(time), float(s0), float(s1)

    def _segment_o_hat(self) -> float:
        """Q-OBS-L's O-hat of the pending step on a lattice: the plane's lambda of the polyline
        through the centres at constant speed (what the numpy engine's lattice sums give)."""
        model = self._model
        durations, integrals = model.segments
        edge = self.trajectory[-1] * model.n_actions + self._action
        time, s0, s1 = self._segment_sums()
        time, s0, s1 = segment_sums(time, s0, s1, duration=durations[edge], integrals=integrals[edge])
        self._known_segments = (self.steps_trained + 1, float(time), float(s0), float(s1))
        return float(segment_legibility(time, s0, s1))

    def prefix_feedback(self, observer: Observer) -> float:
        """What policy shaping's label compares the pending step with: the observer's
        ``label_feedback`` of the prefix s_0..s_K the learner is at (before the step); for the
        start alone, its ``start_feedback``."""
        model, trajectory = self._model, self.trajectory
        if len(trajectory) == 1:
            return float(observer.start_feedback(model.tables, np.array([trajectory[0]]))[0])
        source = self._source_of(observer)
        k = len(trajectory) - 1
        if source is not None and source.table is not None:
            return source.table[trajectory[-1]]
        if source is not None and source.belief is not None:  # LegibilityObserver.label_feedback
            return source.belief[trajectory[-1]]
        belief = model.as_list(observer.belief_table(model.tables))
        p_sum, kp_sum = self._belief_sums(belief)
        prefixes = Prefixes(
            tables=model.tables, cell=np.array([trajectory[-1]]), steps=np.array([k]),
            p_sum=np.array([p_sum]), kp_sum=np.array([kp_sum]),
        )  # fmt: skip
        return float(observer.label_feedback(prefixes)[0])

    def model_label(self, observer: Observer) -> int:
        """A simulated observer's label of the pending step (``rule.policy_label``): whether its
        ``label_feedback`` rises from the prefix before the step (``prefix_feedback``)."""
        here = self.prefix_feedback(observer)
        return policy_label_one(self.model_feedback(observer, label=True), here)

    def model_feedback(self, observer: Observer, *, label: bool = False) -> float:
        """What a simulated observer says of the pending snippet (with ``label``, what its label
        compares: ``Observer.label_feedback``)."""
        if self.episode >= self.episodes:
            raise RuntimeError("the learner has finished all its episodes")
        nxt = self._next if self._next >= 0 else self._choose()
        source = self._source_of(observer)
        if source is not None:
            return self._o_hat(source, nxt, label=label)
        k = len(self.trajectory)
        belief = self._model.as_list(observer.belief_table(self._model.tables))
        p_sum, kp_sum = self._belief_sums(belief)
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=belief[nxt])
        if belief is not self._model.p_target:
            self._known_sums = (belief, self.steps_trained + 1, p_sum, kp_sum)
        prefixes = Prefixes(
            tables=self._model.tables, cell=np.array([nxt]), steps=np.array([k]),
            p_sum=np.array([p_sum]), kp_sum=np.array([kp_sum]),
        )  # fmt: skip
        return float((observer.label_feedback if label else observer.feedback)(prefixes)[0])

    def _source_of(self, observer: Observer) -> _Source | None:
        """``_scalar_source``, kept for the last of the paper's observers asked."""
        known = self._known_source
        if known is not None and known[0] is observer:
            return known[1]
        source = _scalar_source(observer, self._model)
        if type(observer) in _FIXED_OBSERVERS:
            self._known_source = (observer, source)
        return source

    def state_feedback(self, observer: Observer) -> float:
        """What a state-based observer says of the cell the learner is in (potential shaping's Phi / beta)."""
        return float(state_value_table(observer, self._model.tables)[self.trajectory[-1]])

    def feedback(self, o_hat: float, *, o_hat_here: float | None = None, label: int | None = None) -> StepOutcome:
        """Apply the shaped Q-update for the pending step and advance.

        Potential shaping also needs ``o_hat_here``, the observer's value of the
        cell the step leaves (``state_feedback``). Policy shaping needs the step's
        label: ``label`` (+1, -1 or 0, or several people's labels of one step: their
        positives minus negatives; a simulated observer's is ``model_label``), or
        ``o_hat_here`` and the label is whether ``o_hat`` rises from it (right where
        the observer's ``label_feedback`` is its O-hat: every observer but Q-OBS-L).
        """
        if self.episode >= self.episodes:
            raise RuntimeError("the learner has finished all its episodes")
        if self._rule.potential and o_hat_here is None:
            raise ValueError("o_hat_here: potential shaping needs the observer's value of the current cell")
        o_hat = float(o_hat)
        if self._rule.policy:
            if label is None:
                if o_hat_here is None:
                    raise ValueError("label: policy shaping needs the step's label, or o_hat_here (prefix_feedback)")
                label = policy_label_one(o_hat, float(o_hat_here))
            elif isinstance(label, bool) or not isinstance(label, int):
                raise ValueError(f"label: {label!r}, expected an integer (positives minus negatives)")
        reward, terminated, truncated, episode = self._update(
            o_hat, 0.0 if o_hat_here is None else float(o_hat_here), label=int(label or 0)
        )
        return _frozen(StepOutcome, reward=reward, o_hat=o_hat, terminated=terminated, truncated=truncated,
                       episode=episode)  # fmt: skip

    def _update(self, o_hat: float, o_hat_here: float, *, label: int = 0) -> tuple[float, bool, bool, int]:
        """The shaped Q-update of the pending step (drawn now if it is not yet), and the move:
        (reward, terminated, truncated, the step's episode)."""
        nxt = self._next if self._next >= 0 else self._choose()
        rule, trajectory = self._rule, self.trajectory
        pos, k = trajectory[-1], len(trajectory)
        terminated = nxt == self._model.target
        reward = step_reward_one(terminated, nxt in self._visited, r_goal=rule.r_goal, r_step=rule.r_step,
                                 r_revisit=rule.r_revisit)  # fmt: skip
        shaped = shaped_reward_one(rule.shaping, reward, o_hat=o_hat, beta=rule.beta, gamma=rule.gamma,
                                   o_hat_here=o_hat_here, terminated=terminated)  # fmt: skip
        q_update_one(self._qv, pos, action=self._action, next_row=nxt, shaped=shaped, terminated=terminated,
                     alpha=rule.alpha, gamma=rule.gamma, actions=self._model.n_actions)  # fmt: skip
        if label and self._delta is not None:
            self._delta[pos * self._model.n_actions + self._action] += label
        self._p_sum, self._kp_sum = running_sums(self._p_sum, self._kp_sum, steps=k, p=self._model.p_target[nxt])
        trajectory.append(nxt)
        self._visited.add(nxt)
        if nxt != self._model.start:
            self._moved = True
        self._action = self._next = -1
        self._pending = None
        self.steps_trained += 1
        episode = self.episode
        truncated = not terminated and k >= rule.max_steps
        if terminated or truncated:
            self.episode += 1
            self._start_episode()
        return reward, terminated, truncated, episode

    def train(self, observer: Observer) -> None:
        """Run to the end with a simulated observer."""
        self._advance(observer, stop=None, max_steps=None, records=None)

    def advance_with_model(
        self,
        observer: Observer,
        *,
        stop: Callable[[Snippet], bool] | None = None,
        stop_at: PrefixTest | None = None,
        max_steps: int | None = None,
    ) -> list[StepRecord]:
        """Steps a model observer answers, until ``stop(snippet)`` or ``stop_at(episode=, steps=,
        moved=, last=)`` is true of the proposed step (it stays pending, for people), the learner
        is done, or ``max_steps`` steps are taken. ``stop_at`` (:data:`PrefixTest`) is told what
        the snippet would say without building it: a stop test runs before every step.

        The same bits as ``propose``, ``model_feedback`` (and ``state_feedback`` under potential
        shaping) and ``feedback`` step after step; one record per step taken, and on an
        episode's last step how it ended, its trajectory and the greedy rollout right after.
        The paper's observers are read from their per-cell tables (or Q-OBS-L's running sums);
        any other observer is asked at every step, as those calls would ask it. A human run::

            judged = JudgedSteps(env, max_snippet_cells=n, every_steps=k, episodes=None)
            records = learner.advance_with_model(fallback, stop_at=judged)
            snippet = learner.propose()  # None once done, else the step people judge next

        (a :class:`JudgedSteps`, not a lambda, lets a per-cell observer's steps run in the
        compiled loop: ``_stretch_fits``)

        and a simulated chunk: ``learner.advance_with_model(model, max_steps=chunk)``.
        """
        records: list[StepRecord] = []
        self._advance(observer, stop=stop, stop_at=stop_at, max_steps=max_steps, records=records)
        return records

    def _advance(
        self, observer: Observer, *, stop: Callable[[Snippet], bool] | None, max_steps: int | None,
        records: list[StepRecord] | None, stop_at: PrefixTest | None = None,
    ) -> None:  # fmt: skip
        here = source = table = None
        if type(observer) in _FIXED_OBSERVERS:  # another observer is asked at every step, as it was
            # potential shaping refuses Q-OBS-L here, before any step, as state_feedback does
            if self._rule.potential:
                here = self._model.as_list(state_value_table(observer, self._model.tables))
            source = self._source_of(observer)
            table = None if source is None else source.table
        array = source.array if source is not None and here is None and stop is None else None
        kernel = _stretch_kernel() if array is not None and self._stretch_fits(stop_at) else None
        if kernel is not None and array is not None:
            judged = stop_at if isinstance(stop_at, JudgedSteps) else None
            self._advance_compiled(kernel, array, stop_at=judged, max_steps=max_steps, records=records)
            return
        taken, start = 0, self._model.start
        while self.episode < self.episodes and (max_steps is None or taken < max_steps):
            nxt = self._next if self._next >= 0 else self._choose()
            if stop_at is not None and stop_at(
                episode=self.episode, steps=len(self.trajectory), moved=self._moved or nxt != start, last=nxt
            ):
                return
            if stop is not None:
                snippet = self.propose()
                assert snippet is not None  # not done
                if stop(snippet):
                    return
            trajectory, seq = self.trajectory, self.steps_trained
            # the cell's value first, then the step's: the order train_with_model asks them in
            if here is not None:
                o_hat_here = here[trajectory[-1]]
            elif self._rule.policy:
                o_hat_here = self.prefix_feedback(observer)
            else:
                o_hat_here = self.state_feedback(observer) if self._rule.potential else 0.0
            if table is not None:
                o_hat = after = table[nxt]
            else:
                o_hat = after = self._o_hat(source, nxt) if source is not None else self.model_feedback(observer)
                if self._rule.policy:  # what the label compares (Observer.label_feedback)
                    after = (self._o_hat(source, nxt, label=True) if source is not None
                             else self.model_feedback(observer, label=True))  # fmt: skip
            label = policy_label_one(after, o_hat_here) if self._rule.policy else 0
            _, terminated, truncated, episode = self._update(o_hat, o_hat_here, label=label)
            taken += 1
            if records is not None:
                end = None
                if terminated or truncated:
                    end = EpisodeEnd(terminated, truncated, tuple(trajectory), self.greedy())
                # tuple.__new__ is StepRecord(...) without its Python-level __new__
                records.append(_new_tuple(StepRecord, (seq, episode, len(trajectory) - 1, o_hat, end)))

    def _stretch_fits(self, stop_at: PrefixTest | None) -> bool:
        """Whether the compiled stretch takes these steps: a grid's four moves, the paper's or
        the cost shaping, and no stop test or a :class:`JudgedSteps` whose goals are this
        environment's (all that ``is_readable_end`` reads of its environment)."""
        return (
            not self._model.lattice
            and self._rule.shaping in _STRETCH_SHAPINGS
            and (stop_at is None or (type(stop_at) is JudgedSteps and (
                stop_at.env is self._env or stop_at.env.goal_indices == self._env.goal_indices)))
        )  # fmt: skip

    def _advance_compiled(
        self, kernel: Any, table: np.ndarray, *, stop_at: JudgedSteps | None, max_steps: int | None,
        records: list[StepRecord] | None,
    ) -> None:  # fmt: skip
        """``_advance`` of a per-cell observer (``table``: its O-hat), an episode's stretch a call of
        the compiled loop (``kernel.stretch``: the same expressions in the same order, so the
        same bits); the records, episode ends and greedy rollouts made here as there."""
        model, rule, taken = self._model, self._rule, 0
        every, cells = (0, 0) if stop_at is None else (stop_at.every_steps, stop_at.max_snippet_cells)
        while self.episode < self.episodes and (max_steps is None or taken < max_steps):
            trajectory, seq, episode, before = self.trajectory, self.steps_trained, self.episode, len(self.trajectory)
            judged = stop_at is not None and (stop_at.episodes is None or episode in stop_at.episodes)
            o_hats: list[float] = []
            outcome, action, nxt, self._p_sum, self._kp_sum, moved = kernel.stretch(
                self._q, model.moves, table, model.p_target_array, model.goal_mask, trajectory, o_hats, model.start,
                model.target, episode, self._action, self._next, rule.max_steps,
                -1 if max_steps is None else max_steps - taken, every, judged, cells, self._moved, self._key,
                rule.explore_at, rule.shaping_code, rule.alpha, rule.gamma, rule.beta, rule.r_goal,
                rule.r_step, rule.r_revisit, self._p_sum, self._kp_sum,
            )  # fmt: skip
            taken += len(o_hats)
            self.steps_trained = seq + len(o_hats)
            self._visited.update(trajectory[before:])
            self._moved = bool(moved)
            if records is not None:
                records += [_new_tuple(StepRecord, (seq + i, episode, before + i, o_hat, None))
                            for i, o_hat in enumerate(o_hats)]  # fmt: skip
            if outcome == kernel.STRETCH_JUDGED:  # the proposed step stays pending, for people
                self._action, self._next, self._pending = action, nxt, None
                return
            self._clear_pending()
            if outcome == kernel.STRETCH_TAKEN:
                continue
            if records is not None:  # the episode ended on its last step
                end = EpisodeEnd(outcome == kernel.STRETCH_TERMINATED, outcome == kernel.STRETCH_TRUNCATED,
                                 tuple(trajectory), self.greedy())  # fmt: skip
                records[-1] = records[-1]._replace(end=end)
            self.episode += 1
            self._start_episode()

    # ------------------------------------------------------------ evaluation
    def greedy(self) -> GreedyRollout:
        """The greedy trajectory from the start (at most rows x cols steps) and its legibility.

        The same path as ``greedy_rollouts`` of a batch of one: the greedy policy is a function
        of the cell, so once a cell comes back the rest of the path repeats that cycle.
        """
        model = self._model
        path = _greedy_path(self._qv, model, policy=None if self._delta is None else (self._delta, self._rule))
        reached = path[-1] == model.target
        return GreedyRollout(
            cells=[model.cells[c] for c in path],
            reached=reached,
            legibility=rollout_legibility(model.tables, 0, cells=np.array(path)) if reached else None,
        )

    # --------------------------------------------------------- serialisation
    def to_state(self) -> dict[str, Any]:
        """The complete state as JSON-compatible data (the Q-table bit-exact)."""
        return {
            "version": STATE_VERSION,
            "env": self.env.to_dict(),
            "seed": self.seed,
            "run": self.run,
            "episodes": self.episodes,
            "params": self.params.to_dict(),
            "q": _encode_q(self._q),
            "episode": self.episode,
            "steps_trained": self.steps_trained,
            "trajectory": list(self.trajectory),
            "pending": [self._action, self._next] if self._next >= 0 else None,
            **({} if self._delta is None else {"delta": list(self._delta)}),
        }

    def to_json(self) -> str:
        """``json.dumps(to_state(), separators=(",", ":"))``, character for character, from a
        cached head (version, env, seed, run, episodes, params: fixed for a run)."""
        pending = f"[{self._action},{self._next}]" if self._next >= 0 else "null"
        return (
            f'{self._state_head()},"q":"{_encode_q(self._q)}","episode":{self.episode},'
            f'"steps_trained":{self.steps_trained},"trajectory":[{",".join(map(str, self.trajectory))}],'
            f'"pending":{pending}'
            + ("}" if self._delta is None else f',"delta":[{",".join(map(str, self._delta))}]}}')
        )

    def _state_head(self) -> str:
        """The JSON of the state's first six keys, kept while they stay what it was made of."""
        head = self._head
        if head is None or not (head[1] is self._env and head[2] is self._params
                                and head[3:] == (self.seed, self.run, self.episodes)):  # fmt: skip
            made_of = (self._env, self._params, self.seed, self.run, self.episodes)
            head = (_canonical_head(*made_of), *made_of)
            self._head = head
        text: str = head[0]
        return text

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> StepLearner:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported learner state version {state.get('version')!r}")
        env = cached_learning_environment(state["env"])
        learner = cls(
            env,
            seed=state["seed"],
            run=state["run"],
            episodes=state["episodes"],
            params=LearningParameters.from_dict(state["params"]),
            q=_decode_q(state["q"], env=env),
        )
        learner._resume(state)
        return learner

    def _resume(self, state: dict[str, Any]) -> None:
        """Continue mid-run: the episode counters, the current episode's cells and the pending step."""
        self.episode = int(state["episode"])
        self.steps_trained = int(state["steps_trained"])
        model = self._model
        # The first cell is always the start; the others are replayed, re-deriving the running
        # sums with the same additions in the same order (observers.running_sums), hence the same bits.
        trajectory = [model.start, *map(int, state["trajectory"][1:])]
        self._p_sum, self._kp_sum = _replay_sums(trajectory, model.p_target)
        self.trajectory, self._visited = trajectory, set(trajectory)
        self._moved = any(c != model.start for c in trajectory)
        self._clear_pending()
        pending = state.get("pending")
        if pending:
            self._action, self._next = int(pending[0]), int(pending[1])
        self._known_sums = self._known_segments = None
        if self._params.shaping == Shaping.POLICY:
            delta = state.get("delta")
            cells = model.n_cells * model.n_actions
            self._delta = [0] * cells if delta is None else [int(d) for d in delta]
            if len(self._delta) != cells:
                raise ValueError(f"delta: {len(self._delta)} entries, expected {cells}")
        else:
            self._delta = None

    @classmethod
    def from_json(cls, text: str | bytes) -> StepLearner:
        """``from_state(json.loads(text))``; a state whose head (everything before the Q-table)
        was read before skips parsing and validating that head again."""
        if isinstance(text, bytes | bytearray):
            try:
                text = text.decode("utf-8")
            except UnicodeDecodeError:
                return cls.from_state(json.loads(text))
        cut = text.find(',"q":"')
        known = _HEADS.get(text[:cut]) if cut > 0 else None
        if known is not None:
            learner = cls._from_known(known, text, q_at=cut + 6)
            if learner is not None:
                return learner
        state = json.loads(text)
        learner = cls.from_state(state)
        if cut > 0:
            _remember_head(text[:cut], state=state, learner=learner)
        return learner

    @classmethod
    def _from_known(cls, known: _Head, text: str, *, q_at: int) -> StepLearner | None:
        """A state whose head is ``known``, from the Q-table at ``q_at`` on; None unless the rest
        is the plain form to_json writes (then ``from_state`` reads it, whatever it is)."""
        end = text.find('"', q_at)
        q_text, rest = text[q_at:end], text[end + 1 :]
        if end < 0 or "\\" in q_text or not rest.startswith(',"'):
            return None
        tail = json.loads("{" + rest[1:])
        if not tail.keys() <= _TAIL_KEYS - {"q"}:  # a key again: json.loads keeps the last one
            return None
        # __init__ without looking up again what the head already names
        learner = cls.__new__(cls)
        learner._env, learner._model, learner._params, learner._rule = known.env, known.model, known.params, known.rule
        learner.seed, learner.run, learner.episodes, learner._key = known.seed, known.run, known.episodes, known.key
        learner.q = _decode_q(q_text, env=known.env)
        learner.episode = learner.steps_trained = 0
        learner._head = None if known.canonical is None else (
            known.canonical, known.env, known.params, known.seed, known.run, known.episodes)  # fmt: skip
        learner._known_source = None
        learner._resume(tail)
        return learner


#: Longer prefixes replay their running sums in numpy (add.accumulate adds in order, as the loop).
_NUMPY_REPLAY = 48


def _replay_sums(cells: list[int], p_target: list[float]) -> tuple[float, float]:
    """The running sums (S0, S1) of the prefix ``cells`` (s_0 the start) over ``p_target``:
    ``observers.running_sums`` step after step, the same additions in the same order, hence the same bits."""
    if len(cells) > _NUMPY_REPLAY:
        p = np.array(p_target)[cells]
        # k p_k for k = 0..K: 0 p_0 is +0.0 (p_0 is finite), and 0.0 + x is the loop's first addition
        kp = np.arange(len(cells), dtype=np.float64) * p
        return float(np.add.accumulate(p)[-1]), float(np.add.accumulate(kp)[-1])
    p_sum, kp_sum = p_target[cells[0]], 0.0
    for k in range(1, len(cells)):
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=p_target[cells[k]])
    return p_sum, kp_sum


def _greedy_path(q: FloatTable, model: _EnvModel, *, policy: tuple[list[int], _Rule] | None = None) -> list[int]:
    """Local cells of the greedy rollout from the start: to the target or ``n_cells`` steps
    (with ``policy``, Delta and the rule of a policy-shaped learner: :func:`acting_greedy_one`)."""
    transitions, target, limit, actions = model.transitions, model.target, model.n_cells, model.n_actions
    pos = model.start
    path, seen = [pos], {pos: 0}
    while pos != target and len(path) <= limit:
        if policy is None:
            action = first_argmax_one(q, pos, actions)
        else:
            action = acting_greedy_one(q, policy[0], pos, temperature=policy[1].temperature,
                                       consistency=policy[1].consistency, actions=actions)  # fmt: skip
        pos = transitions[pos * actions + action]
        if pos in seen:  # never the target: the path goes round this cycle to the last step
            path.extend(islice(cycle(path[seen[pos] :]), limit + 1 - len(path)))
            break
        seen[pos] = len(path)
        path.append(pos)
    return path


def _encode_q(q: np.ndarray) -> str:
    """The Q-table's little-endian doubles in base64 (``q`` is C-contiguous float64)."""
    data = q.tobytes() if _LITTLE_ENDIAN else q.astype("<f8").tobytes()
    return binascii.b2a_base64(data, newline=False).decode("ascii")


def _decode_q(text: str, *, env: Environment) -> np.ndarray:
    """A writable ``[cells, actions]`` float64 table from ``_encode_q``'s text."""
    q = np.frombuffer(bytearray(binascii.a2b_base64(text)), dtype="<f8")  # a bytearray: writable
    return q.reshape(env.n_cells, env.n_actions)


@lru_cache(maxsize=1024)
def _canonical_head(env: Environment, params: LearningParameters, seed: int, run: int, episodes: int) -> str:
    """The JSON of a state up to (not including) its ``,"q":`` - to_state's first six keys."""
    head = {"version": STATE_VERSION, "env": env.to_dict(), "seed": seed, "run": run, "episodes": episodes,
            "params": params.to_dict()}  # fmt: skip
    return json.dumps(head, separators=(",", ":"))[:-1]


#: The keys after the head, as to_state writes them ("pending" may be missing in older states;
#: "delta", policy shaping's label balances, is there under policy shaping only).
_TAIL_KEYS = frozenset({"q", "episode", "steps_trained", "trajectory", "pending", "delta"})
class _Head(NamedTuple):
    """What a state's head says, ready for a learner."""

    canonical: str | None
    """The head's text when it is the one to_json writes, else None."""
    env: Environment
    model: _EnvModel
    params: LearningParameters
    rule: _Rule
    seed: int
    run: int
    episodes: int
    key: int


#: The state heads read so far: the text before ``,"q":"`` -> what it says. A server restores
#: the same runs answer after answer.
_HEADS: dict[str, _Head] = {}
_HEADS_MAX = 4096
_HEADS_LOCK = threading.Lock()


def _remember_head(text: str, *, state: dict[str, Any], learner: StepLearner) -> None:
    """Remember a head that ``from_state`` read, if the text before ``,"q":"`` is exactly those
    six keys (then it is the head of any state that starts with it, whatever follows)."""
    try:
        head = json.loads(text + "}")
    except ValueError:
        return
    six = ("version", "env", "seed", "run", "episodes", "params")
    if not isinstance(head, dict) or list(head) != list(six) or any(head[k] != state[k] for k in six):
        return
    canonical = _canonical_head(learner.env, learner.params, learner.seed, learner.run, learner.episodes)
    known = _Head(canonical if text == canonical else None, learner.env, learner._model, learner.params, learner._rule,
                  learner.seed, learner.run, learner.episodes, learner._key)  # fmt: skip
    with _HEADS_LOCK:
        if len(_HEADS) >= _HEADS_MAX:
            _HEADS.pop(next(iter(_HEADS)))
        _HEADS[text] = known
