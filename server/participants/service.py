"""What participants do: join, get the next task, answer it, fill in the
questionnaire, withdraw. Plain functions on a session; the routers are thin.

Goals are shown in an order (and with colours) shuffled per participant, and
a participant names a goal by its position on their screen: nothing they are
sent tells which goal is the target.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import and_, bindparam, case, exists, func, insert, or_, select, update
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from legibility.environment import Environment
from server.db import advisory_lock, table_of
from server.enums import (
    AssignmentStatus,
    ParticipantStatus,
    SnippetKind,
    SnippetStatus,
    StudyKind,
    StudyState,
)
from server.errors import ApiError
from server.limits import JUDGEMENT_LEASE_SECONDS, PAUSED_RETRY_SECONDS
from server.limits import NOT_READY_RETRY_SECONDS as WAIT_SECONDS
from server.models import (
    Assignment,
    Feedback,
    Identity,
    Participant,
    ParticipantToken,
    QuestionnaireAnswer,
    Refusal,
    Response,
    Run,
    Snippet,
    Study,
)
from server.participants.schemas import JoinRequest, QuestionnaireRequest, ResponseRequest
from server.runs.learned import flag_withdrawn_guesses, offer_query
from server.runs.service import active_leases, lease_active, not_seen_by, resolve_snippet
from server.studies.schemas import JudgementStudyConfig, LearningStudyConfig, StudyBase, study_config
from server.studies.service import get_study

#: Colour-blind-safe palette (Okabe-Ito), shuffled per participant.
PALETTE = ["#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#999999"]
_rng = secrets.SystemRandom()


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _aware(moment: datetime) -> datetime:
    # SQLite returns naive datetimes; every stored time is UTC.
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


# Statements every request runs, built once (constructing and keying them per call
# costs more than executing them).
_BY_TOKEN = (
    select(Participant)
    .join(ParticipantToken, ParticipantToken.participant_id == Participant.id)
    .where(ParticipantToken.token_hash == bindparam("token_hash"))
)
_CURRENT_LEASE = (
    select(Assignment)
    .where(Assignment.participant_id == bindparam("participant_id"), lease_active(bindparam("now")))
    .order_by(Assignment.id)
    .limit(1)
)
_LOCK_SNIPPET = (
    select(Snippet)
    .where(Snippet.id == bindparam("snippet_id"))
    .with_for_update()
    .execution_options(populate_existing=True)
)
_NEXT_LEARNING_SNIPPET = (
    select(Snippet)
    .where(
        Snippet.study_id == bindparam("study_id"),
        Snippet.kind == SnippetKind.LEARNING,
        Snippet.status == SnippetStatus.OPEN,
        not_seen_by(bindparam("participant_id")),
        Snippet.guesses + active_leases(bindparam("now")) < Snippet.guesses_needed,
    )
    .order_by(Snippet.created_at, Snippet.id)
    .limit(1)
    .with_for_update(skip_locked=True)
)


# ------------------------------------------------------------------------ join
def join(
    session: Session, *, slug: str, request: JoinRequest, token: str | None, now: datetime
) -> dict[str, Any]:
    """Join a study, or resume the participation this attempt proves is its own.

    Joins of one study are serialised (and, in an exclusive group, joins of one
    external id across the group), so the quota and the one-participation rules
    hold however many server processes take joins at once.
    """
    study = get_study(session, slug)
    if study.kind == StudyKind.SIMULATION:
        raise ApiError(409, "not_open", "this study holds simulated results and takes no participants")
    if not request.consent:
        session.add(Refusal(study_id=study.id, at=now))
        return {"status": "declined"}
    if study.status != StudyState.ACTIVE:
        raise ApiError(409, "study_paused", "the study is paused; please try again later")
    config = study_config(study)
    external = request.PROLIFIC_PID
    if external is None and config.external_id_required:
        raise ApiError(
            422, "external_id_required", "PROLIFIC_PID: this study takes part through its recruitment platform"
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
    if _slots_held(session, study, config=config, now=now) >= config.participant_quota:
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
        select(exists().where(Identity.exclusive_group == study.exclusive_group, Identity.external_id == external))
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
        raise ApiError(409, "withdrawn", "this participation was withdrawn")
    return _joined(participant, _new_token(session, participant, now=now), resumed=True)


def _new_token(session: Session, participant: Participant, *, now: datetime) -> str:
    token = secrets.token_urlsafe(32)
    session.add(ParticipantToken(participant_id=participant.id, token_hash=hash_token(token), created_at=now))
    return token


def quota_lease_seconds(config: StudyBase) -> float:
    """How long a joined participant holds a slot without answering anything."""
    return config.human_feedback.lease_seconds if isinstance(config, LearningStudyConfig) else JUDGEMENT_LEASE_SECONDS


def _slots_held(session: Session, study: Study, *, config: StudyBase, now: datetime) -> int:
    """Participants who hold a quota slot: completed, or active and working (they answered
    something, or joined less than one task lease ago). Withdrawn and excluded
    participants, and joins that never answered within the lease, free theirs."""
    cutoff = now - timedelta(seconds=quota_lease_seconds(config))
    answered = (Participant.tasks_done + Participant.practice_done + Participant.attention_done) > 0
    working = and_(Participant.status == ParticipantStatus.ACTIVE, or_(answered, Participant.consented_at > cutoff))
    return (
        session.scalar(
            select(func.count())
            .select_from(Participant)
            .where(Participant.study_id == study.id, or_(Participant.status == ParticipantStatus.COMPLETED, working))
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


def authenticate(session: Session, token: str | None) -> Participant:
    if not token:
        raise ApiError(401, "unauthorized", "a participant token is required (Authorization: Bearer ...)")
    participant = session.scalars(_BY_TOKEN, {"token_hash": hash_token(token)}).first()
    if participant is None:
        raise ApiError(401, "unauthorized", "unknown participant token")
    return participant


# ------------------------------------------------------------------------ tasks
def next_task(session: Session, *, participant: Participant, now: datetime) -> dict[str, Any]:
    """The participant's next thing to do: a task, a wait, the questionnaire, or done."""
    study = session.get(Study, participant.study_id)
    assert study is not None
    config = study_config(study)
    if participant.status == ParticipantStatus.WITHDRAWN:
        return {"status": "withdrawn"}
    if participant.status == ParticipantStatus.COMPLETED:
        return _done(study, participant, config=config)
    if study.status != StudyState.ACTIVE:
        return {"status": "wait", "retry_after": PAUSED_RETRY_SECONDS, "reason": "the study is paused"}

    current = session.scalars(_CURRENT_LEASE, {"participant_id": participant.id, "now": now}).first()
    if current is not None:
        snippet = session.get(Snippet, current.snippet_id)
        assert snippet is not None
        return _task_payload(snippet, current, participant=participant, config=config, tasks=_tasks_total(session, study, config=config))

    if participant.practice_done < len(config.practice):
        return _known_answer_task(session, "practice", position=participant.practice_done, participant=participant, config=config, now=now)
    checks = config.attention_checks
    # Each check is shown once, after every ``every`` tasks, while items last.
    if (
        checks
        and participant.attention_done < len(checks.items)
        and participant.tasks_done >= (participant.attention_done + 1) * checks.every
        and participant.tasks_done < config.tasks_per_participant
    ):
        return _known_answer_task(session, "attention", position=participant.attention_done, participant=participant, config=config, now=now)
    if participant.tasks_done >= config.tasks_per_participant:
        return _finish(session, study, participant=participant, config=config, now=now)

    snippet = (
        _next_learning_snippet(session, study, participant=participant, now=now)
        if isinstance(config, LearningStudyConfig)
        else _next_judgement_snippet(session, study, participant=participant, now=now)
    )
    more_later = False
    if snippet is None and isinstance(config, LearningStudyConfig):
        offer = offer_query(session, study=study, participant=participant, now=now)
        snippet, more_later = offer.snippet, offer.more_later
    if snippet is None:
        if isinstance(config, JudgementStudyConfig) or not (more_later or _run_waits_for_people(session, study)):
            return _finish(session, study, participant=participant, config=config, now=now)
        return {"status": "wait", "retry_after": WAIT_SECONDS, "reason": "no snippet is ready yet"}
    lease = _lease(session, snippet, participant=participant, config=config, now=now)
    return _task_payload(snippet, lease, participant=participant, config=config, tasks=_tasks_total(session, study, config=config))


