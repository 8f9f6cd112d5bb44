"""The study database (SQLAlchemy 2, typed columns, named constraints).

Identities (recruitment-platform ids) live in their own table, referenced
from nothing but a participant row; everything else refers to participants
by a random ``public_id``. No IP address or user agent is stored anywhere.
"""

from __future__ import annotations

from datetime import UTC, date, datetime
from enum import StrEnum
from typing import Any, ClassVar, TypeVar

from sqlalchemy import (
    JSON,
    DateTime,
    Dialect,
    ForeignKey,
    Index,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from legibility.observers import ObserverName
from server.driver import sql_literal
from server.enums import (
    AssignmentStatus,
    ParticipantStatus,
    RunStatus,
    SnippetKind,
    SnippetMode,
    SnippetStatus,
    StudyKind,
    StudyState,
)

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_N_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


E = TypeVar("E", bound=StrEnum)


class Named(TypeDecorator[E]):
    """A ``StrEnum`` in a VARCHAR column: its value is stored (the schema is the migrations'
    plain strings, no database enum type), a member comes back, and a value outside the
    enum is refused before it reaches the database."""

    impl = String
    cache_ok = True

    def __init__(self, enum: type[E], length: int) -> None:
        super().__init__(length)
        self.enum = enum
        # dict lookups per row: ``enum(value)`` and ``member.value`` cost microseconds each on
        # Python 3.11; a member finds its entry too (a StrEnum hashes and compares as its value)
        self._members: dict[str, E] = {member.value: member for member in enum}
        self._values: dict[str, str] = {member.value: str(member.value) for member in enum}

    def _refuse(self, value: object) -> ValueError:
        return ValueError(f"{value!r} is not a valid {self.enum.__name__}")

    def process_bind_param(self, value: E | str | None, dialect: Dialect) -> str | None:
        if value is None:
            return None
        try:
            return self._values[value]  # the plain string, not the member
        except KeyError:
            raise self._refuse(value) from None

    def process_result_value(self, value: str | None, dialect: Dialect) -> E | None:
        if value is None:
            return None
        try:
            return self._members[value]
        except KeyError:
            raise self._refuse(value) from None


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dict[str, Any]: JSON,
        list[Any]: JSON,
        datetime: DateTime(timezone=True),
    }


def index_where_set(name: str, column: str) -> Index:
    """An index of a foreign key's column on the rows where it is set (NULL rows are not in it):
    a delete of the parent, or a lookup by it, finds the rows without reading the whole table,
    and the rows that leave it NULL (most of those the participant loop writes) add nothing."""
    where = text(f"{column} IS NOT NULL")
    return Index(name, column, sqlite_where=where, postgresql_where=where)


#: The open snippets that have a deadline: the background worker's look for the overdue ones
#: (``server.runs.worker.expire_deadlines``) names it as it is, to be answered from its index.
OPEN_WITH_A_DEADLINE = text(f"status = {sql_literal(SnippetStatus.OPEN)} AND deadline_at IS NOT NULL")


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(primary_key=True)
    slug: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[StudyKind] = mapped_column(Named(StudyKind, 16))
    config: Mapped[dict[str, Any]] = mapped_column(deferred=True)  # parsed once per process: see study_config
    status: Mapped[StudyState] = mapped_column(Named(StudyState, 16), default=StudyState.ACTIVE)
    pilot: Mapped[bool] = mapped_column(default=False)
    exclusive_group: Mapped[str | None] = mapped_column(String(64), index=True)
    completion_code: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    conditions: Mapped[list[Condition]] = relationship(back_populates="study", order_by="Condition.id")


class Condition(Base):
    __tablename__ = "conditions"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(64))
    observer: Mapped[ObserverName] = mapped_column(Named(ObserverName, 16))
    runs: Mapped[int]

    study: Mapped[Study] = relationship(back_populates="conditions")
    __table_args__ = (UniqueConstraint("study_id", "name"),)


