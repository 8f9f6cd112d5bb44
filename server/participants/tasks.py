"""The participant's next thing to do: the task leased now, a known-answer item that is due
(practice, an attention check), a new snippet chosen and leased to them, a wait, the
questionnaire, or the end. What a task shows is ``server.participants.display``'s.
"""

from __future__ import annotations

import secrets
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.driver import Driver, Sql, sql_literal
from server.enums import AssignmentStatus, ParticipantStatus, SnippetKind, SnippetStatus, StudyState
from server.limits import NOT_READY_RETRY_SECONDS as WAIT_SECONDS
from server.limits import PAUSED_RETRY_SECONDS
from server.models import Assignment, Participant, Snippet
from server.participants.display import Shown, done_answer, progress, task_payload, tasks_total
from server.participants.identity import (
    Participation,
    authenticate_with,
    participation_query,
    quota_lease_seconds,
)
from server.runs.learned import offer_query
from server.studies.configs_schema import LearningStudyConfig

# The statements of choosing and leasing (server.driver: by hand, on the driver connection).
_JUDGEMENT = sql_literal(SnippetKind.JUDGEMENT)
_ACTIVE = sql_literal(ParticipantStatus.ACTIVE)
_LEASED = f"a.status = {sql_literal(AssignmentStatus.LEASED)} AND a.expires_at > :now"


def _active_leases(snippet: str) -> str:
    """The running leases of the snippet ``snippet`` (an alias), counted from ix_assignments_snippet_lease."""
    return f"(SELECT count(*) FROM assignments a WHERE a.snippet_id = {snippet}.id AND {_LEASED})"


_ACTIVE_LEASES = _active_leases("s")
#: The participant (authenticated by their token) and the task leased to them now, if any.
_WITH_CURRENT_LEASE = participation_query(
    "a.public_id, a.expires_at, sn.kind, sn.mode, sn.cells",
    f"LEFT JOIN assignments a ON a.participant_id = p.id AND {_LEASED} LEFT JOIN snippets sn ON sn.id = a.snippet_id",
    order="ORDER BY a.id LIMIT 1",
)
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


def _unseen_trajectory(snippet: str) -> str:
    """The snippet ``snippet`` (an alias) is of a trajectory this participant has not seen yet (at any length)."""
    return f"""{snippet}.study_id = :study_id AND {snippet}.kind = {_JUDGEMENT} AND {snippet}.position NOT IN (
        SELECT q.position FROM snippets q JOIN assignments a ON a.snippet_id = q.id
        WHERE a.participant_id = :participant_id AND q.kind = {_JUDGEMENT})"""  # fmt: skip


#: A trajectory this participant has not seen yet (at any length), least-answered first.
_NEXT_JUDGEMENT_SNIPPET = Sql(f"""
    SELECT s.id, s.kind, s.mode, s.cells FROM snippets s WHERE {_unseen_trajectory("s")}
    ORDER BY s.guesses + {_ACTIVE_LEASES}, random() LIMIT 1""")  # fmt: skip
#: With ``shown_goals``: the trajectory as without (its least-answered prefix over everyone), and
#: of its prefixes the least answered among the participants shown this participant's set
#: (``me``; pilots apart from the others, the withdrawn not counted, as ``_goals_shown`` gives
#: the sets), so that every set sees every prefix alike and the set is not confounded with it.
#: Counting one trajectory's answers by set, not every unseen one's, keeps the cost to a few.
_ANSWERS_IN_SET = f"""(SELECT count(*) FROM assignments a JOIN participants o ON o.id = a.participant_id
    WHERE a.snippet_id = s.id AND o.goal_set = me.goal_set AND o.pilot = me.pilot
        AND o.status <> {sql_literal(ParticipantStatus.WITHDRAWN)}
        AND (a.status = {sql_literal(AssignmentStatus.ANSWERED)} OR ({_LEASED})))"""  # fmt: skip
_NEXT_JUDGEMENT_SNIPPET_IN_SET = Sql(f"""
    SELECT s.id, s.kind, s.mode, s.cells FROM snippets s JOIN participants me ON me.id = :participant_id
    WHERE s.study_id = :study_id AND s.kind = {_JUDGEMENT} AND s.position = (
        SELECT t.position FROM snippets t WHERE {_unseen_trajectory("t")}
        ORDER BY t.guesses + {_active_leases("t")}, random() LIMIT 1)
    ORDER BY {_ANSWERS_IN_SET}, random() LIMIT 1""")  # fmt: skip
_A_RUN_WAITS = Sql("SELECT 1 FROM runs WHERE study_id = :study_id AND waiting_snippet_id IS NOT NULL LIMIT 1")
_INSERT_ASSIGNMENT = Sql(f"""
    INSERT INTO assignments (public_id, snippet_id, participant_id, status, issued_at, expires_at)
    VALUES (:public_id, :snippet_id, :participant_id, {sql_literal(AssignmentStatus.LEASED)}, :now, :expires_at)""")  # fmt: skip
