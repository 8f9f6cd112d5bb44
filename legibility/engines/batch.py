"""The sessions of a batch: what the engines of :func:`legibility.engines.train_sessions` read and return."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from legibility.environment import N_ACTIONS, Environment
from legibility.inference import check_known_goals
from legibility.learner import state_value_table
from legibility.observers import CellTables, Observer
from legibility.parameters import SHAPINGS, LearningParameters, Shaping
from legibility.randomness import initial_q_table, stream_key


@dataclass(frozen=True)
class SessionSpec:
    """One learning session: a run of one observer's learner in one environment."""

    env: Environment
    observer: Observer
    seed: int
    run: int
    episodes: int
    params: LearningParameters = field(default_factory=LearningParameters)


@dataclass
class BatchResult:
    """Per session, in the order of the specs."""

    q: list[np.ndarray]
    """Final Q-table, ``[n_cells, 4]``."""
    episode_lengths: list[np.ndarray]
    """Steps of each training episode."""
    steps_trained: np.ndarray
    greedy: list[np.ndarray]
    """Greedy evaluation trajectory (local cell indices, start included)."""
    reached: np.ndarray
    legibility: np.ndarray
    """lambda of the greedy trajectory; NaN where it does not reach the target."""
    trajectories: list[list[np.ndarray]] | None = None
    """Training trajectory of every episode (only with ``record=True``)."""
    delta: list[np.ndarray | None] | None = None
    """Policy shaping's Delta(s, a) ``[n_cells, actions]`` per session (None for the other forms)."""


class Batch:
    """The sessions of a (non-empty) batch as arrays, in the order of the specs."""

    def __init__(self, specs: Sequence[SessionSpec]) -> None:
        self.specs = list(specs)
        self.envs: list[Environment] = list(dict.fromkeys(spec.env for spec in specs))
        #: moves per cell: 4 on grids, 8 on a plane's lattice (one kind per batch: one Q-table shape)
        self.n_actions = self.envs[0].n_actions
        if any(env.n_actions != self.n_actions for env in self.envs):
            raise ValueError("env: a batch is of grids or of planes' lattices, not both (their moves differ)")
        self.tables = CellTables(self.envs)
        self.width = max(env.n_cells for env in self.envs)
        env_of = {env: e for e, env in enumerate(self.envs)}
        self.env_index = np.array([env_of[s.env] for s in specs], dtype=np.int64)
        self.offset = self.tables.offsets[self.env_index]
        self.start = np.array([s.env.start_index for s in specs], dtype=np.int64)
        self.target = np.array([s.env.target_index for s in specs], dtype=np.int64)
        self.n_cells = np.array([s.env.n_cells for s in specs], dtype=np.int64)
        self.episodes = np.array([s.episodes for s in specs], dtype=np.int64)
        self.key = np.array([stream_key(s.seed, s.run) for s in specs], dtype=np.uint64)
        #: index of each session's shaping in SHAPINGS (the compiled loop's codes too)
        self.shaping = np.array([SHAPINGS.index(s.params.shaping) for s in specs], dtype=np.int64)
        for s in specs:
            if s.params.shaping == Shaping.POTENTIAL:
                state_value_table(s.observer, self.tables)  # refuses a prefix-based observer
            known = getattr(s.observer, "known_goals", None)
            if known is not None:
                check_known_goals(s.env, known)
        #: whether any session is policy-shaped (Advise: the engines keep a Delta-table per session)
        self.policy = bool((self.shaping == SHAPINGS.index(Shaping.POLICY)).any())

    @property
    def lattice(self) -> bool:
        """Whether the batch is of planes' lattices (legibility.lattice): Q-OBS-L then sums segments."""
        return self.n_actions != N_ACTIONS

    def param(self, name: str, dtype: type = np.float64) -> np.ndarray:
        return np.array([getattr(s.params, name) for s in self.specs], dtype=dtype)

    def initial_q(self) -> np.ndarray:
        q = np.zeros((len(self.specs), self.width, self.n_actions))
        drawn: dict[tuple[int, int, int, float, float], int] = {}  # same draw -> copy the first row
        for b, s in enumerate(self.specs):
            p, n_cells = s.params, s.env.n_cells
            same = drawn.setdefault((s.seed, s.run, n_cells, p.q_init_low, p.q_init_high), b)
            q[b, :n_cells] = (
                q[same, :n_cells]
                if same != b
                else initial_q_table(s.seed, s.run, shape=(n_cells, self.n_actions), low=p.q_init_low,
                                     high=p.q_init_high)
            )
        return q

    def max_episodes(self) -> int:
        return int(self.episodes.max(initial=0))


Trained = tuple[np.ndarray, np.ndarray, list[list[np.ndarray]] | None, np.ndarray | None]
"""Final Q-tables ``[n, width, actions]``, episode lengths ``[n, max episodes]``, the
recorded trajectories and policy shaping's Delta ``[n, width, actions]`` (None when no
session is policy-shaped), in the order of the specs."""
