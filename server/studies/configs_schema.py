"""The study configuration: the JSON an experimenter posts to create a study (pydantic; served
in the OpenAPI docs), its parts and their validation. ``server.studies.answers`` holds the
answers of the experimenter's study routes; ``server.studies.configs`` caches the configs of
stored studies."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import ConfigDict, Field, TypeAdapter, ValidationInfo, field_validator, model_validator

from legibility.environment import PRESETS, Environment, InvalidEnvironment, cached_environment
from legibility.learner import JudgedSteps, judges_step
from legibility.observers import ObserverName
from legibility.parameters import LearningParameters, Shaping, default_shaping
from legibility.workspace import (
    Workspace,
    cached_learning_environment,
    cached_workspace,
)
from server.api import Strict
from server.enums import SnippetMode, Strategy, StudyKind
from server.limits import (
    MAX_CELL_GOALS,
    MAX_EPISODE_STEPS,
    MAX_GOALS,
    MAX_INT32,
    MAX_PATH_CELLS,
    MAX_RUN_EPISODES,
    MAX_RUNS,
)

if TYPE_CHECKING:
    from server.models import Study

# The names as plain strings in a config (JSON and the stored dicts alike); strict mode
# alone would want the enum member itself from Python input. Anything else is refused.
ConditionObserver = Annotated[ObserverName, Field(strict=False)]
ModelObserver = Literal[ObserverName.Q_L, ObserverName.Q_OBS_D, ObserverName.Q_OBS_P, ObserverName.Q_OBS_L]
ShapingName = Annotated[Shaping, Field(strict=False)]
StrategyName = Annotated[Strategy, Field(strict=False)]
CellList = list[Annotated[list[int], Field(min_length=2, max_length=2)]]
#: A path in the study's workspace: cells [row, col] on a grid, points [x, y] or timed points
#: [x, y, t] on a plane (the workspace checks which).
PathList = list[Annotated[list[int | float], Field(min_length=2, max_length=3)]]
SLUG_PATTERN = r"^[a-z0-9][a-z0-9-]{0,62}$"
Slug = Annotated[str, Field(pattern=SLUG_PATTERN)]
PROLIFIC_HOSTS = ("prolific.com", "prolific.co", "prolific.ac")


class ConditionConfig(Strict):
    name: str | None = Field(None, max_length=64, description="Defaults to the observer's name.")
    observer: ConditionObserver
    runs: int = Field(1, ge=1, le=MAX_RUNS)
    shaping: ShapingName | None = Field(
        None,
        description="The shaped reward of this condition's learners: paper r + beta*O-hat, cost "
        "r - beta*(1 - O-hat), or potential r + gamma*Phi(s') - Phi(s) with Phi = beta*O-hat(s) "
        "(model observers whose O-hat is a function of the cell only), or policy (Advise: labels, from "
        "O-hat or people's guesses, shape the action choice). Defaults to parameters.shaping if given, else "
        "to the observer's best measured form (policy for Q-OBS-D/P/L, cost for human, paper for Q-L).",
    )
    strategy: StrategyName | None = Field(
        None, description="Human conditions: overrides human_feedback.strategy."
    )
    guess_budget: int | None = Field(
        None, ge=1, le=100_000, description="Human conditions: overrides human_feedback.guess_budget."
    )


class HumanFeedbackPolicy(Strict):
    """Which steps of a human condition people judge; the rest use the fallback observer."""

    judged_episodes: Literal["all"] | list[Annotated[int, Field(ge=0, le=MAX_RUN_EPISODES)]] = Field(
        "all", max_length=10_000
    )
    every_steps: int = Field(
        1, ge=1, le=MAX_EPISODE_STEPS, description="People judge steps K = 1, 1 + n, 1 + 2n, ..."
    )
    reuse_identical_prefixes: bool = Field(
        True, description="An identical prefix judged before (same environment) reuses its O-hat."
    )
    guesses_per_snippet: int = Field(1, ge=1, le=100)
    deadline_seconds: float | None = Field(
        None,
        gt=0,
        le=30 * 86_400,
        description="After this (at most 30 days), a snippet resolves with the guesses it has, or falls back.",
    )
    fallback_observer: ModelObserver = ObserverName.Q_OBS_P
    lease_seconds: float = Field(120, gt=0, le=86_400, description="How long a participant holds a task.")
    strategy: StrategyName = Field(
        Strategy.EVERY_STEP,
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
        20,
        ge=2,
        le=1_000,
        description="The longest prefix people are shown (cells); longer ones are not asked.",
    )

    def judges(self, episode: int, steps: int) -> bool:
        """Whether step K = ``steps`` of ``episode`` goes to people (every-step strategy)."""
        return judges_step(episode, steps, episodes=self.episodes_judged(), every_steps=self.every_steps)

    def episodes_judged(self) -> frozenset[int] | None:
        """The judged episodes (None: every one), as ``legibility.learner.judges_step`` reads them."""
        return None if self.judged_episodes == "all" else frozenset(self.judged_episodes)

    def judged_steps_of(self, env: Environment) -> JudgedSteps:
        """The stop test of a run of ``env`` (its learner's own environment): the steps people judge."""
        return JudgedSteps(env, max_snippet_cells=self.max_snippet_cells, every_steps=self.every_steps,
                           episodes=self.episodes_judged())  # fmt: skip

    def judged_steps(self, steps: int) -> int:
        """How many of steps K = 1 ... ``steps`` of a judged episode ``judges`` gives to people."""
        return -(-steps // self.every_steps)


class KnownAnswerItem(Strict):
    """A practice or attention-check snippet whose right answer is known."""

    path: PathList = Field(min_length=2, max_length=MAX_PATH_CELLS)
    goal: int = Field(
        ge=0, le=MAX_INT32, description="Index (in the environment's goals) of the right answer."
    )


class AttentionChecks(Strict):
    """Known-answer snippets interleaved with the tasks; each is shown once per participant."""

    items: list[KnownAnswerItem] = Field(min_length=1, max_length=100)
    every: int = Field(5, ge=1, le=10_000, description="One check after every this many tasks.")
    max_failures: int = Field(2, ge=1, le=100, description="Failing this many excludes the participant.")
    end_on_exclusion: bool = Field(
        False, description="An excluded participant is done at once (screened out), with no more tasks."
    )


class Question(Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    text: str = Field(max_length=2_000)
    kind: Literal["text", "likert", "choice"] = "text"
    options: list[Annotated[str, Field(max_length=200)]] | None = Field(None, max_length=50)
    required: bool = True


class StudyBase(Strict):
    slug: Slug
    title: str = Field("Where is the agent going?", max_length=200)
    environment: str | dict[str, Any] = Field(
        "env1", description="A preset name (env1..env5) or a custom environment object."
    )
    participant_quota: int = Field(100, ge=1, le=100_000)
    tasks_per_participant: int = Field(20, ge=1, le=10_000)
    consent_text: str = Field(
        "I agree to take part in this study and that my anonymous answers are stored.", max_length=20_000
    )
    instructions_text: str = Field(
        "An agent moves towards one of the marked goals. Watch it and click the goal "
        "you think it is heading to.",
        max_length=20_000,
    )
    completion_url: str | None = Field(
        None,
        max_length=2_000,
        description="Where participants go when done: an http(s) URL; Prolific's must carry {code}.",
    )
    require_external_id: bool | None = Field(
        None,
        description="Joins must carry a PROLIFIC_PID. Default: on when completion_url is Prolific's.",
    )
    completion_code: str | None = Field(None, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    screen_out_url: str | None = Field(
        None,
        max_length=2_000,
        description="Where participants screened out by the attention checks go (default: completion_url); "
        "an http(s) URL; Prolific's must carry {code}.",
    )
    screen_out_code: str | None = Field(
        None,
        max_length=64,
        pattern=r"^[A-Za-z0-9_-]+$",
        description="The code screened-out participants get (default: the completion code).",
    )
    no_consent_url: str | None = Field(
        None,
        max_length=2048,
        description="Where participants who decline consent go (e.g. Prolific's completion URL with a "
        "NOCONSENT code); without it they are told they can close the page.",
    )
    animation_step_ms: int = Field(
        250, ge=30, le=5000, description="Milliseconds per agent step in snippets (grids)."
    )
    animation_speed: float = Field(
        2.0,
        gt=0,
        le=1_000,
        description="Planes: the agent's speed in the plane's units per second (a timed path plays on "
        "its own times, in seconds).",
    )
    ask_confidence: bool = False
    pilot: bool = False
    exclusive_group: str | None = Field(
        None, max_length=64, description="Studies sharing a group are exclusive: one participation."
    )
    practice: list[KnownAnswerItem] = Field([], max_length=50)
    attention_checks: AttentionChecks | None = None
    questionnaire: list[Question] = Field([], max_length=100)

    @field_validator("no_consent_url")
    @classmethod
    def _no_consent_url(cls, value: str | None) -> str | None:
        if value is not None and not _is_http_url(value):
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
            return value
        goals = value.get("goals")
        if isinstance(goals, list) and len(goals) > MAX_GOALS:  # before any table is built
            raise ValueError(
                f"goals: {len(goals)} goals; a study has at most {MAX_GOALS} goals "
                f"(the participant page has {MAX_GOALS} colours to tell them apart)"
            )
        if value.get("kind", "grid") != "grid":  # a plane: its own rules (legibility.plane)
            try:
                cached_workspace(value)
            except InvalidEnvironment as exc:
                raise ValueError(str(exc)) from None
            return value
        try:
            env = Environment.from_dict({k: v for k, v in value.items() if k != "kind"})
        except InvalidEnvironment as exc:
            raise ValueError(str(exc)) from None
        if env.n_cells * env.n_goals > MAX_CELL_GOALS:
            raise ValueError(
                f"goals: {env.n_cells} cells x {env.n_goals} goals = {env.n_cells * env.n_goals}; "
                f"at most {MAX_CELL_GOALS} (the size of the per-goal tables a study computes)"
            )
        return value

    def env(self) -> Environment:
        """Where the study's learners move: its grid, or its plane's lattice (legibility.lattice,
        at the learning study's ``resolution``; its default when none is given)."""
        if isinstance(self.environment, str):
            return PRESETS[self.environment]
        if self.environment.get("kind", "grid") != "grid":
            resolution = getattr(self, "resolution", None)
            return cached_learning_environment({**self.environment, "resolution": resolution})
        return cached_environment({k: v for k, v in self.environment.items() if k != "kind"})

    def workspace(self) -> Workspace[Any]:
        """The study's workspace, grid or plane: what judgement tasks are shown in and scored by."""
        return cached_workspace(self.environment)

    @property
    def external_id_required(self) -> bool:
        if self.require_external_id is not None:
            return self.require_external_id
        return self.completion_url is not None and _is_prolific(self.completion_url)

    @field_validator("completion_url", "screen_out_url")
    @classmethod
    def _completion_url(cls, value: str | None) -> str | None:
        if value is None:
            return value
        if not _is_http_url(value):
            raise ValueError(
                "expected an http(s) URL such as https://app.prolific.com/submissions/complete?cc={code}"
            )
        if _is_prolific(value) and "{code}" not in value:
            raise ValueError("a Prolific completion URL needs the {code} placeholder (e.g. ?cc={code})")
        return value

    # Environment-dependent checks are field validators (not model ones), so their
    # errors come with the other fields' errors, each naming its field.
    @field_validator("practice")
    @classmethod
    def _practice(cls, items: list[KnownAnswerItem], info: ValidationInfo) -> list[KnownAnswerItem]:
        env = _workspace_of(info)
        if env is not None:
            _check_known_answers(env, "practice", items=items)
            for i, item in enumerate(items):
                # every task of a study has the environment's target as its answer: a
                # practice round answered with it would give every task away
                if item.goal == env.target:
                    raise ValueError(
                        f"practice[{i}].goal: the target goal would be revealed (practice answers are shown); "
                        "use another goal"
                    )
        return items

    @field_validator("attention_checks")
    @classmethod
    def _attention(cls, checks: AttentionChecks | None, info: ValidationInfo) -> AttentionChecks | None:
        env = _workspace_of(info)
        if env is not None and checks is not None:
            _check_known_answers(env, "attention_checks.items", items=checks.items)
        return checks


def _is_http_url(value: str) -> bool:
    parts = urlsplit(value)
    return parts.scheme in ("http", "https") and bool(parts.hostname) and not any(c.isspace() for c in value)


def _is_prolific(url: str) -> bool:
    host = (urlsplit(url).hostname or "").lower()
    return any(host == h or host.endswith("." + h) for h in PROLIFIC_HOSTS)


def _workspace_of(info: ValidationInfo) -> Workspace[Any] | None:
    """The workspace validated before this field (None when it was invalid)."""
    value = info.data.get("environment")
    return None if value is None else cached_workspace(value)


def _check_known_answers(env: Workspace[Any], name: str, *, items: list[KnownAnswerItem]) -> None:
    for i, item in enumerate(items):
        if item.goal >= env.n_goals:
            raise ValueError(f"{name}[{i}].goal: no goal {item.goal} in the environment")
        check_path(env, item.path, field=f"{name}[{i}]")


def check_path(env: Workspace[Any], path: Any, *, field: str) -> None:
    """A path checked by its workspace's rules; the error names ``field`` and the bad point or segment."""
    try:
        env.read_path(path)
    except ValueError as exc:
        text = str(exc)  # "path[i]: ..." names its point; a plane's "segment i ..." its segment
        raise ValueError(f"{field}.{text if text.startswith('path') else 'path: ' + text}") from None


def _kind_is_required(schema: dict[str, Any]) -> None:
    # The union is told apart by ``kind``: a body must carry it (the default serves Python callers).
    schema.setdefault("required", [])
    if "kind" not in schema["required"]:
        schema["required"].insert(0, "kind")


class LearningStudyConfig(StudyBase):
    model_config = ConfigDict(json_schema_extra=_kind_is_required)

    kind: Literal[StudyKind.LEARNING] = StudyKind.LEARNING
    conditions: list[ConditionConfig] = Field(min_length=1, max_length=20)
    episodes: int = Field(120, ge=1, le=10_000)
    seed: int = Field(0, ge=0, le=MAX_INT32)
    parameters: LearningParameters = Field(
        default_factory=LearningParameters,
        description="the method (docs/method.md) defaults. shaping, when given, is the form of every "
        "condition that names none; when not, each such condition gets its observer's best measured form "
        "(policy for Q-OBS-D/P/L, cost for human, paper for Q-L), stored with it.",
    )
    human_feedback: HumanFeedbackPolicy = HumanFeedbackPolicy()
    resolution: float | None = Field(
        None,
        gt=0,
        le=1e6,
        description="Planes: the side of the lattice cells the learners move on (8-connected; cells "
        "whose centre is in an obstacle blocked). Default: the plane's longer side / 16, written into "
        "the stored config.",
        validate_default=True,
    )

    @model_validator(mode="before")
    @classmethod
    def _default_forms(cls, data: Any) -> Any:
        # Each condition that names no form, in a study that names none, gets its observer's
        # (legibility.parameters.default_shaping), written into the stored config; a stored
        # config read back names every condition's, so its forms never change.
        if not isinstance(data, dict) or not isinstance(data.get("conditions"), list):
            return data
        parameters = data.get("parameters")
        if not isinstance(parameters, dict | None) or (parameters and "shaping" in parameters):
            return data  # given: LearningParameters itself, or a study-level form
        return {**data, "conditions": [_with_default_form(c) for c in data["conditions"]]}

    @field_validator("parameters", mode="before")
    @classmethod
    def _parameters(cls, value: Any) -> Any:
        # a dataclass: strict mode would want an instance, JSON gives an object
        if isinstance(value, dict):
            types = {f.name: f.type for f in dataclasses.fields(LearningParameters)}
            numbers = {name for name, kind in types.items() if kind in ("float", "int", float, int)}
            for name, number in value.items():
                if name not in numbers:
                    continue  # e.g. shaping: LearningParameters checks it
                if isinstance(number, bool) or not isinstance(number, int | float):
                    raise ValueError(f"{name}: expected a number, got {number!r}")
                if not math.isfinite(number) or abs(number) > 1e6:
                    raise ValueError(f"{name}: expected a finite number of magnitude at most 1e6")
            if not 1 <= value.get("max_steps", 1) <= MAX_EPISODE_STEPS:
                raise ValueError(f"max_steps: expected 1 to {MAX_EPISODE_STEPS}")
            # 2 means 2.0, as pydantic's coercion made it
            value = {k: float(v) if types.get(k) in ("float", float) else v for k, v in value.items()}
            try:
                return LearningParameters.from_dict(value)
            except (TypeError, ValueError) as exc:
                raise ValueError(str(exc)) from None
        return value

    @field_validator("human_feedback")
    @classmethod
    def _judged_within_episodes(
        cls, policy: HumanFeedbackPolicy, info: ValidationInfo
    ) -> HumanFeedbackPolicy:
        episodes = info.data.get("episodes")
        if episodes is not None and policy.judged_episodes != "all":
            for i, episode in enumerate(policy.judged_episodes):
                if episode >= episodes:
                    raise ValueError(
                        f"human_feedback.judged_episodes[{i}]: episode {episode} does not exist "
                        f"(episodes are 0 to {episodes - 1})"
                    )
        return policy

    @field_validator("resolution")
    @classmethod
    def _lattice(cls, resolution: float | None, info: ValidationInfo) -> float | None:
        """A plane's lattice must be laid (not too fine, each goal in a cell of its own, in reach)."""
        value = info.data.get("environment")
        if value is None:  # the environment was refused: its own error says why
            return resolution
        if isinstance(value, str) or value.get("kind", "grid") == "grid":
            if resolution is not None:
                raise ValueError("a grid has its own cells; a resolution is for a plane's lattice")
            return resolution
        try:  # cached: a simulated run's every chunk validates its study's config again
            lattice = cached_learning_environment({**value, "resolution": resolution})
        except InvalidEnvironment as exc:
            raise ValueError(exc.message if exc.field == "resolution" else str(exc)) from None
        # (at most MAX_LATTICE_CELLS cells x MAX_GOALS goals: within MAX_CELL_GOALS, as a grid's tables)
        # the stored config says the lattice it learns on, as it names its shaping
        return float(lattice.resolution)  # type: ignore[attr-defined]  # a plane's: a Lattice

    @model_validator(mode="after")
    def _unique_condition_names(self) -> LearningStudyConfig:
        names = [condition_name(c) for c in self.conditions]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise ValueError(f"conditions[{i}].name: duplicate condition name {name!r}")
        return self

    def size_problem(self) -> str | None:
        """Why the server would refuse to train this study (too big for one server), if it would."""
        runs = sum(c.runs for c in self.conditions)
        if runs > MAX_RUNS:
            return f"conditions: {runs} runs in all; a study trains at most {MAX_RUNS}"
        if runs * self.episodes > MAX_RUN_EPISODES:
            return (
                f"episodes: {runs} runs x {self.episodes} episodes = {runs * self.episodes}; "
                f"a study trains at most {MAX_RUN_EPISODES} episodes in all"
            )
        return None

    @model_validator(mode="after")
    def _potential_needs_a_state_observer(self) -> LearningStudyConfig:
        for i, condition in enumerate(self.conditions):
            # a learned condition's O-hat is its model's, a function of the cell; people's
            # per-step guesses are not
            per_step_people = condition.observer == ObserverName.HUMAN and self.condition_policy(condition).strategy != Strategy.LEARNED
            if self.condition_parameters(condition).shaping == Shaping.POTENTIAL and (
                condition.observer == ObserverName.Q_OBS_L or per_step_people
            ):
                why = (
                    "depends on the whole prefix"
                    if condition.observer == ObserverName.Q_OBS_L
                    else "comes from people step by step (the learned strategy's model is a function of the cell)"
                )
                field = f"conditions[{i}].shaping" if condition.shaping else "parameters.shaping"
                raise ValueError(
                    f"{field}: 'potential' needs an observer whose O-hat is a function "
                    f"of the cell; conditions[{i}] ({condition.observer})'s {why}"
                )
        return self

    @model_validator(mode="after")
    def _each_condition_names_its_form(self) -> LearningStudyConfig:
        # the stored config (and its echo) says which form every condition learns with
        for condition in self.conditions:
            if condition.shaping is None:
                condition.shaping = self.parameters.shaping
        return self

    @model_validator(mode="after")
    def _strategies_of_human_conditions(self) -> LearningStudyConfig:
        for i, condition in enumerate(self.conditions):
            if condition.observer != ObserverName.HUMAN and (condition.strategy or condition.guess_budget):
                field = "strategy" if condition.strategy else "guess_budget"
                raise ValueError(f"conditions[{i}].{field}: only human conditions take people's guesses")
            policy = self.condition_policy(condition)
            if condition.observer == ObserverName.HUMAN and condition.guess_budget and policy.strategy != Strategy.LEARNED:
                raise ValueError(
                    f"conditions[{i}].guess_budget: only the learned strategy uses a guess budget"
                )
            if condition.observer != ObserverName.HUMAN or policy.strategy != Strategy.LEARNED:
                continue
            if policy.guess_budget is None:
                raise ValueError(f"conditions[{i}].guess_budget: the learned strategy needs a guess budget")
            if policy.fallback_observer == ObserverName.Q_OBS_L:
                raise ValueError(
                    "human_feedback.fallback_observer: the learned strategy trains on per-cell O-hat "
                    "tables; Q-OBS-L's depends on the whole prefix (choose Q-OBS-P, Q-OBS-D or Q-L)"
                )
        return self

    def condition_policy(self, condition: ConditionConfig) -> HumanFeedbackPolicy:
        """How one condition's learners get people's feedback (its own strategy and budget, if set)."""
        changes = {
            name: getattr(condition, name)
            for name in ("strategy", "guess_budget")
            if getattr(condition, name)
        }
        return self.human_feedback.model_copy(update=changes) if changes else self.human_feedback

    def condition_parameters(self, condition: ConditionConfig) -> LearningParameters:
        """The learning parameters of one condition's learners (its own shaping, if it sets one)."""
        if condition.shaping is None or condition.shaping == self.parameters.shaping:
            return self.parameters
        return dataclasses.replace(self.parameters, shaping=condition.shaping)


class TrajectoryItem(Strict):
    label: str | None = Field(None, max_length=128)
    path: PathList = Field(
        min_length=2,
        max_length=MAX_PATH_CELLS,
        description="From the start: cells [row, col] on a grid; points [x, y] (constant speed) or "
        "[x, y, t] (its own times, t0 = 0 < t1 < ...) on a plane.",
    )


class FromLearningStudy(Strict):
    """Take the final greedy trajectories of a learning study's finished runs."""

    study: Slug
    best: int = Field(2, ge=0, le=MAX_RUNS, description="The most legible runs per condition.")
    worst: int = Field(2, ge=0, le=MAX_RUNS, description="The least legible runs per condition.")


class JudgementStudyConfig(StudyBase):
    model_config = ConfigDict(json_schema_extra=_kind_is_required)

    kind: Literal[StudyKind.JUDGEMENT] = StudyKind.JUDGEMENT
    trajectories: list[TrajectoryItem] = Field([], max_length=500)
    from_study: FromLearningStudy | None = None
    mode: Annotated[SnippetMode, Field(strict=False)] = Field(
        SnippetMode.PREFIX, description="prefix: show prefixes of chosen lengths; stop: play whole, stop when sure."
    )
    prefix_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(
        [0.25, 0.5, 0.75],
        min_length=1,
        max_length=20,
        description="Prefix lengths as fractions of each trajectory (prefix mode).",
    )

    shown_goals: list[Annotated[list[int], Field(min_length=2, max_length=MAX_GOALS)]] | None = Field(
        None,
        max_length=MAX_GOALS,
        description="A between-subjects factor: each participant sees one of these sets of goals (indices "
        "into the environment's goals, from 0), the sets given in turn as people join; each set holds the "
        "target and every practice and attention-check answer. Absent: everyone sees every goal.",
    )

    @field_validator("trajectories")
    @classmethod
    def _trajectories(cls, items: list[TrajectoryItem], info: ValidationInfo) -> list[TrajectoryItem]:
        env = _workspace_of(info)
        for i, item in enumerate(items if env is not None else []):
            check_path(env, item.path, field=f"trajectories[{i}]")  # type: ignore[arg-type]
        return items

    @model_validator(mode="after")
    def _some_trajectories(self) -> JudgementStudyConfig:
        if not self.trajectories and self.from_study is None:
            raise ValueError("trajectories: give trajectories, or from_study, or both")
        if self.shown_goals is not None:
            _check_shown_goals(self)
        return self


def _check_shown_goals(config: JudgementStudyConfig) -> None:
    """Each set of shown goals names goals of the environment, once each, and every goal a task
    can have as its right answer (the target, the practice and attention-check answers)."""
    env = config.workspace()  # a grid or a plane: both analyses fit each answer to the goals it saw
    needed = {env.target, *(i.goal for i in config.practice)}
    if config.attention_checks:
        needed |= {i.goal for i in config.attention_checks.items}
    seen: set[tuple[int, ...]] = set()
    for i, goals in enumerate(config.shown_goals or []):
        bad = [g for g in goals if not 0 <= g < env.n_goals]
        if bad:
            raise ValueError(f"shown_goals[{i}]: no goal {bad[0]} in the environment (goals 0..{env.n_goals - 1})")
        if len(set(goals)) != len(goals):
            raise ValueError(f"shown_goals[{i}]: a goal is named twice")
        missing = sorted(needed - set(goals))
        if missing:
            raise ValueError(
                f"shown_goals[{i}]: must show goal {missing[0]} (the target, or a practice or attention-check answer)"
            )
        if tuple(sorted(goals)) in seen:
            raise ValueError(f"shown_goals[{i}]: the same set as an earlier one")
        seen.add(tuple(sorted(goals)))


StudyConfig = Annotated[LearningStudyConfig | JudgementStudyConfig, Field(discriminator="kind")]

_config_adapter: TypeAdapter[LearningStudyConfig | JudgementStudyConfig] = TypeAdapter(StudyConfig)


_configs: dict[tuple[Any, ...], LearningStudyConfig | JudgementStudyConfig] = {}


def parse_study_config(raw: Any) -> LearningStudyConfig | JudgementStudyConfig:
    """A study config validated from its JSON form (raises pydantic's ``ValidationError``)."""
    return _config_adapter.validate_python(raw)


def study_config(study: Study) -> LearningStudyConfig | JudgementStudyConfig:
    """The validated config of a study (the config column is deferred: read on a miss only)."""
    return cached_config(study_id=study.id, slug=study.slug, created_at=study.created_at, load=lambda: study.config)


def cached_config(
    *, study_id: int, slug: str, created_at: datetime, load: Callable[[], dict[str, Any]]
) -> LearningStudyConfig | JudgementStudyConfig:
    """A study's validated config, from ``load()`` on a miss.

    Configs never change once a study exists, so each is parsed once per process. The key
    has the study's slug and creation time too: a process may open several databases
    (tests), whose studies share ids.
    """
    key = (study_id, slug, created_at if created_at.tzinfo else created_at.replace(tzinfo=UTC))
    config = _configs.get(key)
    if config is None:
        if len(_configs) > 1024:
            _configs.clear()
        config = _configs[key] = parse_study_config(load())
    return config


def _with_default_form(condition: Any) -> Any:
    """A condition (as given) with its observer's default form if it names none (an unknown
    observer is left to the condition's own validation)."""
    if isinstance(condition, ConditionConfig):
        if condition.shaping is not None:
            return condition
        return condition.model_copy(update={"shaping": default_shaping(condition.observer)})
    if not isinstance(condition, dict) or condition.get("shaping") is not None:
        return condition
    try:
        shaping = default_shaping(str(condition.get("observer")))
    except ValueError:
        return condition
    return {**condition, "shaping": shaping.value}


def condition_name(condition: ConditionConfig) -> str:
    """A condition's name: the one given, else its observer's."""
    return condition.name or condition.observer