@dataclass(frozen=True)
class Lease:
    """A new assignment, as the task payload needs it (inserted without an ORM object)."""

    public_id: str
    expires_at: datetime


_INSERT_ASSIGNMENT = insert(table_of(Assignment))


def _lease(
    session: Session, snippet: Snippet, *, participant: Participant, config: StudyBase, now: datetime
) -> Lease:
    lease = Lease(
        public_id=secrets.token_urlsafe(12), expires_at=now + timedelta(seconds=quota_lease_seconds(config))
    )
    session.connection().execute(_INSERT_ASSIGNMENT, {
        "public_id": lease.public_id, "snippet_id": snippet.id, "participant_id": participant.id,
        "status": "leased", "issued_at": now, "expires_at": lease.expires_at,
    })  # fmt: skip
    return lease


def _known_answer_task(
    session: Session, kind: str, *, position: int, participant: Participant, config: StudyBase, now: datetime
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
    assignment: Assignment | Lease
    if earlier is None:
        assignment = _lease(session, snippet, participant=participant, config=config, now=now)
    else:  # a lapsed lease on a known-answer item is simply renewed
        earlier.expires_at = now + timedelta(seconds=quota_lease_seconds(config))
        earlier.status = AssignmentStatus.LEASED
        assignment = earlier
    study = session.get(Study, participant.study_id)
    assert study is not None
    return _task_payload(snippet, assignment, participant=participant, config=config, tasks=_tasks_total(session, study, config=config))


def _next_learning_snippet(
    session: Session, study: Study, *, participant: Participant, now: datetime
) -> Snippet | None:
    """The oldest open snippet this participant has not seen that still needs guesses."""
    params = {"study_id": study.id, "participant_id": participant.id, "now": now}
    snippet = session.scalars(_NEXT_LEARNING_SNIPPET, params).first()
    if snippet is None or session.get_bind().dialect.name == "sqlite":
        return snippet  # SQLite: the write lock was held since BEGIN, no lease can have slipped in
    skipped: list[int] = []
    # On PostgreSQL the row lock can be granted after a concurrent lease committed, while
    # the statement still counted leases as they were before it: count again, afresh.
    while snippet is not None and not _still_needs_guesses(session, snippet.id, now=now):
        skipped.append(snippet.id)
        if len(skipped) >= 5:
            return None  # busy: the participant is told to wait and ask again
        snippet = session.scalars(_NEXT_LEARNING_SNIPPET.where(Snippet.id.not_in(skipped)), params).first()
    return snippet


def _still_needs_guesses(session: Session, snippet_id: int, *, now: datetime) -> bool:
    return bool(
        session.scalar(
            select(Snippet.guesses + active_leases(now) < Snippet.guesses_needed).where(Snippet.id == snippet_id)
        )
    )


def _next_judgement_snippet(
    session: Session, study: Study, *, participant: Participant, now: datetime
) -> Snippet | None:
    """A trajectory this participant has not seen yet (at any length), least-answered first."""
    seen_positions = (
        select(Snippet.position)
        .join(Assignment, Assignment.snippet_id == Snippet.id)
        .where(Assignment.participant_id == participant.id, Snippet.kind == SnippetKind.JUDGEMENT)
    )
    query = (
        select(Snippet)
        .where(
            Snippet.study_id == study.id,
            Snippet.kind == SnippetKind.JUDGEMENT,
            Snippet.position.not_in(seen_positions),
        )
        .order_by(Snippet.guesses + active_leases(now), func.random())
        .limit(1)
    )
    return session.scalars(query).first()


def _run_waits_for_people(session: Session, study: Study) -> bool:
    """Whether a run of the every-step strategy is waiting for people's guesses (a learned
    condition's runs never wait: see ``server.learned.offer_query``)."""
    waiting = session.scalar(
        select(func.count()).select_from(Run).where(Run.study_id == study.id, Run.waiting_snippet_id.is_not(None))
    )
    return bool(waiting)


def _task_payload(
    snippet: Snippet, assignment: Assignment | Lease, *, participant: Participant, config: StudyBase, tasks: int
) -> dict[str, Any]:
    env = config.env()
    # An attention check looks like any other task: same kind, mode and lease.
    study_kind = StudyKind.LEARNING if isinstance(config, LearningStudyConfig) else StudyKind.JUDGEMENT
    kind = "practice" if snippet.kind == SnippetKind.PRACTICE else study_kind
    mode = snippet.mode if snippet.kind in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT) else getattr(config, "mode", "prefix")
    cells = [list(c) for c in snippet.cells]
    if mode == "stop" and cells and tuple(cells[-1]) in env.goals:
        cells = cells[:-1]  # the last cell would name the goal outright
    goals = [
        {"index": i, "cell": list(env.goals[goal]), "colour": participant.palette[i]}
        for i, goal in enumerate(participant.goal_order)
    ]
    return {
        "status": "task",
        "task": {
            "id": assignment.public_id,
            "kind": kind,
            "mode": mode,
            "grid": _grid(env),
            "goals": goals,
            "cells": cells,
            "ask_confidence": config.ask_confidence,
            "expires_at": _aware(assignment.expires_at).isoformat(),
        },
        "progress": _progress(participant, config, tasks=tasks),
    }


