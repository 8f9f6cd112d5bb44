"""Learning parameters with the paper's defaults (DESIGN section 3)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from enum import StrEnum
from typing import Any, ClassVar


class Shaping(StrEnum):
    """The shaped rewards (DESIGN section 6, ``simulate --shaping``); see ``LearningParameters.shaping``."""

    PAPER = "paper"
    COST = "cost"
    POTENTIAL = "potential"


#: In this order: the compiled loop's shaping codes are the indices here.
SHAPINGS: tuple[Shaping, ...] = tuple(Shaping)


@dataclass(frozen=True, kw_only=True)
class LearningParameters:
    """Everything that defines how one learner learns, besides its observer."""

    # Read by pydantic when a study config embeds these parameters: unknown keys are errors.
    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid"}

    alpha: float = 0.9
    """Q-learning step size."""
    gamma: float = 0.9
    """Discount factor."""
    epsilon: float = 0.1
    """Probability of a uniformly random action (out of all four) in training."""
    beta1: float = 0.1
    """First factor of the shaping weight; the paper sets it to -r_p."""
    beta2: float = 2.0
    """Second factor of the shaping weight: beta = beta1 * beta2."""
    sigma: float = 0.3
    """Distance scale of the Q-OBS-D observer."""
    reward_goal: float = 0.0
    """r_g: reward for entering the target goal (the episode terminates)."""
    reward_step: float = -0.1
    """r_p: reward for entering a cell not yet visited in this episode."""
    reward_revisit: float = -0.2
    """r_p2: reward for entering an already visited cell (the start and staying in place count)."""
    q_init_low: float = 0.0
    """Lower bound of the uniform initial Q-values."""
    q_init_high: float = 2.0
    """Upper bound (exclusive) of the uniform initial Q-values."""
    max_steps: int = 1000
    """An episode is truncated after this many steps (no bootstrap cut on truncation)."""
    shaping: Shaping = Shaping.PAPER
    """How O-hat shapes the reward r of entering s' (beta = beta1 * beta2):

    * ``"paper"``: r + beta O-hat (DESIGN section 3). Every step near the target
      is rewarding, so a learner can gain by circling there instead of arriving.
    * ``"cost"``: r - beta (1 - O-hat). No step is ever rewarding (no positive
      cycle); a step costs more the less it tells the observer.
    * ``"potential"``: r + gamma Phi(s') - Phi(s) (Ng et al. 1999) with
      Phi(s) = beta O-hat(s), the observer's value of the cell s alone, and
      Phi = 0 on entering the target (terminal), as Ng et al. do, so that the
      shaping telescopes to -Phi(start) on every episode that arrives and leaves
      the optimal policy unchanged. Needs an observer whose O-hat is a function
      of the cell (Q-L, Q-OBS-D, Q-OBS-P); Q-OBS-L's depends on the whole prefix.
    """

    @property
    def beta(self) -> float:
        return self.beta1 * self.beta2

    def __post_init__(self) -> None:
        if self.shaping in SHAPINGS:  # a name given as a plain string (JSON, a flag) becomes the member
            object.__setattr__(self, "shaping", Shaping(self.shaping))
        checks = {
            "alpha": 0 < self.alpha <= 1,
            "gamma": 0 <= self.gamma <= 1,
            "epsilon": 0 <= self.epsilon <= 1,
            "sigma": self.sigma >= 0,
            "q_init_high": self.q_init_high > self.q_init_low,
            "max_steps": isinstance(self.max_steps, int) and self.max_steps >= 1,
            "shaping": self.shaping in SHAPINGS,
        }
        for name, ok in checks.items():
            if not ok:
                hint = f"; choose from {', '.join(SHAPINGS)}" if name == "shaping" else ""
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}{hint}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearningParameters:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown learning parameter")
        return cls(**data)
