"""What participants do: join, get the next task, answer it, fill in the
questionnaire, withdraw. Plain functions on a session; the routers are thin.

Goals are shown in an order (and with colours) shuffled per participant, and
a participant names a goal by its position on their screen: nothing they are
sent tells which goal is the target.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import lru_cache
from typing import Any, NamedTuple

from sqlalchemy import and_, bindparam, exists, func, or_, select, update
from sqlalchemy.orm import Session

from legibility.colours import GOAL_COLOURS
from legibility.environment import Environment
from server.db import advisory_lock, table_of
from server.driver import Driver, Sql, placeholders, sql_literal
from server.enums import (
    AssignmentStatus,
    ParticipantStatus,
    SnippetKind,
    SnippetMode,
    SnippetStatus,
    StudyKind,
    StudyState,
)
from server.errors import ApiError
from server.limits import DEFAULT_JOIN_HOLD_SECONDS, JUDGEMENT_LEASE_SECONDS, PAUSED_RETRY_SECONDS
from server.limits import NOT_READY_RETRY_SECONDS as WAIT_SECONDS
from server.models import (
    Assignment,
    Feedback,
    Identity,
    Participant,
    ParticipantToken,
    QuestionnaireAnswer,
    Response,
    Snippet,
    Study,
)
from server.participants.schemas import JoinRequest, QuestionnaireRequest, ResponseRequest
from server.runs.learned import flag_withdrawn_guesses, offer_query
from server.runs.service import SnippetTally, advance_after, resolution
from server.studies.configs import study_of
from server.studies.schemas import JudgementStudyConfig, LearningStudyConfig, StudyBase, study_config
from server.studies.service import get_study

#: Colour-blind-safe palette (Okabe-Ito), shuffled per participant.
PALETTE = list(GOAL_COLOURS)
_rng = secrets.SystemRandom()
#: What every request of a withdrawn participation is answered (410), whichever token it carries.
WITHDRAWN_MESSAGE = "you withdrew from this study; nothing more is recorded"


def refuse_withdrawn() -> ApiError:
    return ApiError(410, "withdrawn", WITHDRAWN_MESSAGE)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _aware(moment: datetime) -> datetime:
    # SQLite returns naive datetimes; every stored time is UTC.
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


# The participant loop's statements (server.driver: by hand, on the driver connection).
_JUDGEMENT = sql_literal(SnippetKind.JUDGEMENT)
_ACTIVE = sql_literal(ParticipantStatus.ACTIVE)
_LEASED = f"a.status = {sql_literal(AssignmentStatus.LEASED)} AND a.expires_at > :now"
_ACTIVE_LEASES = f"(SELECT count(*) FROM assignments a WHERE a.snippet_id = s.id AND {_LEASED})"
_BY_TOKEN = Sql("""
    SELECT p.id, p.study_id, p.status, p.goal_order, p.palette, p.receipt, p.practice_done, p.tasks_done,
        p.attention_done, p.questionnaire_done, s.status, s.completion_code, s.slug, s.created_at, t.revoked_at
    FROM participant_tokens t JOIN participants p ON p.id = t.participant_id JOIN studies s ON s.id = p.study_id
    WHERE t.token_hash = :token_hash""")  # fmt: skip
_CURRENT_LEASE = Sql(f"""
    SELECT a.public_id, a.expires_at, s.kind, s.mode, s.cells FROM assignments a JOIN snippets s ON s.id = a.snippet_id
    WHERE a.participant_id = :participant_id AND {_LEASED} ORDER BY a.id LIMIT 1""")  # fmt: skip
#: The oldest open learning snippet that still needs guesses beyond its running leases, which
#: this participant was never given, nor (a learned query) another query of its condition
#: about the same cell (a later model version may ask about a cell again, of others). The
#: lease count comes first: SQLite checks the terms as written, and under load the oldest
#: open snippets are the ones leased to others (counted from ix_assignments_snippet_lease).
_OPEN_FOR = f"""
    SELECT s.id, s.kind, s.mode, s.cells FROM snippets s
    WHERE s.study_id = :study_id AND s.kind = {sql_literal(SnippetKind.LEARNING)}
        AND s.status = {sql_literal(SnippetStatus.OPEN)}
        AND s.guesses + {_ACTIVE_LEASES} < s.guesses_needed
        AND NOT EXISTS (SELECT 1 FROM assignments a WHERE a.snippet_id = s.id AND a.participant_id = :participant_id)
        AND (s.query_cell IS NULL OR NOT EXISTS (
            SELECT 1 FROM assignments a JOIN snippets q ON q.id = a.snippet_id
            WHERE a.participant_id = :participant_id AND q.condition_id = s.condition_id AND q.query_cell = s.query_cell))"""  # fmt: skip
_NEXT_LEARNING_SNIPPET = Sql(
    f"{_OPEN_FOR} ORDER BY s.created_at, s.id LIMIT 1", locks="FOR UPDATE SKIP LOCKED"
)
_NEXT_LEARNING_SNIPPET_SKIPPING = Sql(
    f"{_OPEN_FOR} AND NOT (s.id = ANY(:skipped)) ORDER BY s.created_at, s.id LIMIT 1",
    locks="FOR UPDATE SKIP LOCKED",
)  # PostgreSQL only (see _next_learning_snippet)
_STILL_NEEDS_GUESSES = Sql(
    f"SELECT s.guesses + {_ACTIVE_LEASES} < s.guesses_needed FROM snippets s WHERE s.id = :snippet_id"
)
#: A trajectory this participant has not seen yet (at any length), least-answered first.
_NEXT_JUDGEMENT_SNIPPET = Sql(f"""
    SELECT s.id, s.kind, s.mode, s.cells FROM snippets s
    WHERE s.study_id = :study_id AND s.kind = {_JUDGEMENT} AND s.position NOT IN (
        SELECT q.position FROM snippets q JOIN assignments a ON a.snippet_id = q.id
        WHERE a.participant_id = :participant_id AND q.kind = {_JUDGEMENT})
    ORDER BY s.guesses + {_ACTIVE_LEASES}, random() LIMIT 1""")  # fmt: skip
_A_RUN_WAITS = Sql("SELECT 1 FROM runs WHERE study_id = :study_id AND waiting_snippet_id IS NOT NULL LIMIT 1")
_JUDGEMENT_TRAJECTORIES = Sql(
    f"SELECT count(DISTINCT position) FROM snippets WHERE study_id = :study_id AND kind = {_JUDGEMENT}"
)
_INSERT_ASSIGNMENT = Sql(f"""
    INSERT INTO assignments (public_id, snippet_id, participant_id, status, issued_at, expires_at)
    VALUES (:public_id, :snippet_id, :participant_id, {sql_literal(AssignmentStatus.LEASED)}, :now, :expires_at)""")  # fmt: skip
_FINISH = Sql(f"""
    UPDATE participants SET completed_at = :now,
        status = CASE WHEN status = {_ACTIVE} THEN {sql_literal(ParticipantStatus.COMPLETED)} ELSE status END
    WHERE id = :participant_id AND status IN ({sql_literal(ParticipantStatus.ACTIVE, ParticipantStatus.EXCLUDED)})""")  # fmt: skip
#: A consent refusal: one more in its study's count of the day (UTC), the row made by the first.
_COUNT_REFUSAL = Sql("""
    INSERT INTO refusal_counts (study_id, day, refusals) VALUES (:study_id, :day, 1)
    ON CONFLICT (study_id, day) DO UPDATE SET refusals = refusal_counts.refusals + 1""")  # fmt: skip
_LOCK_SNIPPET = (
    select(Snippet)
    .where(Snippet.id == bindparam("snippet_id"))
    .with_for_update()
    .execution_options(populate_existing=True)
)


# ------------------------------------------------------------------------ join
def join(
    session: Session,
    *,
    slug: str,
    request: JoinRequest,
    token: str | None,
    now: datetime,
    hold_seconds: float = DEFAULT_JOIN_HOLD_SECONDS,
) -> dict[str, Any]:
    """Join a study, or resume the participation this attempt proves is its own. A refusal
    is counted (the study's refusals of the day), nothing else is stored of it. A new
    participant who answers nothing holds a quota slot for ``hold_seconds`` at most.

    Joins of one study are serialised (and, in an exclusive group, joins of one
    external id across the group), so the quota and the one-participation rules
    hold however many server processes take joins at once.
    """
    study = get_study(session, slug)
    if study.kind == StudyKind.SIMULATION:
        raise ApiError(409, "not_open", "this study holds simulated results and takes no participants")
    if not request.consent:
        driver = Driver.of(session)
        day = now.astimezone(UTC).date()
        driver.run(_COUNT_REFUSAL, {"study_id": study.id, "day": day if driver.postgres else day.isoformat()})
        return {"status": "declined"}
    if study.status != StudyState.ACTIVE:
        raise ApiError(409, "study_paused", "the study is paused; please try again later")
    config = study_config(study)
    external = request.PROLIFIC_PID
    if external is None and config.external_id_required:
        raise ApiError(
            422,
            "external_id_required",
            "PROLIFIC_PID: this study takes part through its recruitment platform",
        )
    # Fixed lock order (group and id first, then the study): no two joins deadlock.
    if external and study.exclusive_group:
        advisory_lock(session, f"join-group:{study.exclusive_group}:{external}")
    advisory_lock(session, f"join-study:{study.id}")
    if external:
        identity = session.scalars(
            select(Identity).where(Identity.study_id == study.id, Identity.external_id == external)
        ).first()
        if identity is not None:
            return _resume(session, identity, request=request, token=token, now=now)
        _refuse_a_second_study_of_the_group(session, study, external=external)
    if _slots_held(session, study, config=config, now=now, hold_seconds=hold_seconds) >= config.participant_quota:
        raise ApiError(409, "study_full", "the study has all the participants it needs")
    participant = _new_participant(session, study, env=config.env(), now=now)
    if external:
        session.add(
            Identity(
                participant_id=participant.id, study_id=study.id, exclusive_group=study.exclusive_group,
                external_id=external, external_study=request.STUDY_ID, external_session=request.SESSION_ID,
                created_at=now,
            )
        )  # fmt: skip
    return _joined(participant, _new_token(session, participant, now=now), resumed=False)


def _refuse_a_second_study_of_the_group(session: Session, study: Study, *, external: str) -> None:
    """A person takes part in one study of an exclusive group at most."""
    if not study.exclusive_group:
        return
    taken = session.scalar(
        select(
            exists().where(
                Identity.exclusive_group == study.exclusive_group, Identity.external_id == external
            )
        )
    )
    if taken:
        raise ApiError(409, "already_participated", "you already took part in a related study")


def _new_participant(session: Session, study: Study, *, env: Environment, now: datetime) -> Participant:
    """A participation with its own shuffled goal order and colours, and a payment receipt."""
    order = list(range(env.n_goals))
    _rng.shuffle(order)
    palette = PALETTE[: max(env.n_goals, 1)] if env.n_goals <= len(PALETTE) else PALETTE * env.n_goals
    palette = palette[: env.n_goals]
    _rng.shuffle(palette)
    participant = Participant(
        public_id=secrets.token_hex(8), study_id=study.id, pilot=study.pilot, goal_order=order, palette=palette,
        receipt=secrets.token_hex(5).upper(), consented_at=now,
    )  # fmt: skip
    session.add(participant)
    session.flush()
    return participant


def _resume(
    session: Session, identity: Identity, *, request: JoinRequest, token: str | None, now: datetime
) -> dict[str, Any]:
    """The same attempt again (its SESSION_ID, or a token it holds): a new token, the old ones kept.

    The external id alone proves nothing: it travels in URLs.
    """
    participant = session.get(Participant, identity.participant_id)
    assert participant is not None
    same_session = identity.external_session is not None and identity.external_session == request.SESSION_ID
    holds_token = token is not None and session.scalar(
        select(exists().where(
            ParticipantToken.participant_id == participant.id,
            ParticipantToken.token_hash == hash_token(token),
        ))
    )  # fmt: skip
    if not (same_session or holds_token):
        raise ApiError(
            409,
            "attempt_mismatch",
            "this id already takes part in the study from another attempt; continue on the device "
            "where you started, or open the study's link from your recruitment platform there",
        )
    if participant.status == ParticipantStatus.WITHDRAWN:
        raise refuse_withdrawn()  # the same attempt (a stranger was refused above): never resurrected
    return _joined(participant, _new_token(session, participant, now=now), resumed=True)


def _new_token(session: Session, participant: Participant, *, now: datetime) -> str:
    token = secrets.token_urlsafe(32)
    session.add(ParticipantToken(participant_id=participant.id, token_hash=hash_token(token), created_at=now))
    return token


def quota_lease_seconds(config: StudyBase) -> float:
    """How long a joined participant holds a slot without answering anything."""
    return (
        config.human_feedback.lease_seconds
        if isinstance(config, LearningStudyConfig)
        else JUDGEMENT_LEASE_SECONDS
    )


def _slots_held(
    session: Session, study: Study, *, config: StudyBase, now: datetime, hold_seconds: float
) -> int:
    """Participants who hold a quota slot: completed, or active and working (they answered
    something, or joined less than ``hold_seconds`` ago, and less than one task lease ago).
    Withdrawn and excluded participants, and joins that answered nothing in that time, free
    theirs: invented ids that join and never answer do not fill a study for long."""
    cutoff = now - timedelta(seconds=min(hold_seconds, quota_lease_seconds(config)))
    answered = (Participant.tasks_done + Participant.practice_done + Participant.attention_done) > 0
    working = and_(
        Participant.status == ParticipantStatus.ACTIVE, or_(answered, Participant.consented_at > cutoff)
    )
    return (
        session.scalar(
            select(func.count())
            .select_from(Participant)
            .where(
                Participant.study_id == study.id,
                or_(Participant.status == ParticipantStatus.COMPLETED, working),
            )
        )
        or 0
    )


def _joined(participant: Participant, token: str, *, resumed: bool) -> dict[str, Any]:
    return {
        "status": "joined",
        "participant_id": participant.public_id,
        "token": token,
        "resumed": resumed,
    }


class Participation(NamedTuple):  # a tuple: a frozen dataclass's __init__ costs more, twice an answer
    """An authenticated participant and what their requests need of their study (one statement)."""

    id: int
    study_id: int
    status: ParticipantStatus
    goal_order: tuple[int, ...]
    """Displayed goal i is the environment's goal ``goal_order[i]``."""
    palette: tuple[str, ...]
    receipt: str
    practice_done: int
    tasks_done: int
    attention_done: int
    questionnaire_done: bool
    study_status: StudyState
    slug: str
    created_at: datetime
    """The study's creation time (with its id and slug: which study of which database)."""
    completion_code: str
    config: LearningStudyConfig | JudgementStudyConfig


def authenticate(session: Session, token: str | None) -> Participation:
    if not token:
        raise ApiError(401, "unauthorized", "a participant token is required (Authorization: Bearer ...)")
    driver = Driver.of(session)
    row = driver.one(_BY_TOKEN, {"token_hash": hash_token(token)})
    if row is None:
        raise ApiError(401, "unauthorized", "unknown participant token")
    (pid, study_id, status, goal_order, palette, receipt, practice, tasks, attention, questionnaire,
     study_status, completion_code, slug, created_at, revoked_at) = row  # fmt: skip
    if revoked_at is not None or status == ParticipantStatus.WITHDRAWN:
        raise refuse_withdrawn()  # every token of a withdrawn participation, for every route
    created_at, config = study_of(driver, study_id=study_id, slug=slug, created_at=created_at)
    return Participation(
        id=pid, study_id=study_id, status=ParticipantStatus(status), goal_order=_stored_list(goal_order),
        palette=_stored_list(palette), receipt=receipt, practice_done=practice, tasks_done=tasks,
        attention_done=attention, questionnaire_done=bool(questionnaire), study_status=StudyState(study_status),
        slug=slug, created_at=created_at, completion_code=completion_code, config=config,
    )  # fmt: skip


def _stored_list(value: Any) -> tuple[Any, ...]:
    """A participant's goal order or palette as stored (JSON text on SQLite, parsed on PostgreSQL)."""
    return _parsed_list(value) if isinstance(value, str) else tuple(value)


@lru_cache(maxsize=4096)
def _parsed_list(text: str) -> tuple[Any, ...]:
    # a study has a few distinct goal orders and palettes, asked for at every request
    return tuple(json.loads(text))


# ------------------------------------------------------------------------ tasks
@dataclass(frozen=True)
class Shown:
    """A snippet as a task shows it."""

    id: int
    kind: str
    mode: str
    cells: list[Any]


def next_task(session: Session, *, participant: Participation, now: datetime) -> dict[str, Any]:
    """The participant's next thing to do: a task, a wait, the questionnaire, or done."""
    config = participant.config
    if participant.status == ParticipantStatus.COMPLETED:
        return _done(participant)
    if participant.study_status != StudyState.ACTIVE:
        return {"status": "wait", "retry_after": PAUSED_RETRY_SECONDS, "reason": "the study is paused"}
    driver = Driver.of(session)
    current = driver.one(_CURRENT_LEASE, {"participant_id": participant.id, "now": driver.time(now)})
    if current is not None:
        task_id, expires_at, kind, mode, cells = current
        shown = Shown(0, kind, mode, driver.read_json(cells))
        return _task_payload(shown, task_id=task_id, expires_at=driver.read_time(expires_at),
                             participant=participant, tasks=_tasks_total(driver, participant))  # fmt: skip
    known = _known_answer_due(participant)
    if known is not None:
        kind, position = known
        return _known_answer_task(session, kind, position=position, participant=participant, now=now)
    if participant.tasks_done >= config.tasks_per_participant:
        return _finish(driver, participant=participant, now=now)
    return _new_task(session, driver, participant=participant, now=now)


def _known_answer_due(participant: Participation) -> tuple[SnippetKind, int] | None:
    """The practice item, or attention check, the participant is to see now, if any."""
    config = participant.config
    if participant.practice_done < len(config.practice):
        return SnippetKind.PRACTICE, participant.practice_done
    checks = config.attention_checks
    # Each check is shown once, after every ``every`` tasks, while items last.
    if (
        checks
        and participant.attention_done < len(checks.items)
        and participant.tasks_done >= (participant.attention_done + 1) * checks.every
        and participant.tasks_done < config.tasks_per_participant
    ):
        return SnippetKind.ATTENTION, participant.attention_done
    return None


def _new_task(
    session: Session, driver: Driver, *, participant: Participation, now: datetime
) -> dict[str, Any]:
    """A snippet nobody holds enough leases on, leased to this participant; or a wait, or the end."""
    config = participant.config
    learning = isinstance(config, LearningStudyConfig)
    snippet = (
        _next_learning_snippet(driver, participant=participant, now=now)
        if learning
        else _next_judgement_snippet(driver, participant=participant, now=now)
    )
    more_later = False
    if snippet is None and learning:
        offer = offer_query(session, study_id=participant.study_id, participant_id=participant.id, now=now)
        if offer.snippet is not None:
            snippet = Shown(offer.snippet.id, offer.snippet.kind, offer.snippet.mode, offer.snippet.cells)
        more_later = offer.more_later
    if snippet is None:
        waits = learning and (
            more_later or driver.one(_A_RUN_WAITS, {"study_id": participant.study_id}) is not None
        )
        if not waits:
            return _finish(driver, participant=participant, now=now)
        return {"status": "wait", "retry_after": WAIT_SECONDS, "reason": "no snippet is ready yet"}
    task_id, expires_at = _lease(driver, snippet.id, participant=participant, now=now)
    return _task_payload(snippet, task_id=task_id, expires_at=expires_at, participant=participant,
                         tasks=_tasks_total(driver, participant))  # fmt: skip


def _lease(
    driver: Driver, snippet_id: int, *, participant: Participation, now: datetime
) -> tuple[str, datetime]:
    """A new assignment of the snippet to the participant: its public id and expiry."""
    task_id = secrets.token_urlsafe(12)
    expires_at = now + timedelta(seconds=quota_lease_seconds(participant.config))
    driver.run(_INSERT_ASSIGNMENT, {
        "public_id": task_id, "snippet_id": snippet_id, "participant_id": participant.id,
        "now": driver.time(now), "expires_at": driver.time(expires_at),
    })  # fmt: skip
    return task_id, expires_at


def _known_answer_task(
    session: Session, kind: SnippetKind, *, position: int, participant: Participation, now: datetime
) -> dict[str, Any]:
    snippet = session.scalars(
        select(Snippet).where(
            Snippet.study_id == participant.study_id, Snippet.kind == kind, Snippet.position == position
        )
    ).one()
    # Two devices of one participant asking at once: the second waits for the first's
    # lease here and then renews it, instead of inserting a duplicate.
    session.execute(select(Participant.id).where(Participant.id == participant.id).with_for_update())
    earlier = session.scalars(
        select(Assignment).where(
            Assignment.snippet_id == snippet.id, Assignment.participant_id == participant.id
        )
    ).first()
    driver = Driver.of(session)
    if earlier is None:
        task_id, expires_at = _lease(driver, snippet.id, participant=participant, now=now)
    else:  # a lapsed lease on a known-answer item is simply renewed
        earlier.expires_at = expires_at = now + timedelta(seconds=quota_lease_seconds(participant.config))
        earlier.status = AssignmentStatus.LEASED
        task_id = earlier.public_id
    shown = Shown(snippet.id, snippet.kind, snippet.mode, snippet.cells)
    return _task_payload(shown, task_id=task_id, expires_at=expires_at, participant=participant,
                         tasks=_tasks_total(driver, participant))  # fmt: skip


def _next_learning_snippet(driver: Driver, *, participant: Participation, now: datetime) -> Shown | None:
    """The oldest open snippet this participant has not seen that still needs guesses."""
    params: dict[str, Any] = {
        "study_id": participant.study_id,
        "participant_id": participant.id,
        "now": driver.time(now),
    }
    row = driver.one(_NEXT_LEARNING_SNIPPET, params)
    if row is None or not driver.postgres:
        return None if row is None else _shown(driver, row)  # SQLite: the write lock was held since BEGIN
    skipped: list[int] = []
    # On PostgreSQL the row lock can be granted after a concurrent lease committed, while
    # the statement still counted leases as they were before it: count again, afresh.
    while row is not None and not _still_needs_guesses(driver, row[0], now=params["now"]):
        skipped.append(row[0])
        if len(skipped) >= 5:
            return None  # busy: the participant is told to wait and ask again
        row = driver.one(_NEXT_LEARNING_SNIPPET_SKIPPING, {**params, "skipped": skipped})
    return None if row is None else _shown(driver, row)


def _still_needs_guesses(driver: Driver, snippet_id: int, *, now: Any) -> bool:
    found = driver.one(_STILL_NEEDS_GUESSES, {"snippet_id": snippet_id, "now": now})
    return bool(found and found[0])


def _next_judgement_snippet(driver: Driver, *, participant: Participation, now: datetime) -> Shown | None:
    row = driver.one(
        _NEXT_JUDGEMENT_SNIPPET,
        {"study_id": participant.study_id, "participant_id": participant.id, "now": driver.time(now)},
    )
    return None if row is None else _shown(driver, row)


def _shown(driver: Driver, row: tuple[Any, ...]) -> Shown:
    snippet_id, kind, mode, cells = row
    return Shown(snippet_id, kind, mode, driver.read_json(cells))


def _task_payload(
    snippet: Shown, *, task_id: str, expires_at: datetime, participant: Participation, tasks: int
) -> dict[str, Any]:
    config = participant.config
    env = config.env()
    # An attention check looks like any other task: same kind, mode and lease.
    study_kind = StudyKind.LEARNING if isinstance(config, LearningStudyConfig) else StudyKind.JUDGEMENT
    kind = SnippetKind.PRACTICE if snippet.kind == SnippetKind.PRACTICE else study_kind
    mode = (
        snippet.mode
        if snippet.kind in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT)
        else getattr(config, "mode", SnippetMode.PREFIX)
    )
    cells = [list(c) for c in snippet.cells]
    if mode == SnippetMode.STOP and cells and tuple(cells[-1]) in env.goals:
        cells = cells[:-1]  # the last cell would name the goal outright
    goals = [
        {"index": i, "cell": list(env.goals[goal]), "colour": participant.palette[i]}
        for i, goal in enumerate(participant.goal_order)
    ]
    return {
        "status": "task",
        "task": {
            "id": task_id,
            "kind": kind,
            "mode": mode,
            "grid": _grid(env),
            "goals": goals,
            "cells": cells,
            "ask_confidence": config.ask_confidence,
            "expires_at": _aware(expires_at).isoformat(),
        },
        "progress": _progress(participant, tasks=tasks),
    }