def _grid(env: Environment) -> dict[str, Any]:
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
_JUDGEMENT_TASKS: dict[int, int] = {}


def _tasks_total(session: Session, study: Study, *, config: StudyBase) -> int:
    """The tasks this participant will be given: ``tasks_per_participant``, or in a judgement
    study the trajectories there are if fewer (a person judges one prefix of each)."""
    if not isinstance(config, JudgementStudyConfig):
        return config.tasks_per_participant
    if study.id not in _JUDGEMENT_TASKS:
        _JUDGEMENT_TASKS[study.id] = session.scalar(
            select(func.count(func.distinct(Snippet.position))).where(
                Snippet.study_id == study.id, Snippet.kind == SnippetKind.JUDGEMENT
            )
        ) or 0
    return min(config.tasks_per_participant, _JUDGEMENT_TASKS[study.id])


def _progress(
    participant: Participant, config: StudyBase, *, tasks: int | None = None, finished: bool = False
) -> dict[str, int]:
    # done/total count attention checks as tasks, so no number singles them out;
    # screens_*: every screen the participant answers (practice, attention checks, tasks),
    # which is what the page's progress bar counts. Once the tasks are over (a learning
    # study can end early), the totals are what was shown.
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


def _finish(
    session: Session, study: Study, *, participant: Participant, config: StudyBase, now: datetime
) -> dict[str, Any]:
    if config.questionnaire and not participant.questionnaire_done:
        return {
            "status": "questionnaire",
            "questions": [q.model_dump() for q in config.questionnaire],
            "progress": _progress(participant, config, finished=True),
        }
    # Every response of this participant is stored by now: each was committed
    # before it was acknowledged, and the tasks count only stored ones.
    if participant.status in (ParticipantStatus.ACTIVE, ParticipantStatus.EXCLUDED):
        participant.completed_at = now
        if participant.status == ParticipantStatus.ACTIVE:
            participant.status = ParticipantStatus.COMPLETED
    return _done(study, participant, config=config)


