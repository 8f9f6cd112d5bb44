"""Study configurations and API bodies (pydantic; served in the OpenAPI docs)."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from legibility.environment import PRESETS, Environment, InvalidEnvironment, cached_environment
from legibility.parameters import LearningParameters, Shaping

ModelObserverName = Literal["Q-L", "Q-OBS-D", "Q-OBS-P", "Q-OBS-L"]
ObserverName = Literal["human", "Q-L", "Q-OBS-D", "Q-OBS-P", "Q-OBS-L"]
CellList = list[Annotated[list[int], Field(min_length=2, max_length=2)]]
Slug = Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")]
Strategy = Literal["every-step", "learned"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ConditionConfig(Strict):
    name: str | None = Field(None, max_length=64, description="Defaults to the observer's name.")
    observer: ObserverName
    runs: int = Field(1, ge=1, le=500)
    shaping: Shaping | None = Field(
        None,
        description="The shaped reward of this condition's learners: paper r + beta*O-hat, cost "
        "r - beta*(1 - O-hat), or potential r + gamma*Phi(s') - Phi(s) with Phi = beta*O-hat(s) "
        "(model observers whose O-hat is a function of the cell only). Defaults to parameters.shaping.",
    )
    strategy: Strategy | None = Field(None, description="Human conditions: overrides human_feedback.strategy.")
    guess_budget: int | None = Field(
        None, ge=1, le=100_000, description="Human conditions: overrides human_feedback.guess_budget."
    )


class HumanFeedbackPolicy(Strict):
    """Which steps of a human condition people judge; the rest use the fallback observer."""

    judged_episodes: Literal["all"] | list[Annotated[int, Field(ge=0)]] = "all"
    every_steps: int = Field(1, ge=1, description="People judge steps K = 1, 1 + n, 1 + 2n, ...")
    reuse_identical_prefixes: bool = Field(
        True, description="An identical prefix judged before (same environment) reuses its O-hat."
    )
    guesses_per_snippet: int = Field(1, ge=1, le=100)
    deadline_seconds: float | None = Field(
        None, gt=0, description="After this, a snippet resolves with the guesses it has, or falls back."
    )
    fallback_observer: ModelObserverName = "Q-OBS-P"
    lease_seconds: float = Field(120, gt=0, le=86_400, description="How long a participant holds a task.")
    strategy: Strategy = Field(
        "every-step",
        description="every-step: a person judges each judged agent step (the paper's model); learned: "
        "the runs train against a model of the participants fitted to their guesses, and people are "
        "asked only where the model is unsure and it matters (needs guess_budget).",
    )
    guess_budget: int | None = Field(
        None, ge=1, le=100_000, description="learned: the guesses a human condition may use in total."
    )
    round_guesses: int = Field(100, ge=1, le=10_000, description="learned: guesses per round before a refit.")
    guesses_per_query: int = Field(4, ge=1, le=100, description="learned: people asked about each prefix.")
    max_snippet_cells: int = Field(
        20, ge=2, le=1_000, description="The longest prefix people are shown (cells); longer ones are not asked."
    )

    def judges(self, episode: int, steps: int) -> bool:
        """Whether step K = ``steps`` of ``episode`` goes to people (every-step strategy)."""
        if self.judged_episodes != "all" and episode not in self.judged_episodes:
            return False
        return (steps - 1) % self.every_steps == 0


class KnownAnswerItem(Strict):
    """A practice or attention-check snippet whose right answer is known."""

    path: CellList = Field(min_length=2)
    goal: int = Field(ge=0, description="Index (in the environment's goals) of the right answer.")


class AttentionChecks(Strict):
    """Known-answer snippets interleaved with the tasks; each is shown once per participant."""

    items: list[KnownAnswerItem] = Field(min_length=1)
    every: int = Field(5, ge=1, description="One check after every this many tasks.")
    max_failures: int = Field(2, ge=1, description="Failing this many excludes the participant.")


class Question(Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    text: str
    kind: Literal["text", "likert", "choice"] = "text"
    options: list[str] | None = None
    required: bool = True


class StudyBase(Strict):
    slug: Slug
    title: str = "Where is the agent going?"
    environment: str | dict[str, Any] = Field(
        "env1", description="A preset name (env1..env5) or a custom environment object."
    )
    participant_quota: int = Field(100, ge=1, le=100_000)
    tasks_per_participant: int = Field(20, ge=1, le=10_000)
    consent_text: str = "I agree to take part in this study and that my anonymous answers are stored."
    instructions_text: str = (
        "An agent moves on a grid towards one of the marked goals. Watch it and click the goal "
        "you think it is heading to."
    )
    completion_url: str | None = Field(
        None, description="Where participants go when done, e.g. Prolific's URL with the code."
    )
    completion_code: str | None = Field(None, max_length=64)
    no_consent_url: str | None = Field(
        None,
        max_length=2048,
        description="Where participants who decline consent go (e.g. Prolific's completion URL with a "
        "NOCONSENT code); without it they are told they can close the page.",
    )
    animation_step_ms: int = Field(
        250, ge=30, le=5000, description="Milliseconds per agent step in snippets."
    )
    ask_confidence: bool = False
    pilot: bool = False
    exclusive_group: str | None = Field(
        None, max_length=64, description="Studies sharing a group are exclusive: one participation."
    )
    practice: list[KnownAnswerItem] = []
    attention_checks: AttentionChecks | None = None
    questionnaire: list[Question] = []

    @field_validator("no_consent_url")
    @classmethod
    def _no_consent_url(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("https://", "http://")):
            raise ValueError(
                "give an http(s) URL, e.g. https://app.prolific.com/submissions/complete?cc=NOCONSENT"
            )
        return value

    @field_validator("environment")
    @classmethod
    def _environment(cls, value: str | dict[str, Any]) -> str | dict[str, Any]:
        if isinstance(value, str):
            if value not in PRESETS:
                raise ValueError(f"unknown preset {value!r}; presets are {', '.join(PRESETS)}")
        else:
            try:
                Environment.from_dict(value)
            except InvalidEnvironment as exc:
                raise ValueError(str(exc)) from None
        return value

    def env(self) -> Environment:
        if isinstance(self.environment, str):
            return PRESETS[self.environment]
        return cached_environment(self.environment)

    @model_validator(mode="after")
    def _known_answers(self) -> StudyBase:
        env = self.env()
        items = [("practice", i, item) for i, item in enumerate(self.practice)]
        if self.attention_checks:
            items += [("attention_checks.items", i, it) for i, it in enumerate(self.attention_checks.items)]
        for name, i, item in items:
            if item.goal >= env.n_goals:
                raise ValueError(f"{name}[{i}].goal: no goal {item.goal} in the environment")
            try:
                env.validate_path(item.path)
            except ValueError as exc:
                raise ValueError(f"{name}[{i}].{exc}") from None
        return self


class LearningStudyConfig(StudyBase):
    kind: Literal["learning"] = "learning"
    conditions: list[ConditionConfig] = Field(min_length=1)
    episodes: int = Field(120, ge=1, le=10_000)
    seed: int = Field(0, ge=0)
    parameters: LearningParameters = Field(
        default_factory=LearningParameters, description="DESIGN section 3 defaults."
    )
    human_feedback: HumanFeedbackPolicy = HumanFeedbackPolicy()

    @model_validator(mode="after")
    def _unique_condition_names(self) -> LearningStudyConfig:
        names = [condition_name(c) for c in self.conditions]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise ValueError(f"conditions[{i}].name: duplicate condition name {name!r}")
        return self

    @model_validator(mode="after")
    def _potential_needs_a_state_observer(self) -> LearningStudyConfig:
        for i, condition in enumerate(self.conditions):
            if self.condition_parameters(condition).shaping == "potential" and condition.observer in (
                "Q-OBS-L",
                "human",
            ):
                why = (
                    "depends on the whole prefix" if condition.observer == "Q-OBS-L" else "comes from people"
                )
                raise ValueError(
                    f"conditions[{i}].shaping: 'potential' needs an observer whose O-hat is a function "
                    f"of the cell; {condition.observer}'s {why}"
                )
        return self

    @model_validator(mode="after")
    def _strategies_of_human_conditions(self) -> LearningStudyConfig:
        for i, condition in enumerate(self.conditions):
            if condition.observer != "human" and (condition.strategy or condition.guess_budget):
                field = "strategy" if condition.strategy else "guess_budget"
                raise ValueError(f"conditions[{i}].{field}: only human conditions take people's guesses")
            policy = self.condition_policy(condition)
            if condition.observer != "human" or policy.strategy != "learned":
                continue
            if policy.guess_budget is None:
                raise ValueError(f"conditions[{i}].guess_budget: the learned strategy needs a guess budget")
            if policy.fallback_observer == "Q-OBS-L":
                raise ValueError(
                    "human_feedback.fallback_observer: the learned strategy trains on per-cell O-hat "
                    "tables; Q-OBS-L's depends on the whole prefix (choose Q-OBS-P, Q-OBS-D or Q-L)"
                )
        return self

    def condition_policy(self, condition: ConditionConfig) -> HumanFeedbackPolicy:
        """How one condition's learners get people's feedback (its own strategy and budget, if set)."""
        changes = {
            name: getattr(condition, name) for name in ("strategy", "guess_budget") if getattr(condition, name)
        }
        return self.human_feedback.model_copy(update=changes) if changes else self.human_feedback

    def condition_parameters(self, condition: ConditionConfig) -> LearningParameters:
        """The learning parameters of one condition's learners (its own shaping, if it sets one)."""
        if condition.shaping is None or condition.shaping == self.parameters.shaping:
            return self.parameters
        return dataclasses.replace(self.parameters, shaping=condition.shaping)


