"""Learning parameters with the paper's defaults (the method, docs/method.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from enum import StrEnum
from typing import Any, ClassVar


class Shaping(StrEnum):
    """The shaped rewards (the method (docs/method.md), ``simulate --shaping``); see ``LearningParameters.shaping``."""

    PAPER = "paper"
    COST = "cost"
    POTENTIAL = "potential"
    POLICY = "policy"


#: In this order: the compiled loop's shaping codes are the indices here.
SHAPINGS: tuple[Shaping, ...] = tuple(Shaping)


def default_shaping(observer: str) -> Shaping:
    """The integration form a learner of ``observer`` gets when none is named: the best measured
    one for it (``benchmarks/README.md``; docs/method.md, "Default forms"). Every default in the
    project comes from here: a new study condition's (stored with it), and ``simulate``'s,
    ``robustness``'s and ``plan``'s. The paper's form stays ``LearningParameters``' own default
    (the method as published) and ``make reproduce``'s.

    * a simulated observer (Q-OBS-D, -P, -L): ``policy``. In the paper protocol (100 sessions x
      120 episodes, env1-env5) it arrives in 100 of 100 sessions at seed 0 (98-100 at seeds 1, 2),
      at most 0.010 from the frontier's most legible shortest path; the cost form in 96-100, up to
      0.027 from it, and Q-OBS-P in 36 of 40 in env4 at seed 11 (``benchmarks/shaping_forms.py``).
      On a plane's ``lattice`` (8 moves) too: on three planes (the env5 template, a pilot plane
      and docs/plane.md's square obstacle; 40 sessions x 120 episodes, seeds 0 and 1) it arrives
      in 579 of 720 sessions with a mean lambda of 0.573-0.821, the cost form in 235 of 720
      with 0.477-0.776 (``benchmarks/plane_shaping.py``): one form for both kinds of workspace.
    * people (``human``): ``cost``. Learned from guesses, it is non-inferior to Q-OBS-P at every
      budget down to 50 guesses in both settings measured; the policy form only from 100 guesses
      on env1 (``benchmarks/learned_budgets.py``).
    * Q-L, no observer: ``paper``, whose reward with O-hat = 0 is the environment's r: plain
      epsilon-greedy Q-learning, the paper's baseline (the cost form would charge it beta more
      per step; the policy form would make it Boltzmann)."""
    from legibility.observers import ObserverName  # here: the observers import numpy, parameters nothing

    name = ObserverName(observer)
    if name == ObserverName.Q_L:
        return Shaping.PAPER
    if name == ObserverName.HUMAN:
        return Shaping.COST
    return Shaping.POLICY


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
    """Probability of a uniformly random action (out of all four) in training (policy shaping draws
    from its Boltzmann policy instead: ``temperature``)."""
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

    * ``"paper"``: r + beta O-hat (the method, docs/method.md). Every step near the target
      is rewarding, so a learner can gain by circling there instead of arriving.
    * ``"cost"``: r - beta (1 - O-hat). No step is ever rewarding (no positive
      cycle); a step costs more the less it tells the observer.
    * ``"potential"``: r + gamma Phi(s') - Phi(s) (Ng et al. 1999) with
      Phi(s) = beta O-hat(s), the observer's value of the cell s alone, and
      Phi = 0 on entering the target (terminal), as Ng et al. do, so that the
      shaping telescopes to -Phi(start) on every episode that arrives and leaves
      the optimal policy unchanged. Needs an observer whose O-hat is a function
      of the cell (Q-L, Q-OBS-D, Q-OBS-P); Q-OBS-L's depends on the whole prefix.
    * ``"policy"``: policy shaping (Griffith et al. 2013, Advise): the reward stays
      the environment's r; each step is labelled +1 when O-hat rises along it, -1 when
      it falls, and the action is drawn from the learner's Boltzmann policy over Q (of
      ``temperature``; ``epsilon`` is not used) times the feedback policy of ``consistency``
      (``legibility.rule.advise_policy``).
    """
    consistency: float = 0.55
    """C of policy shaping (0.5 < C < 1): the probability that a label is right. The
    feedback policy is proportional to C^Delta(s,a) (1 - C)^(sum of the other actions' Delta).
    0.55 from the pilot of ``benchmarks/shaping_forms.py`` on its own grid (not env1-env5)."""
    temperature: float = 0.05
    """tau of policy shaping's own policy, Boltzmann's exp(Q(s, a) / tau) normalised over the
    actions: the learner's own policy in Advise's product (``legibility.rule.boltzmann_policy``), > 0.
    From the pilot of ``benchmarks/shaping_forms.py`` on its own grid (not env1-env5)."""
    observer_known_goals: tuple[int, ...] | None = None
    """The goals a simulated observer knows (indices into the environment's goals, the
    target among them): its P(g) is over those goals alone, the prior renormalised.
    None: every goal (the paper)."""

    @property
    def beta(self) -> float:
        return self.beta1 * self.beta2

    def __post_init__(self) -> None:
        if self.shaping in SHAPINGS:  # a name given as a plain string (JSON, a flag) becomes the member
            object.__setattr__(self, "shaping", Shaping(self.shaping))
        if self.observer_known_goals is not None:  # a JSON list becomes a sorted tuple without repeats
            known = self.observer_known_goals
            if not all(isinstance(g, int) and not isinstance(g, bool) and g >= 0 for g in known):
                raise ValueError(f"observer_known_goals: invalid value {known!r}; expected goal indices")
            object.__setattr__(self, "observer_known_goals", tuple(sorted(set(known))))
        checks = {
            "alpha": 0 < self.alpha <= 1,
            "gamma": 0 <= self.gamma <= 1,
            "epsilon": 0 <= self.epsilon <= 1,
            "sigma": self.sigma >= 0,
            "q_init_high": self.q_init_high > self.q_init_low,
            "max_steps": isinstance(self.max_steps, int) and self.max_steps >= 1,
            "shaping": self.shaping in SHAPINGS,
            "consistency": 0.5 < self.consistency < 1,
            "temperature": self.temperature > 0,
            "observer_known_goals": self.observer_known_goals is None or len(self.observer_known_goals) >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                hint = f"; choose from {', '.join(SHAPINGS)}" if name == "shaping" else ""
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}{hint}")

    def to_dict(self) -> dict[str, Any]:
        """The fields; those added after the first stored studies only when set (so that a
        stored config or learner state of the reward-shaping forms reads as it did)."""
        data = asdict(self)
        for name in _LATER_FIELDS:
            if data[name] == _DEFAULTS[name]:
                del data[name]
        if data.get("observer_known_goals") is not None:
            data["observer_known_goals"] = list(data["observer_known_goals"])
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearningParameters:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown learning parameter")
        return cls(**data)


#: Fields added after studies were first stored: ``to_dict`` leaves them out at their defaults.
_LATER_FIELDS = ("consistency", "temperature", "observer_known_goals")
_DEFAULTS = {f.name: f.default for f in fields(LearningParameters)}
