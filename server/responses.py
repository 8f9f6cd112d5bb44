"""What the API answers, as pydantic models: the OpenAPI document at /openapi.json
declares every answer and every refusal a route can give (checked by schemathesis)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field

from server.schemas import Question


class FieldError(BaseModel):
    field: str
    message: str


class ErrorBody(BaseModel):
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


class Health(BaseModel):
    status: Literal["ok"]


class PublicStudy(BaseModel):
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


class Joined(BaseModel):
    status: Literal["joined"]
    participant_id: str
    token: str
    resumed: bool


class Declined(BaseModel):
    status: Literal["declined"]


JoinAnswer = Annotated[Joined | Declined, Field(discriminator="status")]


class Progress(BaseModel):
    done: int
    total: int
    practice_done: int
    practice_total: int


class Grid(BaseModel):
    rows: int
    cols: int
    walls: list[list[int]]
    start: list[int]


class ShownGoal(BaseModel):
    index: int = Field(description="What to send back as ``goal``.")
    cell: list[int]
    colour: str


class Task(BaseModel):
    id: str
    kind: str = Field(description="``practice`` (answer shown after), else the study's kind.")
    mode: Literal["prefix", "stop"]
    grid: Grid
    goals: list[ShownGoal]
    cells: list[list[int]]
    ask_confidence: bool
    expires_at: str


class TaskState(BaseModel):
    status: Literal["task"]
    task: Task
    progress: Progress


class WaitState(BaseModel):
    status: Literal["wait"]
    retry_after: float
    reason: str


class QuestionnaireState(BaseModel):
    status: Literal["questionnaire"]
    questions: list[Question]
    progress: Progress


class DoneState(BaseModel):
    status: Literal["done"]
    completion_code: str
    receipt: str
    redirect_url: str | None
    progress: Progress


class WithdrawnState(BaseModel):
    status: Literal["withdrawn"]


NextTask = Annotated[
    TaskState | WaitState | QuestionnaireState | DoneState | WithdrawnState, Field(discriminator="status")
]


class Ack(BaseModel):
    status: Literal["stored"]
    response_id: str
    duplicate: bool
    correct: bool | None = Field(None, description="Practice only.")
    answer: int | None = Field(None, description="Practice only: the right goal's index on this screen.")


class Stored(BaseModel):
    status: Literal["stored"]


class Withdrawn(BaseModel):
    status: Literal["withdrawn"]
    deleted_responses: int


class Created(BaseModel):
    slug: str
    kind: str
    status: str
    completion_code: str


class StudySummary(BaseModel):
    slug: str
    kind: str
    title: str | None
    status: str
    pilot: bool
    participants: int
    created_at: str


class StudyStatus(BaseModel):
    slug: str
    status: str


ZIP = {"application/zip": {"schema": {"type": "string", "format": "binary"}}}
CSV = {"text/csv": {"schema": {"type": "string"}}}