@lru_cache(maxsize=256)
def _grid(env: Environment) -> dict[str, Any]:
    """The grid a task shows (cached per environment: only ever serialised, never changed)."""
    return {
        "rows": env.rows,
        "cols": env.cols,
        "walls": [list(w) for w in sorted(env.walls)],
        "start": list(env.start),
    }


def _attention_total(config: StudyBase, tasks: int) -> int:
    """How many attention checks a participant who does ``tasks`` tasks sees: check k comes
    after (k + 1) * every tasks, and only while tasks remain (see next_task)."""
    checks = config.attention_checks
    if not checks:
        return 0
    return min(len(checks.items), max(tasks - 1, 0) // checks.every)


#: Judgement snippets per study: made when the study is created, never changed after.
_JUDGEMENT_TASKS: dict[tuple[int, str, datetime], int] = {}


def _tasks_total(driver: Driver, participant: Participation) -> int:
    """The tasks this participant will be given: ``tasks_per_participant``, or in a judgement
    study the trajectories there are if fewer (a person judges one prefix of each)."""
    config = participant.config
    if not isinstance(config, JudgementStudyConfig):
        return config.tasks_per_participant
    key = (participant.study_id, participant.slug, participant.created_at)
    if key not in _JUDGEMENT_TASKS:
        row = driver.one(_JUDGEMENT_TRAJECTORIES, {"study_id": participant.study_id})
        _JUDGEMENT_TASKS[key] = int(row[0]) if row else 0
    return min(config.tasks_per_participant, _JUDGEMENT_TASKS[key])


def _progress(
    participant: Participation, *, tasks: int | None = None, finished: bool = False
) -> dict[str, int]:
    # done/total count attention checks as tasks, so no number singles them out;
    # screens_*: every screen the participant answers (practice, attention checks, tasks),
    # which is what the page's progress bar counts. Once the tasks are over (a learning
    # study can end early), the totals are what was shown.
    config = participant.config
    tasks = config.tasks_per_participant if tasks is None else tasks
    done = participant.tasks_done + participant.attention_done
    total = done if finished else tasks + _attention_total(config, tasks)
    return {
        "done": done,
        "total": total,
        "practice_done": participant.practice_done,
        "practice_total": len(config.practice),
        "screens_done": participant.practice_done + done,
        "screens_total": len(config.practice) + total,
    }


def _finish(driver: Driver, *, participant: Participation, now: datetime) -> dict[str, Any]:
    config = participant.config
    if config.questionnaire and not participant.questionnaire_done:
        return {
            "status": "questionnaire",
            "questions": [q.model_dump() for q in config.questionnaire],
            "progress": _progress(participant, finished=True),
        }
    # Every response of this participant is stored by now: each was committed
    # before it was acknowledged, and the tasks count only stored ones.
    driver.run(_FINISH, {"now": driver.time(now), "participant_id": participant.id})
    return _done(participant)


def _done(participant: Participation) -> dict[str, Any]:
    config = participant.config
    redirect = None
    if config.completion_url:
        redirect = config.completion_url.replace("{code}", participant.completion_code)
    return {
        "status": "done",
        "completion_code": participant.completion_code,
        "receipt": participant.receipt,
        "redirect_url": redirect,
        "progress": _progress(participant, finished=True),
    }


# -------------------------------------------------------------------- responses
_RESPONSE_BY_ID = Sql("""
    SELECT r.participant_id, r.kind, r.correct, r.snippet_id, a.public_id
    FROM responses r JOIN assignments a ON a.id = r.assignment_id
    WHERE r.participant_id = :participant_id AND r.response_id = :response_id""")  # fmt: skip
_ASSIGNMENT_BY_PUBLIC_ID = Sql("""
    SELECT a.id, a.participant_id, a.status, a.expires_at, a.snippet_id, s.kind, s.target_goal, s.status,
        s.guesses, s.guesses_needed, s.target_guesses, s.run_id
    FROM assignments a JOIN snippets s ON s.id = a.snippet_id WHERE a.public_id = :public_id""")  # fmt: skip
_LOCK_GUESSES = Sql(
    "SELECT status, guesses, guesses_needed, target_guesses FROM snippets WHERE id = :snippet_id", locks="FOR UPDATE"
)
_RESPONSE_COLUMNS = (
    "response_id", "participant_id", "snippet_id", "assignment_id", "kind", "goal", "shown_index", "correct",
    "counted", "confidence", "response_time_ms", "stop_step", "stop_time_ms", "client_shown_at",
    "client_answered_at", "focus_lost", "created_at",
)  # fmt: skip
_INSERT_RESPONSE = Sql(
    f"INSERT INTO responses ({', '.join(_RESPONSE_COLUMNS)}) VALUES ({placeholders(_RESPONSE_COLUMNS)})"
)
_ANSWERED = Sql(f"UPDATE assignments SET status = {sql_literal(AssignmentStatus.ANSWERED)} WHERE id = :assignment_id")
_COUNT_GUESS = Sql(
    "UPDATE snippets SET guesses = guesses + 1, target_guesses = target_guesses + :hit WHERE id = :snippet_id"
)
#: A learning snippet's last guess, counted and the snippet resolved in one statement.
_COUNT_LAST_GUESS = Sql("""
    UPDATE snippets SET guesses = guesses + 1, target_guesses = target_guesses + :hit, status = :status,
        o_hat = :o_hat, resolved_at = :now
    WHERE id = :snippet_id""")  # fmt: skip
_COUNT_TASK = Sql("UPDATE participants SET tasks_done = tasks_done + 1 WHERE id = :participant_id")
_COUNT_PRACTICE = Sql("UPDATE participants SET practice_done = practice_done + 1 WHERE id = :participant_id")
_COUNT_ATTENTION = Sql(f"""
    UPDATE participants SET attention_done = attention_done + 1, attention_failed = attention_failed + :failed,
        status = CASE WHEN :failed = 1 AND status = {_ACTIVE} AND attention_failed + 1 >= :max_failures
                      THEN {sql_literal(ParticipantStatus.EXCLUDED)} ELSE status END
    WHERE id = :participant_id""")  # fmt: skip
_TARGET = Sql("SELECT target_goal FROM snippets WHERE id = :snippet_id")
_LOCK_PARTICIPANT = Sql("SELECT status FROM participants WHERE id = :participant_id", locks="FOR UPDATE")


class TaskRow(NamedTuple):
    """The assignment an answer is for, and what counting it needs of its snippet."""

    id: int
    participant_id: int
    status: str
    expires_at: datetime
    snippet_id: int
    kind: str
    target_goal: int
    snippet_status: str
    guesses: int
    guesses_needed: int
    target_guesses: int
    run_id: int | None


def submit_response(
    session: Session, *, participant: Participation, body: ResponseRequest, now: datetime
) -> dict[str, Any]:
    """Store a guess. Idempotent on ``response_id`` (unique per participant); a refused guess
    writes nothing.

    On PostgreSQL the participant's row is locked first: their answers and their withdrawal
    take their turns (SQLite's write lock does so already), so a second device's answer to
    the same task, or the same answer sent twice at once, sees the first one stored, and an
    answer never lands after the withdrawal that should have deleted it.
    """
    driver = Driver.of(session)
    if driver.postgres:
        locked = driver.one(_LOCK_PARTICIPANT, {"participant_id": participant.id})
        assert locked is not None  # participations are never deleted
        participant = participant._replace(status=ParticipantStatus(locked[0]))
    if participant.status == ParticipantStatus.WITHDRAWN:  # withdrawn since it was authenticated
        raise refuse_withdrawn()
    existing = driver.one(_RESPONSE_BY_ID, {"participant_id": participant.id, "response_id": body.response_id})
    if existing is not None:  # a response id is the participant's own: another's is no concern here
        _, kind, correct, snippet_id, task_id = existing
        if task_id != body.task_id:
            raise ApiError(409, "response_id_taken", "you used this response_id for another answer already")
        stored = {
            "response_id": body.response_id,
            "kind": kind,
            "correct": bool(correct),
            "snippet_id": snippet_id,
        }
        return _ack(driver, stored, participant=participant, duplicate=True)
    row = driver.one(_ASSIGNMENT_BY_PUBLIC_ID, {"public_id": body.task_id})
    task = _check_assignment(_task_row(driver, row), participant=participant, body=body, now=now)
    goal = participant.goal_order[body.goal]
    correct = goal == task.target_goal
    counted = _counted(driver, task, participant=participant)
    driver.run(_INSERT_RESPONSE, {
        "response_id": body.response_id, "participant_id": participant.id, "snippet_id": task.snippet_id,
        "assignment_id": task.id, "kind": task.kind, "goal": goal, "shown_index": body.goal, "correct": correct,
        "counted": counted is not None, "confidence": body.confidence, "response_time_ms": body.response_time_ms,
        "stop_step": body.stop_step, "stop_time_ms": body.stop_time_ms, "client_shown_at": body.client_shown_at,
        "client_answered_at": body.client_answered_at, "focus_lost": body.focus_lost, "created_at": driver.time(now),
    })  # fmt: skip
    driver.run(_ANSWERED, {"assignment_id": task.id})
    _count_answer(driver, participant, kind=task.kind, correct=correct)
    if counted is not None:
        _add_guess(session, counted, correct=correct, participant=participant, now=now)
    stored = {
        "response_id": body.response_id,
        "kind": task.kind,
        "correct": correct,
        "snippet_id": task.snippet_id,
    }
    return _ack(driver, stored, participant=participant, duplicate=False)


def _task_row(driver: Driver, row: tuple[Any, ...] | None) -> TaskRow | None:
    if row is None:
        return None
    (assignment_id, owner, status, expires_at, snippet_id, kind, target_goal, snippet_status, guesses, needed,
     target_guesses, run_id) = row  # fmt: skip
    return TaskRow(id=assignment_id, participant_id=owner, status=status, expires_at=driver.read_time(expires_at),
                   snippet_id=snippet_id, kind=kind, target_goal=target_goal, snippet_status=snippet_status,
                   guesses=guesses, guesses_needed=needed, target_guesses=target_guesses, run_id=run_id)  # fmt: skip


def _counted(driver: Driver, task: TaskRow, *, participant: Participation) -> TaskRow | None:
    """The task's row as counting this answer as a guess finds it; None if the answer does not
    count as one.

    A learning snippet is locked before its guesses are counted: concurrent answers to one
    snippet queue here, so it never collects more guesses than it needs, and once resolved
    (its O-hat applied) it is never changed again; its tally as returned is the one this
    guess adds to. Known-answer rows are shared by everyone: never locked.
    """
    if task.kind not in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT) or participant.status not in (
        ParticipantStatus.ACTIVE,
        ParticipantStatus.COMPLETED,
    ):
        return None
    if task.kind == SnippetKind.LEARNING and driver.postgres:  # SQLite: read under the write lock held since BEGIN
        locked = driver.one(_LOCK_GUESSES, {"snippet_id": task.snippet_id})
        assert locked is not None  # the assignment refers to it
        status, guesses, needed, target_guesses = locked
        task = task._replace(snippet_status=status, guesses=guesses, guesses_needed=needed,
                             target_guesses=target_guesses)  # fmt: skip
    if task.snippet_status != SnippetStatus.OPEN:
        return None
    if task.kind == SnippetKind.LEARNING and task.guesses >= task.guesses_needed:
        return None
    return task


