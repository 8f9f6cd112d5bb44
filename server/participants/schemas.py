"""Participants: what a participant sends (join, answer, questionnaire) and what the API answers
them, as pydantic models (the OpenAPI document declares every answer; checked by schemathesis)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field

from server.api import Answer, Checked, Strict
from server.enums import SnippetKind, SnippetMode, StudyKind, StudyState
from server.limits import CONFIDENCE_MAX, CONFIDENCE_MIN, MAX_EPISODE_STEPS
from server.studies.configs_schema import Question

# ------------------------------------------------------------------ requests
ExternalId = Annotated[str, Field(min_length=1, max_length=128)]
#: A day: longer times are a broken clock, not a slow participant.
MAX_MILLISECONDS = 86_400_000.0


class JoinRequest(Checked):
    # Other URL parameters a platform adds are ignored (and stored nowhere).
    model_config = ConfigDict(extra="ignore", strict=True, allow_inf_nan=False)

    consent: bool = Field(description="False records a refusal and nothing else.")
    PROLIFIC_PID: ExternalId | None = None
    STUDY_ID: ExternalId | None = None
    SESSION_ID: ExternalId | None = Field(
        None, description="Resuming a participation needs the first join's SESSION_ID or a token of it."
    )
    preview: str | None = Field(
        None,
        max_length=100,
        description="A preview link's token (POST /admin/studies/{slug}/preview): the participant is a "
        "pilot, and a draft takes them.",
    )


class ResponseRequest(Strict):
    response_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    task_id: str = Field(min_length=1, max_length=64)
    goal: int = Field(ge=0, le=1_000, description="Position of the chosen goal in the task's goal list.")
    confidence: int | None = Field(None, ge=CONFIDENCE_MIN, le=CONFIDENCE_MAX)
    response_time_ms: float | None = Field(None, ge=0, le=MAX_MILLISECONDS)
    stop_step: int | None = Field(None, ge=0, le=MAX_EPISODE_STEPS)
    stop_time_ms: float | None = Field(None, ge=0, le=MAX_MILLISECONDS)
    fraction_shown: float | None = Field(
        None, ge=0, le=1, description="Stop mode: the fraction of the trajectory's duration played when stopped."
    )
    client_shown_at: str | None = Field(None, max_length=40)
    client_answered_at: str | None = Field(None, max_length=40)
    focus_lost: bool = False


class QuestionnaireRequest(Strict):
    answers: dict[Annotated[str, Field(max_length=64)], Annotated[str, Field(max_length=5_000)]] = Field(
        max_length=100
    )


# ------------------------------------------------------------------ answers
class PublicStudy(Answer):
    slug: str
    kind: StudyKind
    title: str
    status: StudyState
    consent_text: str
    instructions_text: str
    tasks_per_participant: int
    practice: int
    ask_confidence: bool
    mode: SnippetMode
    no_consent_url: str | None = None
    animation_step_ms: int = 250
    animation_speed: float = Field(2.0, description="Planes: the agent's speed, in the plane's units per second.")
    external_id_required: bool = Field(
        False, description="Joins must carry a PROLIFIC_PID: the study takes part through its recruitment platform."
    )


class Joined(Answer):
    status: Literal["joined"]
    participant_id: str
    token: str
    resumed: bool


class Declined(Answer):
    status: Literal["declined"]


JoinAnswer = Annotated[Joined | Declined, Field(discriminator="status")]


class Progress(Answer):
    done: int
    total: int
    practice_done: int
    practice_total: int
    screens_done: int = Field(description="Every screen answered: practice, checks and tasks.")
    screens_total: int


class Grid(Answer):
    rows: int
    cols: int
    walls: list[list[int]]
    start: list[int]


class Plane(Answer):
    kind: Literal["plane"]
    name: str
    width: float
    height: float
    start: list[float]
    obstacles: list[list[list[float]]] = Field(description="Polygons [[x, y], ...] (x to the right, y up).")
    goal_radius: float = Field(description="The radius of a goal's disc, as the page draws it.")


class GridShown(Grid):
    kind: Literal["grid"]


#: A place in the workspace: a cell [row, col] on a grid, a point [x, y] (or [x, y, t]) on a plane.
Place = list[int] | list[float]


class ShownGoal(Answer):
    index: int = Field(description="What to send back as ``goal``.")
    cell: Place = Field(description="Where the goal is: [row, col] on a grid, [x, y] on a plane.")
    colour: str


class Task(Answer):
    id: str
    kind: SnippetKind = Field(description="``practice`` (answer shown after), else the study's kind.")
    mode: SnippetMode
    grid: Grid | None = Field(None, description="A grid task's grid (``workspace`` without its kind).")
    workspace: Annotated[GridShown | Plane, Field(discriminator="kind")] = Field(
        description="What the page draws: a grid, or a plane with its obstacles."
    )
    goals: list[ShownGoal]
    cells: list[Place] = Field(
        description="The path shown from the start: cells on a grid; points [x, y], or timed [x, y, t] "
        "(seconds), on a plane, played at the study's animation_speed."
    )
    ask_confidence: bool
    expires_at: str


class TaskState(Answer):
    status: Literal["task"]
    task: Task
    progress: Progress


class WaitState(Answer):
    status: Literal["wait"]
    retry_after: float
    reason: str


class QuestionnaireState(Answer):
    status: Literal["questionnaire"]
    questions: list[Question]
    progress: Progress


class DoneState(Answer):
    status: Literal["done"]
    outcome: Literal["completed", "screened_out"] = Field(
        "completed", description="screened_out: excluded by the attention checks (the screen-out code and URL)."
    )
    completion_code: str
    receipt: str
    redirect_url: str | None
    progress: Progress


# a withdrawn participation gets no state: every request of theirs is answered 410 withdrawn
NextTask = Annotated[TaskState | WaitState | QuestionnaireState | DoneState, Field(discriminator="status")]


class Ack(Answer):
    status: Literal["stored"]
    response_id: str
    duplicate: bool
    correct: bool | None = Field(None, description="Practice only.")
    answer: int | None = Field(None, description="Practice only: the right goal's index on this screen.")


class Stored(Answer):
    status: Literal["stored"]


class Withdrawn(Answer):
    status: Literal["withdrawn"]
    deleted_responses: int