class Run(Base):
    """One learner: its complete serialised state, advanced one transaction at a time."""

    __tablename__ = "runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    # no index of its own: the unique (condition_id, index) starts with it
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"))
    index: Mapped[int]
    """The run number within the study: its random stream (seed, run)."""
    seed: Mapped[int]
    status: Mapped[RunStatus] = mapped_column(Named(RunStatus, 16), index=True)
    state: Mapped[str] = mapped_column(Text)
    """``StepLearner.to_json()``."""
    episode: Mapped[int] = mapped_column(default=0)
    step: Mapped[int] = mapped_column(default=0)
    steps_trained: Mapped[int] = mapped_column(default=0)
    waiting_snippet_id: Mapped[int | None]
    """The snippet this run waits for (no foreign key: snippets refer to runs already)."""
    final_legibility: Mapped[float | None]
    final_reached: Mapped[bool | None]
    final_trajectory: Mapped[list[Any] | None]
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id", ondelete="SET NULL"))
    """Learned strategy: the model version this run was last trained on, from its initial Q-table
    (its Q-updates are not stored one by one: the version and (seed, run) determine them all)."""
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (
        UniqueConstraint("condition_id", "index"),
        index_where_set("ix_runs_model_version_id", "model_version_id"),
    )


class Episode(Base):
    """A finished training episode and the greedy rollout after it."""

    __tablename__ = "episodes"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    episode: Mapped[int]
    trajectory: Mapped[list[Any]]
    length: Mapped[int]
    terminated: Mapped[bool]
    greedy_trajectory: Mapped[list[Any]]
    greedy_reached: Mapped[bool]
    greedy_legibility: Mapped[float | None]
    finished_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (UniqueConstraint("run_id", "episode"),)


class Snippet(Base):
    """Something participants judge: a prefix of a learner's episode, a fixed
    trajectory (judgement studies), an attention check or a practice item."""

    __tablename__ = "snippets"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[SnippetKind] = mapped_column(Named(SnippetKind, 16))
    mode: Mapped[SnippetMode] = mapped_column(Named(SnippetMode, 8), default=SnippetMode.PREFIX)
    label: Mapped[str | None] = mapped_column(String(128))
    position: Mapped[int] = mapped_column(default=0)
    """Order of practice and attention items; the trajectory index in judgement studies."""
    episode: Mapped[int | None]
    step: Mapped[int | None]
    cells: Mapped[list[Any]]
    trajectory: Mapped[list[Any] | None]
    """Judgement snippets: the whole trajectory this is a prefix of."""
    fraction: Mapped[float | None]
    """Judgement snippets: the fraction of the trajectory shown (prefix mode; 1 in stop mode)."""
    prefix_key: Mapped[str] = mapped_column(String(64), index=True)
    query_cell: Mapped[int | None]
    """A learned query: the (local index of the) cell its prefix ends on, the cell it asks
    about; nobody is asked twice about one cell of a condition."""
    target_goal: Mapped[int]
    """Index in the environment's goals of the right answer (never sent to participants)."""
    guesses_needed: Mapped[int] = mapped_column(default=1)
    guesses: Mapped[int] = mapped_column(default=0)
    target_guesses: Mapped[int] = mapped_column(default=0)
    status: Mapped[SnippetStatus] = mapped_column(Named(SnippetStatus, 16), default=SnippetStatus.OPEN)
    withdrawn_guesses: Mapped[int] = mapped_column(default=0, server_default="0")
    """Guesses behind ``o_hat`` whose participant withdrew: such a prefix is never reused."""
    o_hat: Mapped[float | None]
    condition_id: Mapped[int | None] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"))
    """Learned strategy: the condition whose model this query informs (``run_id`` is then NULL)."""
    query_score: Mapped[float | None]
    """Learned strategy: uncertainty x importance when the query was chosen."""
    chosen_by_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", ondelete="SET NULL")
    )
    """Learned strategy: the model version whose uncertainty chose it (NULL: the first round)."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    deadline_at: Mapped[datetime | None]
    resolved_at: Mapped[datetime | None]

    __table_args__ = (
        Index("ix_snippets_open", "study_id", "kind", "status", "created_at"),
        index_where_set("ix_snippets_condition_id", "condition_id"),
        index_where_set("ix_snippets_chosen_by_version_id", "chosen_by_version_id"),
        Index("ix_snippets_deadline", "deadline_at", sqlite_where=OPEN_WITH_A_DEADLINE, postgresql_where=OPEN_WITH_A_DEADLINE),
    )


class Participant(Base):
    __tablename__ = "participants"

    id: Mapped[int] = mapped_column(primary_key=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    status: Mapped[ParticipantStatus] = mapped_column(
        Named(ParticipantStatus, 16), default=ParticipantStatus.ACTIVE
    )
    pilot: Mapped[bool] = mapped_column(default=False)
    goal_order: Mapped[list[Any]]
    """Displayed goal i is the environment's goal ``goal_order[i]``."""
    goal_set: Mapped[str] = mapped_column(String(64))
    """The goals shown, sorted, as text ("0,2"; ``goal_set_key``): a judgement study with
    ``shown_goals`` balances each trajectory's prefixes among the participants of one set."""
    palette: Mapped[list[Any]]
    receipt: Mapped[str] = mapped_column(String(32), unique=True)
    consented_at: Mapped[datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[datetime | None]
    practice_done: Mapped[int] = mapped_column(default=0)
    tasks_done: Mapped[int] = mapped_column(default=0)
    attention_done: Mapped[int] = mapped_column(default=0)
    attention_failed: Mapped[int] = mapped_column(default=0)
    questionnaire_done: Mapped[bool] = mapped_column(default=False)

    # Every request of a participant needs their study: load it in the same query.
    study: Mapped[Study] = relationship(lazy="joined", innerjoin=True)


class ParticipantToken(Base):
    """A bearer token of a participation (only its hash). Every join and resume adds
    one, and none is revoked by a later one: each device keeps its own. A withdrawal
    revokes them all (the hash is kept, so that a request with one is told why it is refused)."""

    __tablename__ = "participant_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), index=True
    )
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]
    """When the participation was withdrawn: every request with the token is refused (410)."""


