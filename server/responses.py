"""What the API answers, as pydantic models: the OpenAPI document at /openapi.json
declares every answer and every refusal a route can give (checked by schemathesis)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from server.schemas import Question


class Answer(BaseModel):
    # A field a route adds before its model does is passed on, never silently dropped.
    model_config = ConfigDict(extra="allow")


class FieldError(Answer):
    field: str
    message: str


class ErrorBody(Answer):
    """Every refusal: a machine-readable ``error`` and a message naming the problem."""

    error: str
    message: str
    errors: list[FieldError] | None = Field(None, description="422: every invalid field.")


_ERROR_TEXT = {
    400: "Malformed request",
    401: "No valid token",
    403: "Not yours",
    404: "Not found",
    409: "Conflicts with the current state",
    410: "Gone (the task's lease ran out)",
    413: "Body too large for this route",
    422: "Invalid request",
    503: "Busy: retry shortly (Retry-After)",
}


def errors(*codes: int, json_route: bool = True) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for these refusals (413 and 503 can answer any request).

    Routes that answer a file (``json_route=False``) name the JSON media type of their
    refusals explicitly: FastAPI would document them in the file's media type.
    """
    if json_route:
        return {
            code: {"model": ErrorBody, "description": _ERROR_TEXT[code]}
            for code in sorted({*codes, 413, 422, 503})
        }
    content = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    return {
        code: {"description": _ERROR_TEXT[code], "content": content} for code in sorted({*codes, 413, 422, 503})
    }


class Health(Answer):
    status: Literal["ok"]


class PublicStudy(Answer):
    slug: str
    kind: str
    title: str
    status: str
    consent_text: str
    instructions_text: str
    tasks_per_participant: int
    practice: int
    ask_confidence: bool
    mode: str
    no_consent_url: str | None = None
    animation_step_ms: int = 250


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


class ShownGoal(Answer):
    index: int = Field(description="What to send back as ``goal``.")
    cell: list[int]
    colour: str


class Task(Answer):
    id: str
    kind: str = Field(description="``practice`` (answer shown after), else the study's kind.")
    mode: Literal["prefix", "stop"]
    grid: Grid
    goals: list[ShownGoal]
    cells: list[list[int]]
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
    completion_code: str
    receipt: str
    redirect_url: str | None
    progress: Progress


class WithdrawnState(Answer):
    status: Literal["withdrawn"]


NextTask = Annotated[
    TaskState | WaitState | QuestionnaireState | DoneState | WithdrawnState, Field(discriminator="status")
]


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


class Created(Answer):
    slug: str
    kind: str
    status: str
    completion_code: str


class StudySummary(Answer):
    slug: str
    kind: str
    title: str | None
    status: str
    pilot: bool
    participants: int
    declined: int = 0
    created_at: str


class StudyStatus(Answer):
    slug: str
    status: str


ZIP = {"application/zip": {"schema": {"type": "string", "format": "binary"}}}
CSV = {"text/csv": {"schema": {"type": "string"}}}