def _done(study: Study, participant: Participant, *, config: StudyBase) -> dict[str, Any]:
    redirect = None
    if config.completion_url:
        redirect = config.completion_url.replace("{code}", study.completion_code)
    return {
        "status": "done",
        "completion_code": study.completion_code,
        "receipt": participant.receipt,
        "redirect_url": redirect,
        "progress": _progress(participant, config, finished=True),
    }


# -------------------------------------------------------------------- responses
_RESPONSE_BY_ID = (
    select(Response.id, Response.participant_id, Response.kind, Response.correct, Response.snippet_id,
           Response.response_id, Assignment.public_id.label("task_id"))
    .join(Assignment, Assignment.id == Response.assignment_id)
    .where(Response.response_id == bindparam("response_id"))
)  # fmt: skip
_ASSIGNMENT_BY_PUBLIC_ID = (
    select(Assignment.id, Assignment.participant_id, Assignment.status, Assignment.expires_at,
           Assignment.snippet_id, Snippet.kind, Snippet.target_goal, Snippet.status.label("snippet_status"))
    .join(Snippet, Snippet.id == Assignment.snippet_id)
    .where(Assignment.public_id == bindparam("public_id"))
)  # fmt: skip
_INSERT_RESPONSE = insert(table_of(Response))
_ANSWERED = update(table_of(Assignment)).where(table_of(Assignment).c.id == bindparam("assignment_id"))
_COUNT_GUESS = (
    update(table_of(Snippet))
    .where(table_of(Snippet).c.id == bindparam("snippet_id"))
    .values(guesses=table_of(Snippet).c.guesses + 1,
            target_guesses=table_of(Snippet).c.target_guesses + bindparam("hit"))
    .returning(table_of(Snippet).c.guesses, table_of(Snippet).c.target_guesses)
)  # fmt: skip