class Identity(Base):
    """Recruitment-platform ids of a participant; only the payments export reads them."""

    __tablename__ = "identities"

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participants.id", ondelete="CASCADE"), unique=True
    )
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    exclusive_group: Mapped[str | None] = mapped_column(String(64))
    external_id: Mapped[str] = mapped_column(String(128))
    """PROLIFIC_PID, or the platform's participant id."""
    external_study: Mapped[str | None] = mapped_column(String(128))
    external_session: Mapped[str | None] = mapped_column(String(128))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (
        UniqueConstraint("study_id", "external_id"),
        Index("ix_identities_group_external", "exclusive_group", "external_id"),
    )


class RefusalCount(Base):
    """Declined consents of a study on one day (UTC): their number, nothing else (no row per
    refusal: anonymous refusals cost a counter, not a table that grows)."""

    __tablename__ = "refusal_counts"

    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    day: Mapped[date]
    refusals: Mapped[int] = mapped_column(default=0)

    __table_args__ = (UniqueConstraint("study_id", "day"),)


class Assignment(Base):
    """A snippet handed to one participant: a lease until ``expires_at``."""

    __tablename__ = "assignments"

    id: Mapped[int] = mapped_column(primary_key=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True)
    snippet_id: Mapped[int] = mapped_column(ForeignKey("snippets.id", ondelete="CASCADE"))
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    """Found by ``ix_assignments_participant_status`` (its first column)."""
    status: Mapped[AssignmentStatus] = mapped_column(Named(AssignmentStatus, 16), default=AssignmentStatus.LEASED)
    issued_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]

    snippet: Mapped[Snippet] = relationship(lazy="joined", innerjoin=True)

    __table_args__ = (
        UniqueConstraint("snippet_id", "participant_id"),
        # a snippet's running leases are counted from the index alone (the next task's choice)
        Index("ix_assignments_snippet_lease", "snippet_id", "status", "expires_at"),
        Index("ix_assignments_participant_status", "participant_id", "status"),
    )