def _add_guess(
    session: Session, task: TaskRow, *, correct: bool, participant: Participation, now: datetime
) -> None:
    """One more guess on the snippet (atomic increments: safe however many workers answer it).
    A learning snippet's last one resolves it in the same statement (its tally was read
    locked, ``_counted``), and the run waiting for it advances."""
    driver = Driver.of(session)
    hit = int(correct)
    guesses = task.guesses + 1
    if task.kind != SnippetKind.LEARNING or guesses < task.guesses_needed:
        driver.run(_COUNT_GUESS, {"snippet_id": task.snippet_id, "hit": hit})
        return
    target_guesses = task.target_guesses + hit
    status, o_hat = resolution(guesses=guesses, target_guesses=target_guesses)
    driver.run(_COUNT_LAST_GUESS, {"snippet_id": task.snippet_id, "hit": hit, "status": status.value, "o_hat": o_hat,
                                   "now": driver.time(now)})  # fmt: skip
    tally = SnippetTally(id=task.snippet_id, kind=task.kind, run_id=task.run_id, status=status, guesses=guesses,
                         target_guesses=target_guesses)  # fmt: skip
    config = participant.config
    study = (participant.study_id, config) if isinstance(config, LearningStudyConfig) else None
    advance_after(session, snippet=tally, o_hat=o_hat, now=now, study=study)