class TrajectoryItem(Strict):
    label: str | None = Field(None, max_length=128)
    path: CellList = Field(min_length=2)


class FromLearningStudy(Strict):
    """Take the final greedy trajectories of a learning study's finished runs."""

    study: Slug
    best: int = Field(2, ge=0, description="The most legible runs per condition.")
    worst: int = Field(2, ge=0, description="The least legible runs per condition.")


class JudgementStudyConfig(StudyBase):
    kind: Literal["judgement"] = "judgement"
    trajectories: list[TrajectoryItem] = []
    from_study: FromLearningStudy | None = None
    mode: Literal["prefix", "stop"] = Field(
        "prefix", description="prefix: show prefixes of chosen lengths; stop: play whole, stop when sure."
    )
    prefix_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(
        [0.25, 0.5, 0.75], description="Prefix lengths as fractions of each trajectory (prefix mode)."
    )

    @model_validator(mode="after")
    def _some_trajectories(self) -> JudgementStudyConfig:
        if not self.trajectories and self.from_study is None:
            raise ValueError("trajectories: give trajectories, or from_study, or both")
        env = self.env()
        for i, item in enumerate(self.trajectories):
            try:
                env.validate_path(item.path)
            except ValueError as exc:
                raise ValueError(f"trajectories[{i}].{exc}") from None
        return self


