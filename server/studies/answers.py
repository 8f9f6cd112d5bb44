"""The answers of the experimenter's study routes: a created study, the list, pause and resume,
the dashboard's live progress, the stored configuration."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from server.api import Answer
from server.enums import SnippetKind, StudyKind, StudyState


class Created(Answer):
    slug: str
    kind: StudyKind
    status: StudyState
    completion_code: str
    warnings: list[str] = Field([], description="What the study will do that the config may not mean.")


class StudySummary(Answer):
    slug: str
    kind: StudyKind
    title: str | None
    status: StudyState
    pilot: bool
    participants: int = Field(description="Everyone who joined, pilots included.")
    pilots: int = Field(0, description="Of those joined, the pilot participants (preview links, bots).")
    declined: int = 0
    screened_out: int = Field(
        0, description="Participants, pilots aside, excluded by the attention checks (as payments.csv counts them)."
    )
    created_at: str


class StudyStatus(Answer):
    slug: str
    status: StudyState


class RecentAnswer(Answer):
    at: str
    participant: str
    pilot: bool = Field(False, description="A pilot participant's (preview link, bot): left out of the export.")
    kind: SnippetKind
    correct: bool | None
    prefix_steps: int | None


class StudyProgress(Answer):
    """The dashboard's live view; ``runs`` and ``conditions`` only for studies that train runs."""

    slug: str
    kind: StudyKind
    status: StudyState
    pilot: bool
    completion_code: str
    participants: dict[str, int] = Field(description="Participants by status (active, completed, ...).")
    joined: int
    pilots: int = Field(0, description="Of those joined, pilot participants (preview links, bots): left out of the export.")
    refusals: int = Field(description="Consent refusals.")
    snippets: dict[str, int] = Field(description="Snippets by status.")
    responses: int
    answers_per_minute: float = Field(description="Over the last five minutes.")
    recent_answers: list[RecentAnswer]
    runs: list[dict[str, Any]] | None = None
    conditions: list[dict[str, Any]] | None = None
    links: dict[str, str] | None = Field(None, description="participant: the study's link; prolific: with Prolific's URL parameters.")


class StoredStudyConfig(Answer):
    """The study's configuration as stored: the validated config with every default filled in."""

    slug: str
    kind: StudyKind