def _check_assignment(
    task: TaskRow | None, *, participant: Participation, body: ResponseRequest, now: datetime
) -> TaskRow:
    """The task's row; refuses an answer to a task that is not this participant's to answer
    now (writes nothing)."""
    if task is None:
        raise ApiError(404, "unknown_task", f"task {body.task_id!r} not found")
    if task.participant_id != participant.id:
        raise ApiError(403, "not_your_task", "this task was given to another participant")
    if task.status == AssignmentStatus.ANSWERED:
        raise ApiError(409, "already_answered", "this task was already answered")
    if task.expires_at <= now:
        raise ApiError(410, "task_expired", "the time for this task ran out; ask for the next task")
    if not 0 <= body.goal < len(participant.goal_order):
        raise ApiError(
            422,
            "invalid_request",
            f"goal: {body.goal} is not one of the {len(participant.goal_order)} goals shown",
        )
    return task


def _count_answer(driver: Driver, participant: Participation, *, kind: str, correct: bool) -> None:
    """The participant's counters: one atomic UPDATE (two devices answering at once both count);
    an attention check failed once too often excludes them, in the same statement."""
    params: dict[str, Any] = {"participant_id": participant.id}
    if kind == SnippetKind.PRACTICE:
        driver.run(_COUNT_PRACTICE, params)
    elif kind == SnippetKind.ATTENTION:
        checks = participant.config.attention_checks
        max_failures = checks.max_failures if checks else 0
        driver.run(_COUNT_ATTENTION, {**params, "failed": int(not correct), "max_failures": max_failures})
    else:
        driver.run(_COUNT_TASK, params)