def submit_response(
    session: Session, *, participant: Participant, body: ResponseRequest, now: datetime
) -> dict[str, Any]:
    """Store a guess. Idempotent on ``response_id``; a refused guess writes nothing.

    The hot path: Core statements on the session's connection (no ORM unit of work),
    except the learning snippet, which is locked and resolved as an object.
    """
    connection = session.connection()
    existing = connection.execute(_RESPONSE_BY_ID, {"response_id": body.response_id}).first()
    if existing is not None:
        if existing.participant_id != participant.id or existing.task_id != body.task_id:
            raise ApiError(409, "response_id_taken", "response_id was already used for another answer")
        return _ack(session, existing, participant=participant, duplicate=True)
    if participant.status == ParticipantStatus.WITHDRAWN:
        raise ApiError(409, "withdrawn", "this participation was withdrawn")
    assignment = _check_assignment(
        connection.execute(_ASSIGNMENT_BY_PUBLIC_ID, {"public_id": body.task_id}).first(),
        participant=participant, body=body, now=now,
    )
    goal = participant.goal_order[body.goal]
    correct = goal == assignment.target_goal
    counted, snippet = _counts_as_a_guess(session, assignment, participant=participant)
    response = {
        "participant_id": participant.id, "snippet_id": assignment.snippet_id, "assignment_id": assignment.id,
        "kind": assignment.kind, "goal": goal, "shown_index": body.goal, "correct": correct,
        "counted": counted, "created_at": now, "focus_lost": False,
        # response_id, confidence, response time, stop point and paradata as sent
        **body.model_dump(exclude={"task_id", "goal"}),
    }  # fmt: skip
    connection.execute(_INSERT_RESPONSE, response)
    connection.execute(_ANSWERED, {"assignment_id": assignment.id, "status": "answered"})
    _count_answer(session, participant, kind=assignment.kind, correct=correct)
    if counted:
        _add_guess(session, assignment.snippet_id, snippet=snippet, correct=correct, now=now)
    stored = {"response_id": body.response_id, "kind": assignment.kind, "correct": correct,
              "snippet_id": assignment.snippet_id}  # fmt: skip
    return _ack(session, stored, participant=participant, duplicate=False)


def _counts_as_a_guess(session: Session, assignment: Any, *, participant: Participant) -> tuple[bool, Snippet | None]:
    """Whether this answer counts as a guess, and (a learning task) its snippet, locked.

    Locked before its guesses are counted: concurrent answers to one snippet queue here, so it
    never collects more guesses than it needs, and once resolved (its O-hat applied) it is never
    changed again. Known-answer rows are shared by everyone: never locked.
    """
    counted = assignment.kind in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT) and participant.status in (
        ParticipantStatus.ACTIVE,
        ParticipantStatus.COMPLETED,
    )
    if assignment.kind != SnippetKind.LEARNING:
        return counted and assignment.snippet_status == SnippetStatus.OPEN, None
    snippet = session.scalars(_LOCK_SNIPPET, {"snippet_id": assignment.snippet_id}).one()
    return counted and snippet.status == SnippetStatus.OPEN and snippet.guesses < snippet.guesses_needed, snippet


def _add_guess(session: Session, snippet_id: int, *, snippet: Snippet | None, correct: bool, now: datetime) -> None:
    """One more guess on the snippet (atomic increments: safe however many workers answer it);
    a learning snippet that has all its guesses resolves."""
    guesses, target_guesses = (
        session.connection().execute(_COUNT_GUESS, {"snippet_id": snippet_id, "hit": int(correct)}).one()
    )
    if snippet is not None:
        # the row holds these already: record them without marking the object dirty
        set_committed_value(snippet, "guesses", guesses)
        set_committed_value(snippet, "target_guesses", target_guesses)
        if guesses >= snippet.guesses_needed:
            resolve_snippet(session, snippet=snippet, now=now)


