"""The step learner exactly as on main 7bec31c (legibility/learner.py), kept as the oracle of
tests/core/test_fast_learner.py: the fast single learner must give its bits. Do not edit."""


from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from legibility.environment import N_ACTIONS, Cell, Environment, cached_environment
from legibility.inference import legibility_of_probabilities
from legibility.observers import CellTables, Observer, Prefixes, running_sums
from legibility.parameters import LearningParameters, Shaping
from legibility.randomness import (
    explore_and_action,
    explore_threshold,
    initial_q_table,
    step_bits,
    stream_key,
)
from legibility.rule import first_argmax, q_update, shaped_reward, step_reward

STATE_VERSION = 1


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
) -> tuple[list[np.ndarray], np.ndarray]:
    """Greedy (epsilon = 0) rollouts of a batch of Q-tables ``q[b, s, a]``.

    Each starts at ``start[b]`` and stops at ``target[b]`` or after
    ``max_len[b]`` steps. Returns the local cell indices of each trajectory
    and whether it reached the target.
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
        pos = np.where(moving, tables.transitions[offsets + pos, action], pos)
        length += moving
        path[t] = pos
        moving &= pos != target
    reached = path[length, rows] == target
    return [path[: length[b] + 1, b] for b in range(n)], reached


def rollout_legibility(tables: CellTables, env_index: int, *, cells: np.ndarray) -> float:
    """lambda of a trajectory of local cell indices in environment ``env_index``."""
    return legibility_of_probabilities(tables.p_target[tables.offsets[env_index] + cells])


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
        """A learner at the start of its first episode; ``q`` replaces the initial Q-table."""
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
                shape=(env.n_cells, N_ACTIONS),
                low=self.params.q_init_low,
                high=self.params.q_init_high,
            )
        self.q = q
        self.episode = 0
        self.steps_trained = 0
        self._key = stream_key(self.seed, self.run)
        self._start_episode()

    # ----------------------------------------------------------------- state
    def _start_episode(self) -> None:
        start = self.env.start_index
        self.trajectory: list[int] = [start]
        self._visited = {start}
        self._p_sum = float(self._tables.p_target[start])
        self._kp_sum = 0.0
        self._pending: Snippet | None = None

    @property
    def _tables(self) -> CellTables:
        return cell_tables(self.env)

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
    def propose(self) -> Snippet | None:
        """The next transition, as the snippet that needs feedback; None when done.

        Idempotent: calling it again before ``feedback`` returns the same snippet.
        """
        if self.done:
            return None
        if self._pending is None:
            bits = step_bits(self._key, self.episode, self.step)
            explore, random_action = explore_and_action(bits, explore_threshold(self.params.epsilon))
            greedy = int(first_argmax(self.q[self.position][None, :])[0])  # the rule's tie-break
            action = int(random_action) if explore else greedy
            nxt = int(self.env.transitions[self.position, action])
            self._pending = Snippet(
                episode=self.episode,
                steps=self.step + 1,
                action=action,
                indices=(*self.trajectory, nxt),
                env=self.env,
            )
        return self._pending

    def model_feedback(self, observer: Observer) -> float:
        """What a simulated observer says of the pending snippet."""
        if self.propose() is None:
            raise RuntimeError("the learner has finished all its episodes")
        assert self._pending is not None
        nxt = self._pending.indices[-1]
        k = self.step + 1
        p_sum, kp_sum = running_sums(self._p_sum, self._kp_sum, steps=k, p=self._tables.p_target[nxt])
        prefixes = Prefixes(
            tables=self._tables,
            cell=np.array([nxt]),
            steps=np.array([k]),
            p_sum=np.array([p_sum]),
            kp_sum=np.array([kp_sum]),
        )
        return float(observer.feedback(prefixes)[0])

    def state_feedback(self, observer: Observer) -> float:
        """What a state-based observer says of the cell the learner is in (potential shaping's Phi / beta)."""
        return float(state_value_table(observer, self._tables)[self.position])

    def feedback(self, o_hat: float, *, o_hat_here: float | None = None) -> StepOutcome:
        """Apply the shaped Q-update for the pending step and advance.

        Potential shaping also needs ``o_hat_here``, the observer's value of the
        cell the step leaves (``state_feedback``).
        """
        if self.propose() is None:
            raise RuntimeError("the learner has finished all its episodes")
        assert self._pending is not None
        action, nxt = self._pending.action, self._pending.indices[-1]
        params, pos = self.params, self.position
        terminated = nxt == self.env.target_index
        if params.shaping == Shaping.POTENTIAL and o_hat_here is None:
            raise ValueError("o_hat_here: potential shaping needs the observer's value of the current cell")
        reward = float(
            step_reward(terminated, nxt in self._visited, r_goal=params.reward_goal,
                        r_step=params.reward_step, r_revisit=params.reward_revisit)
        )  # fmt: skip
        shaped = float(
            shaped_reward(
                params.shaping, reward, o_hat=float(o_hat), beta=params.beta, gamma=params.gamma,
                o_hat_here=0.0 if o_hat_here is None else float(o_hat_here), terminated=terminated,
            )
        )  # fmt: skip
        # The step learner is a batch of one of the same rule as the lockstep engine.
        q_update(self.q, np.array([pos]), actions=np.array([action]), next_rows=np.array([nxt]),
                 shaped=shaped, terminated=terminated, alpha=params.alpha, gamma=params.gamma)  # fmt: skip
        k = self.step + 1
        self._p_sum, self._kp_sum = running_sums(
            self._p_sum, self._kp_sum, steps=k, p=float(self._tables.p_target[nxt])
        )
        self.trajectory.append(nxt)
        self._visited.add(nxt)
        self._pending = None
        self.steps_trained += 1
        episode = self.episode
        truncated = not terminated and k >= params.max_steps
        if terminated or truncated:
            self.episode += 1
            self._start_episode()
        return StepOutcome(
            reward=reward, o_hat=float(o_hat), terminated=terminated, truncated=truncated, episode=episode
        )

    def train(self, observer: Observer) -> None:
        """Run to the end with a simulated observer."""
        potential = self.params.shaping == Shaping.POTENTIAL
        while not self.done:
            here = self.state_feedback(observer) if potential else None
            self.feedback(self.model_feedback(observer), o_hat_here=here)

    # ------------------------------------------------------------ evaluation
    def greedy(self) -> GreedyRollout:
        """The greedy trajectory from the start (at most rows x cols steps) and its legibility."""
        paths, reached = greedy_rollouts(
            self._tables,
            self.q[None],
            env_index=np.array([0]),
            start=np.array([self.env.start_index]),
            target=np.array([self.env.target_index]),
            max_len=np.array([self.env.n_cells]),
        )
        ok = bool(reached[0])
        return GreedyRollout(
            cells=[self.env.cell(c) for c in paths[0]],
            reached=ok,
            legibility=rollout_legibility(self._tables, 0, cells=paths[0]) if ok else None,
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
            "q": base64.b64encode(self.q.astype("<f8").tobytes()).decode("ascii"),
            "episode": self.episode,
            "steps_trained": self.steps_trained,
            "trajectory": self.trajectory,
            "pending": [self._pending.action, self._pending.indices[-1]] if self._pending else None,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_state(), separators=(",", ":"))

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> StepLearner:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported learner state version {state.get('version')!r}")
        env = cached_environment(state["env"])
        q = np.frombuffer(base64.b64decode(state["q"]), dtype="<f8").astype(np.float64)
        learner = cls(
            env,
            seed=state["seed"],
            run=state["run"],
            episodes=state["episodes"],
            params=LearningParameters.from_dict(state["params"]),
            q=q.reshape(env.n_cells, N_ACTIONS).copy(),
        )
        learner.episode = int(state["episode"])
        learner.steps_trained = int(state["steps_trained"])
        learner._start_episode()
        # Replaying the visited cells re-derives the running sums with the
        # same additions in the same order, hence the same bits.
        for k, cell in enumerate(state["trajectory"][1:], start=1):
            learner._p_sum, learner._kp_sum = running_sums(
                learner._p_sum, learner._kp_sum, steps=k, p=float(learner._tables.p_target[cell])
            )
            learner.trajectory.append(int(cell))
            learner._visited.add(int(cell))
        pending = state.get("pending")
        if pending:
            learner._pending = Snippet(
                episode=learner.episode,
                steps=learner.step + 1,
                action=int(pending[0]),
                indices=(*learner.trajectory, int(pending[1])),
                env=env,
            )
        return learner

    @classmethod
    def from_json(cls, text: str | bytes) -> StepLearner:
        return cls.from_state(json.loads(text))