def _ack(
    driver: Driver, response: dict[str, Any], *, participant: Participation, duplicate: bool
) -> dict[str, Any]:
    """The acknowledgement of a stored answer."""
    ack: dict[str, Any] = {"status": "stored", "response_id": response["response_id"], "duplicate": duplicate}
    if response["kind"] == SnippetKind.PRACTICE:
        # Practice answers come with feedback: where the right goal is on this screen.
        row = driver.one(_TARGET, {"snippet_id": response["snippet_id"]})
        assert row is not None
        ack["correct"] = response["correct"]
        ack["answer"] = participant.goal_order.index(row[0])
    return ack


# ---------------------------------------------------------------- questionnaire
def answer_questionnaire(
    session: Session, *, participant: Participant, body: QuestionnaireRequest
) -> dict[str, Any]:
    _lock(session, participant)  # a withdrawal in flight deletes these answers, or comes after
    if participant.status == ParticipantStatus.WITHDRAWN:
        raise refuse_withdrawn()
    config = study_config(session.get(Study, participant.study_id))  # type: ignore[arg-type]
    questions = {q.id: q for q in config.questionnaire}
    for qid in body.answers:
        if qid not in questions:
            raise ApiError(422, "invalid_request", f"answers.{qid}: no such question")
    for qid, question in questions.items():
        answer = body.answers.get(qid, "").strip()
        if question.required and not answer:
            raise ApiError(422, "invalid_request", f"answers.{qid}: an answer is required")
        if answer and question.kind == "choice" and question.options and answer not in question.options:
            raise ApiError(422, "invalid_request", f"answers.{qid}: choose one of {question.options}")
        if answer and question.kind == "likert" and answer not in {str(i) for i in range(1, 8)}:
            raise ApiError(422, "invalid_request", f"answers.{qid}: answer 1 to 7")
    session.execute(
        table_of(QuestionnaireAnswer).delete().where(QuestionnaireAnswer.participant_id == participant.id)
    )
    for qid, answer in body.answers.items():
        session.add(
            QuestionnaireAnswer(participant_id=participant.id, question_id=qid, answer=answer.strip())
        )
    participant.questionnaire_done = True
    return {"status": "stored"}