def _check_assignment(assignment: Any, *, participant: Participant, body: ResponseRequest, now: datetime) -> Any:
    """The task's row; refuses an answer to a task that is not this participant's to answer
    now (writes nothing)."""
    if assignment is None:
        raise ApiError(404, "unknown_task", f"task {body.task_id!r} not found")
    if assignment.participant_id != participant.id:
        raise ApiError(403, "not_your_task", "this task was given to another participant")
    if assignment.status == AssignmentStatus.ANSWERED:
        raise ApiError(409, "already_answered", "this task was already answered")
    if _aware(assignment.expires_at) <= now:
        raise ApiError(410, "task_expired", "the time for this task ran out; ask for the next task")
    if not 0 <= body.goal < len(participant.goal_order):
        raise ApiError(
            422,
            "invalid_request",
            f"goal: {body.goal} is not one of the {len(participant.goal_order)} goals shown",
        )
    return assignment


_PARTICIPANTS = table_of(Participant)


def _count_answer(session: Session, participant: Participant, *, kind: str, correct: bool) -> None:
    """The participant's counters: one atomic Core UPDATE (two devices answering at once both count)."""
    c = _PARTICIPANTS.c
    values: dict[str, Any] = {"tasks_done": c.tasks_done + 1}
    if kind == "practice":
        values = {"practice_done": c.practice_done + 1}
    elif kind == "attention":
        values = {"attention_done": c.attention_done + 1, "attention_failed": c.attention_failed + int(not correct)}
        checks = study_config(session.get(Study, participant.study_id)).attention_checks  # type: ignore[arg-type]
        if not correct and checks and participant.status == ParticipantStatus.ACTIVE:
            # excluded once the failures reach the limit (counted in the same statement)
            values["status"] = case(
                (c.attention_failed + 1 >= checks.max_failures, "excluded"), else_=c.status
            )
    row = session.connection().execute(
        update(_PARTICIPANTS).where(c.id == participant.id).values(**values)
        .returning(c.tasks_done, c.practice_done, c.attention_done, c.attention_failed, c.status)
    ).one()  # fmt: skip
    for name, value in row._mapping.items():
        set_committed_value(participant, name, value)


def _ack(session: Session, response: Any, *, participant: Participant, duplicate: bool) -> dict[str, Any]:
    """The acknowledgement of a stored answer (a row or a mapping of one)."""
    get = response.get if isinstance(response, dict) else response._mapping.get
    ack: dict[str, Any] = {"status": "stored", "response_id": get("response_id"), "duplicate": duplicate}
    if get("kind") == "practice":
        # Practice answers come with feedback: where the right goal is on this screen.
        target = session.scalar(select(Snippet.target_goal).where(Snippet.id == get("snippet_id")))
        ack["correct"] = get("correct")
        ack["answer"] = participant.goal_order.index(target)
    return ack


# ---------------------------------------------------------------- questionnaire
def answer_questionnaire(
    session: Session, *, participant: Participant, body: QuestionnaireRequest
) -> dict[str, Any]:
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
def withdraw(session: Session, *, participant: Participant) -> dict[str, Any]:
    """Delete the participant's answers; flag every update that used them.

    A guess on a learning snippet still open is taken back (no learner used it;
    the snippet waits for another guess). On a resolved snippet, the feedback
    rows that applied it, in its own run and in every run that reused the
    prefix, are flagged, and the prefix is never reused again. In a learned
    condition every model version fitted to the guess is flagged, and the next
    version leaves it out.
    """
    if participant.status == ParticipantStatus.WITHDRAWN:
        return {"status": "withdrawn", "deleted_responses": 0}
    responses = session.scalars(
        select(Response).where(Response.participant_id == participant.id).order_by(Response.snippet_id)
    ).all()
    # learned conditions: the model versions fitted to these guesses are flagged (before the rows go)
    flag_withdrawn_guesses(session, response_ids=[r.id for r in responses if r.counted and r.kind == "learning"])
    for response in responses:
        if response.counted and response.kind == "learning":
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
        if response.counted and response.kind == "judgement":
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
    participant.status = ParticipantStatus.WITHDRAWN
    return {"status": "withdrawn", "deleted_responses": len(responses)}
