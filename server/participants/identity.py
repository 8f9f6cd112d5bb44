"""Who a participant is: joining a study (consent, the quota, one participation per person),
resuming it from the same attempt, the tokens, and authenticating each request by its token.

Goals are shown in an order (and with colours) shuffled per participant, and a participant
names a goal by its position on their screen: nothing they are sent tells which goal is the
target.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from collections.abc import Iterable
from datetime import UTC, datetime, timedelta
from functools import lru_cache
from typing import Any, NamedTuple

from sqlalchemy import and_, exists, func, or_, select
from sqlalchemy.orm import Session

from legibility.colours import GOAL_COLOURS
from server.db import advisory_lock
from server.driver import Driver, Sql
from server.enums import ParticipantStatus, StudyKind, StudyState
from server.errors import ApiError
from server.limits import DEFAULT_JOIN_HOLD_SECONDS, JUDGEMENT_LEASE_SECONDS
from server.models import Identity, Participant, ParticipantToken, Study
from server.participants.schemas import JoinRequest
from server.studies.configs import study_of
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig, StudyBase, study_config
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


# The statements of authenticating and of a refusal (server.driver: by hand, on the driver connection).
_PARTICIPATION_COLUMNS = """
    p.id, p.study_id, p.status, p.goal_order, p.palette, p.receipt, p.practice_done, p.tasks_done,
    p.attention_done, p.questionnaire_done, s.status, s.completion_code, s.slug, s.created_at, t.revoked_at,
    p.pilot AND NOT s.pilot"""
#: How many of a ``participation_query``'s columns are the participation's (the rest are the caller's).
PARTICIPATION_WIDTH = 16


def participation_query(columns: str = "", joins: str = "", *, order: str = "") -> Sql:
    """The statement that authenticates a token (``:token_hash``), its participation's columns
    first; ``columns`` and ``joins`` (LEFT JOINs on ``p``, the participant) add what a route reads
    next, so that a request authenticates and finds its rows in one statement."""
    extra = f", {columns}" if columns else ""
    return Sql(f"""
    SELECT {_PARTICIPATION_COLUMNS}{extra}
    FROM participant_tokens t JOIN participants p ON p.id = t.participant_id JOIN studies s ON s.id = p.study_id
    {joins} WHERE t.token_hash = :token_hash {order}""")  # fmt: skip


_BY_TOKEN = participation_query()
#: A consent refusal: one more in its study's count of the day (UTC), the row made by the first.
_COUNT_REFUSAL = Sql("""
    INSERT INTO refusal_counts (study_id, day, refusals) VALUES (:study_id, :day, 1)
    ON CONFLICT (study_id, day) DO UPDATE SET refusals = refusal_counts.refusals + 1""")  # fmt: skip


def join(
    session: Session,
    *,
    slug: str,
    request: JoinRequest,
    token: str | None,
    now: datetime,
    hold_seconds: float = DEFAULT_JOIN_HOLD_SECONDS,
    pilot: bool = False,
) -> dict[str, Any]:
    """Join a study, or resume the participation this attempt proves is its own. A refusal
    is counted (the study's refusals of the day), nothing else is stored of it. A new
    participant who answers nothing holds a quota slot for ``hold_seconds`` at most.
    ``pilot``: the join came through a preview link (a pilot participant; a draft takes it).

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
    _refuse_if_not_open(study, pilot=pilot)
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
    goals = _goals_shown(session, study, config=config, pilot=study.pilot or pilot)
    participant = _new_participant(session, study, goals=goals, now=now, pilot=pilot)
    if external:
        session.add(
            Identity(
                participant_id=participant.id, study_id=study.id, exclusive_group=study.exclusive_group,
                external_id=external, external_study=request.STUDY_ID, external_session=request.SESSION_ID,
                created_at=now,
            )
        )  # fmt: skip
    return _joined(participant, _new_token(session, participant, now=now), resumed=False)


def _refuse_if_not_open(study: Study, *, pilot: bool) -> None:
    """A paused study takes no join; a draft only a preview link's (a pilot's)."""
    if study.status == StudyState.DRAFT and not pilot:
        raise ApiError(409, "not_started", "this study has not started yet; please try again later")
    if study.status == StudyState.PAUSED:
        raise ApiError(409, "study_paused", "the study is paused; please try again later")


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


def _goals_shown(
    session: Session, study: Study, *, config: LearningStudyConfig | JudgementStudyConfig, pilot: bool
) -> list[int]:
    """The goals a new participant sees: every goal, or (a judgement study's ``shown_goals``)
    the next set in turn among the participants like them (pilots apart from the others, the
    withdrawn not counted), so that the sets get equally many. Under the study's join lock:
    the count is not raced. Stored as the participant's ``goal_set``, the set each trajectory's
    prefixes are balanced within (``server.participants.tasks``), counted the same way."""
    sets = getattr(config, "shown_goals", None)
    if not sets:
        return list(range(config.workspace().n_goals))
    joined = session.scalar(
        select(func.count()).select_from(Participant)
        .where(Participant.study_id == study.id, Participant.pilot.is_(pilot),
               Participant.status != ParticipantStatus.WITHDRAWN)
    )  # fmt: skip
    return list(sets[(joined or 0) % len(sets)])


def goal_set_key(goals: Iterable[int]) -> str:
    """A participant's set of goals as stored (``Participant.goal_set``): sorted, as text ("0,2")."""
    return ",".join(str(g) for g in sorted(goals))


def _new_participant(
    session: Session, study: Study, *, goals: list[int], now: datetime, pilot: bool = False
) -> Participant:
    """A participation with its own shuffled order of the goals it is shown, their colours,
    and a payment receipt."""
    order = list(goals)
    _rng.shuffle(order)
    palette = (PALETTE * len(order))[: len(order)]
    _rng.shuffle(palette)
    participant = Participant(
        public_id=secrets.token_hex(8), study_id=study.id, pilot=study.pilot or pilot, goal_order=order,
        goal_set=goal_set_key(goals), palette=palette, receipt=secrets.token_hex(5).upper(), consented_at=now,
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
    theirs: invented ids that join and never answer do not fill a study for long. Pilot
    participants of preview links and bots hold none, so trying a study takes no real participant's
    place (in a ``pilot`` study everyone is a pilot, and all hold one)."""
    cutoff = now - timedelta(seconds=min(hold_seconds, quota_lease_seconds(config)))
    answered = (Participant.tasks_done + Participant.practice_done + Participant.attention_done) > 0
    working = and_(
        Participant.status == ParticipantStatus.ACTIVE, or_(answered, Participant.consented_at > cutoff)
    )
    real = [] if study.pilot else [Participant.pilot.is_(False)]
    return (
        session.scalar(
            select(func.count())
            .select_from(Participant)
            .where(
                Participant.study_id == study.id,
                *real,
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


class Participation(NamedTuple):  # a tuple, not a frozen dataclass: made twice an answer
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
    counts: bool = True
    """Whether their guesses count (fill snippets' tallies, train learners): everyone's but a
    pilot's (a preview link's, a bot's) in a study that is not a pilot study itself, whose
    answers are kept apart: stored, exported with ``include_pilot``, never learnt from."""


def authenticate(session: Session, token: str | None) -> Participation:
    return authenticate_with(session, token, sql=_BY_TOKEN, params={})[0]


#: Statuses by their stored value (a dict read, not an enum call: twice a request).
_PARTICIPANT_STATUSES = {status.value: status for status in ParticipantStatus}
_STUDY_STATES = {state.value: state for state in StudyState}


def authenticate_with(
    session: Session, token: str | None, *, sql: Sql, params: dict[str, Any]
) -> tuple[Participation, tuple[Any, ...]]:
    """The token's participation and the rest of the row of ``sql``, a ``participation_query``
    (with ``params`` beside the token's hash): 401 for no or an unknown token, 410 once withdrawn."""
    if not token:
        raise ApiError(401, "unauthorized", "a participant token is required (Authorization: Bearer ...)")
    driver = Driver.of(session)
    row = driver.one(sql, {**params, "token_hash": hash_token(token)})
    if row is None:
        raise ApiError(401, "unauthorized", "unknown participant token")
    (pid, study_id, status, goal_order, palette, receipt, practice, tasks, attention, questionnaire,
     study_status, completion_code, slug, created_at, revoked_at, kept_apart) = row[:PARTICIPATION_WIDTH]  # fmt: skip
    if revoked_at is not None or status == ParticipantStatus.WITHDRAWN:
        raise refuse_withdrawn()  # every token of a withdrawn participation, for every route
    created_at, config = study_of(driver, study_id=study_id, slug=slug, created_at=created_at)
    participation = Participation(
        id=pid, study_id=study_id, status=_PARTICIPANT_STATUSES[status], goal_order=_stored_list(goal_order),
        palette=_stored_list(palette), receipt=receipt, practice_done=practice, tasks_done=tasks,
        attention_done=attention, questionnaire_done=bool(questionnaire), study_status=_STUDY_STATES[study_status],
        slug=slug, created_at=created_at, completion_code=completion_code, config=config, counts=not kept_apart,
    )  # fmt: skip
    return participation, row[PARTICIPATION_WIDTH:]


def _stored_list(value: Any) -> tuple[Any, ...]:
    """A participant's goal order or palette as stored (JSON text on SQLite, parsed on PostgreSQL)."""
    return _parsed_list(value) if isinstance(value, str) else tuple(value)


@lru_cache(maxsize=4096)
def _parsed_list(text: str) -> tuple[Any, ...]:
    # a study has a few distinct goal orders and palettes, asked for at every request
    return tuple(json.loads(text))
