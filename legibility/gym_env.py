"""The grid as a Gymnasium environment (the method's (docs/method.md) dynamics and rewards).

The learners read the same transition table directly for speed; this class
is the standard interface for anyone who wants to plug in another agent.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from legibility.environment import N_ACTIONS, Environment, get_preset
from legibility.parameters import LearningParameters
from legibility.rule import step_reward


class GridEnv(gym.Env[np.int64, np.int64]):
    """Observation: the agent's cell index ``row * cols + col``; actions 0 up, 1 down, 2 left, 3 right.

    ``terminated`` when the target goal is entered; ``truncated`` after
    ``params.max_steps`` steps. ``info`` carries the cell as ``(row, col)`` and
    the goal posterior P(g | prefix) of the trajectory so far.
    """

    # gymnasium declares metadata an instance attribute (a ClassVar would not override it)
    metadata: dict[str, Any] = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        env: Environment | str = "env1",
        params: LearningParameters | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.grid = get_preset(env) if isinstance(env, str) else env
        self.params = params or LearningParameters()
        self.observation_space = gym.spaces.Discrete(self.grid.n_cells)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self.render_mode = render_mode
        from legibility.inference import goal_probability_table

        self._posterior = goal_probability_table(self.grid)
        self._position = self.grid.start_index
        self._visited: set[int] = set()
        self._steps = 0

    def _info(self) -> dict[str, Any]:
        return {
            "cell": self.grid.cell(self._position),
            "steps": self._steps,
            "goal_probabilities": self._posterior[self._position].copy(),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.int64, dict[str, Any]]:
        super().reset(seed=seed)  # the dynamics are deterministic; np_random is unused
        self._position = self.grid.start_index
        self._visited = {self._position}
        self._steps = 0
        return np.int64(self._position), self._info()

    def step(self, action: Any) -> tuple[np.int64, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action: expected 0..3, got {action!r}")
        nxt = int(self.grid.transitions[self._position, int(action)])
        terminated = nxt == self.grid.target_index
        p = self.params
        reward = float(
            step_reward(terminated, nxt in self._visited, r_goal=p.reward_goal, r_step=p.reward_step,
                        r_revisit=p.reward_revisit)
        )  # fmt: skip
        self._position = nxt
        self._visited.add(nxt)
        self._steps += 1
        truncated = not terminated and self._steps >= self.params.max_steps
        return np.int64(nxt), reward, terminated, truncated, self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        lines = []
        for r in range(self.grid.rows):
            row = []
            for c in range(self.grid.cols):
                cell = (r, c)
                if self.grid.index(cell) == self._position:
                    row.append("A")
                elif cell in self.grid.walls:
                    row.append("#")
                elif cell in self.grid.goals:
                    row.append("T" if self.grid.goals.index(cell) == self.grid.target else "G")
                elif cell == self.grid.start:
                    row.append("S")
                else:
                    row.append(".")
            lines.append(" ".join(row))
        return "\n".join(lines)