class Response(Base):
    __tablename__ = "responses"

    id: Mapped[int] = mapped_column(primary_key=True)
    response_id: Mapped[str] = mapped_column(String(64))
    """Made by the client, unique per participant; resending it is harmless."""
    # no index of its own: the unique (participant_id, response_id) starts with it
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"))
    snippet_id: Mapped[int] = mapped_column(ForeignKey("snippets.id", ondelete="CASCADE"), index=True)
    assignment_id: Mapped[int] = mapped_column(ForeignKey("assignments.id", ondelete="CASCADE"), unique=True)
    kind: Mapped[SnippetKind] = mapped_column(Named(SnippetKind, 16))
    goal: Mapped[int]
    """Index in the environment's goals of the chosen goal."""
    shown_index: Mapped[int]
    """Position of the chosen goal on the participant's screen."""
    correct: Mapped[bool]
    counted: Mapped[bool]
    """Whether the guess reached a learner (false for excluded participants, practice, attention)."""
    confidence: Mapped[int | None]
    response_time_ms: Mapped[float | None]
    stop_step: Mapped[int | None]
    stop_time_ms: Mapped[float | None]
    fraction_shown: Mapped[float | None]
    """Judgement answers: the fraction of the trajectory seen (prefix mode: the snippet's; stop
    mode: where the participant stopped it)."""
    client_shown_at: Mapped[str | None] = mapped_column(String(40))
    client_answered_at: Mapped[str | None] = mapped_column(String(40))
    focus_lost: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    # one participant's ids: another's random id that happens to be the same is no conflict
    __table_args__ = (UniqueConstraint("participant_id", "response_id"),)


class Feedback(Base):
    """The O-hat applied at one step of one run, and where it came from."""

    __tablename__ = "feedback"

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    seq: Mapped[int]
    """0-based index of the update in the run (replay order)."""
    episode: Mapped[int]
    step: Mapped[int]
    """K of the judged prefix (1-based step within the episode)."""
    o_hat: Mapped[float]
    source: Mapped[str] = mapped_column(String(32))
    """``participant`` or ``model:<observer>``."""
    snippet_id: Mapped[int | None] = mapped_column(ForeignKey("snippets.id", ondelete="SET NULL"))
    guesses: Mapped[int] = mapped_column(default=0)
    withdrawn_guesses: Mapped[int] = mapped_column(default=0)
    """Guesses behind this update whose participant later withdrew."""

    # a withdrawal flags the rows of a snippet's guesses; a deleted snippet's are set NULL
    __table_args__ = (UniqueConstraint("run_id", "seq"), index_where_set("ix_feedback_snippet_id", "snippet_id"))


class QuestionnaireAnswer(Base):
    __tablename__ = "questionnaire_answers"

    id: Mapped[int] = mapped_column(primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    question_id: Mapped[str] = mapped_column(String(64))
    answer: Mapped[str] = mapped_column(Text)

    __table_args__ = (UniqueConstraint("participant_id", "question_id"),)


class ModelVersion(Base):
    """A model of a learned condition's participants, fitted to their guesses so far.

    ``guesses`` holds exactly what it was fitted to, so a replay refits it and
    retrains every run of the condition bit for bit.
    """

    __tablename__ = "model_versions"

    id: Mapped[int] = mapped_column(primary_key=True)
    condition_id: Mapped[int] = mapped_column(ForeignKey("conditions.id", ondelete="CASCADE"), index=True)
    version: Mapped[int]
    """0: the fallback observer (no guesses yet); then 1, 2, ... one per refit."""
    family: Mapped[str] = mapped_column(String(16))
    """``boltzmann`` | ``logit`` | ``fallback:<observer>``."""
    parameters: Mapped[dict[str, Any]]
    intervals: Mapped[dict[str, Any]]
    held_out: Mapped[dict[str, Any]]
    """Mean held-out log-likelihood per guess of every family (the selection)."""
    log_likelihood: Mapped[float | None]
    n_guesses: Mapped[int]
    guesses: Mapped[list[Any]]
    """[[cell index, goal index], ...] in the order they were used."""
    response_ids: Mapped[list[Any]]
    """The responses those guesses are (to flag the version if a participant withdraws)."""
    withdrawn_guesses: Mapped[int] = mapped_column(default=0)
    """Guesses it was fitted to whose participant later withdrew."""
    target_table: Mapped[list[Any]]
    """O-hat per cell (the model's P(g* | prefix at the cell)): what the runs were trained on."""
    candidates: Mapped[list[Any] | None]
    """[[score, [cell index, ...]], ...]: every prefix worth asking under this version, best
    first; a participant with nothing left to answer is asked the best one they have not seen.
    None for versions stored before this column existed."""
    success_rate: Mapped[float | None]
    mean_legibility: Mapped[float | None]
    """Mean lambda (the method's goal inference) over the runs trained on it that reach the target."""
    mean_model_legibility: Mapped[float | None]
    """The same, read by this model (how legible to the people it describes)."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (UniqueConstraint("condition_id", "version"),)