_FINISH = Sql(f"""
    UPDATE participants SET completed_at = :now,
        status = CASE WHEN status = {_ACTIVE} THEN {sql_literal(ParticipantStatus.COMPLETED)} ELSE status END
    WHERE id = :participant_id AND status IN ({sql_literal(ParticipantStatus.ACTIVE, ParticipantStatus.EXCLUDED)})""")  # fmt: skip


def next_task(session: Session, *, token: str | None, now: datetime) -> dict[str, Any]:
    """The next thing to do for the participant of ``token``: a task, a wait, the questionnaire,
    or done. Authenticating reads the task leased to them now, if any, in the same statement."""
    driver = Driver.of(session)
    participant, lease = authenticate_with(
        session, token, sql=_WITH_CURRENT_LEASE, params={"now": driver.time(now)}
    )
    config = participant.config
    if participant.status == ParticipantStatus.COMPLETED:
        return done_answer(participant)
    checks = config.attention_checks
    if participant.status == ParticipantStatus.EXCLUDED and checks and checks.end_on_exclusion:
        driver.run(_FINISH, {"now": driver.time(now), "participant_id": participant.id})
        return done_answer(participant)  # screened out at once: no more tasks, no questionnaire
    if participant.study_status == StudyState.PAUSED:  # a draft's are preview participants
        return {"status": "wait", "retry_after": PAUSED_RETRY_SECONDS, "reason": "the study is paused"}
    task_id, expires_at, kind, mode, cells = lease
    if task_id is not None:
        shown = Shown(0, kind, mode, driver.read_json(cells))
        return task_payload(shown, task_id=task_id, expires_at=driver.read_time(expires_at),
                             participant=participant, tasks=tasks_total(driver, participant))  # fmt: skip
    known = _known_answer_due(participant, tasks=tasks_total(driver, participant))
    if known is not None:
        kind, position = known
        return _known_answer_task(session, kind, position=position, participant=participant, now=now)
    if participant.tasks_done >= config.tasks_per_participant:
        return _finish(driver, participant=participant, now=now)
    return _new_task(session, driver, participant=participant, now=now)


def _known_answer_due(participant: Participation, *, tasks: int) -> tuple[SnippetKind, int] | None:
    """The practice item, or attention check, the participant is to see now, if any; ``tasks``:
    the tasks they will be given (``tasks_total``): no check comes after the last one, as
    ``_attention_total`` counts them."""
    config = participant.config
    if participant.practice_done < len(config.practice):
        return SnippetKind.PRACTICE, participant.practice_done
    checks = config.attention_checks
    # Each check is shown once, after every ``every`` tasks, while items last.
    if (
        checks
        and participant.attention_done < len(checks.items)
        and participant.tasks_done >= (participant.attention_done + 1) * checks.every
        and participant.tasks_done < tasks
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
    if snippet is None and learning and participant.counts:  # a pilot's guess funds no learned query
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
    return task_payload(snippet, task_id=task_id, expires_at=expires_at, participant=participant,
                         tasks=tasks_total(driver, participant))  # fmt: skip


def new_task_id(now: datetime) -> str:
    """A task's public id: the lease's time in microseconds (13 hex digits: in order until
    2112) then 64 random bits. In time order, each new lease's id goes at the end of the ids'
    unique index, not onto a random page of it (benchmarks/README.md, session 14). Unguessable
    as before; a task id opens nothing without its participant's token."""
    return f"{int(now.timestamp() * 1e6):013x}{secrets.token_urlsafe(8)}"


def _lease(
    driver: Driver, snippet_id: int, *, participant: Participation, now: datetime
) -> tuple[str, datetime]:
    """A new assignment of the snippet to the participant: its public id and expiry."""
    task_id = new_task_id(now)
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
    return task_payload(shown, task_id=task_id, expires_at=expires_at, participant=participant,
                         tasks=tasks_total(driver, participant))  # fmt: skip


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
    within_sets = getattr(participant.config, "shown_goals", None)
    row = driver.one(
        _NEXT_JUDGEMENT_SNIPPET_IN_SET if within_sets else _NEXT_JUDGEMENT_SNIPPET,
        {"study_id": participant.study_id, "participant_id": participant.id, "now": driver.time(now)},
    )
    return None if row is None else _shown(driver, row)


def _shown(driver: Driver, row: tuple[Any, ...]) -> Shown:
    snippet_id, kind, mode, cells = row
    return Shown(snippet_id, kind, mode, driver.read_json(cells))


def _finish(driver: Driver, *, participant: Participation, now: datetime) -> dict[str, Any]:
    config = participant.config
    if config.questionnaire and not participant.questionnaire_done:
        return {
            "status": "questionnaire",
            "questions": [q.model_dump() for q in config.questionnaire],
            "progress": progress(participant, finished=True),
        }
    # Every response of this participant is stored by now: each was committed
    # before it was acknowledged, and the tasks count only stored ones.
    driver.run(_FINISH, {"now": driver.time(now), "participant_id": participant.id})
    return done_answer(participant)