StudyConfig = Annotated[LearningStudyConfig | JudgementStudyConfig, Field(discriminator="kind")]


# ------------------------------------------------------------------ API bodies
class JoinRequest(BaseModel):
    model_config = ConfigDict(extra="allow", populate_by_name=True)

    consent: bool = Field(description="False records a refusal and nothing else.")
    PROLIFIC_PID: str | None = Field(None, max_length=128)
    STUDY_ID: str | None = Field(None, max_length=128)
    SESSION_ID: str | None = Field(None, max_length=128)


class ResponseRequest(Strict):
    response_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    task_id: str = Field(min_length=1, max_length=64)
    goal: int = Field(description="Position of the chosen goal in the task's goal list.")
    confidence: int | None = Field(None, ge=1, le=7)
    response_time_ms: float | None = Field(None, ge=0)
    stop_step: int | None = Field(None, ge=0)
    stop_time_ms: float | None = Field(None, ge=0)
    client_shown_at: str | None = Field(None, max_length=40)
    client_answered_at: str | None = Field(None, max_length=40)
    focus_lost: bool = False


class QuestionnaireRequest(Strict):
    answers: dict[str, str]


def condition_name(condition: ConditionConfig) -> str:
    """A condition's name: the one given, else its observer's."""
    return condition.name or condition.observer