# ------------------------------------------------------------------- withdrawal
def _lock(session: Session, participant: Participant) -> None:
    """The participant's row locked and read afresh (PostgreSQL; SQLite holds its write lock)."""
    session.scalars(
        select(Participant).where(Participant.id == participant.id).with_for_update()
        .execution_options(populate_existing=True)
    ).one()  # fmt: skip


def withdraw(session: Session, *, participant: Participant, now: datetime) -> dict[str, Any]:
    """Delete the participant's answers and questionnaire; revoke every token of theirs (each
    later request with one is answered 410 withdrawn); flag every update that used them.

    A guess on a learning snippet still open is taken back (no learner used it;
    the snippet waits for another guess). On a resolved snippet, the feedback
    rows that applied it, in its own run and in every run that reused the
    prefix, are flagged, and the prefix is never reused again. In a learned
    condition every model version fitted to the guess is flagged, and the next
    version leaves it out.
    """
    # the row locked and read afresh: an answer of theirs in flight is stored or refused first
    _lock(session, participant)
    if participant.status == ParticipantStatus.WITHDRAWN:
        return {"status": "withdrawn", "deleted_responses": 0}
    responses = session.scalars(
        select(Response).where(Response.participant_id == participant.id).order_by(Response.snippet_id)
    ).all()
    # learned conditions: the model versions fitted to these guesses are flagged (before the rows go)
    flag_withdrawn_guesses(
        session, response_ids=[r.id for r in responses if r.counted and r.kind == SnippetKind.LEARNING]
    )
    for response in responses:
        if response.counted and response.kind == SnippetKind.LEARNING:
            # in snippet order, like every other lock taker: concurrent answers queue, never deadlock
            snippet = session.scalars(_LOCK_SNIPPET, {"snippet_id": response.snippet_id}).one()
            if snippet.status == SnippetStatus.OPEN:
                snippet.guesses -= 1
                snippet.target_guesses -= int(response.correct)
            else:
                snippet.withdrawn_guesses += 1
                session.execute(
                    update(Feedback)
                    .where(Feedback.snippet_id == response.snippet_id, Feedback.source == "participant")
                    .values(withdrawn_guesses=Feedback.withdrawn_guesses + 1)
                )
        if response.counted and response.kind == SnippetKind.JUDGEMENT:
            session.execute(
                update(Snippet)
                .where(Snippet.id == response.snippet_id)
                .values(
                    guesses=Snippet.guesses - 1, target_guesses=Snippet.target_guesses - int(response.correct)
                )
            )
        session.delete(response)
    session.execute(
        table_of(QuestionnaireAnswer).delete().where(QuestionnaireAnswer.participant_id == participant.id)
    )
    session.execute(
        update(ParticipantToken)
        .where(ParticipantToken.participant_id == participant.id, ParticipantToken.revoked_at.is_(None))
        .values(revoked_at=now)
    )
    participant.status = ParticipantStatus.WITHDRAWN
    return {"status": "withdrawn", "deleted_responses": len(responses)}
