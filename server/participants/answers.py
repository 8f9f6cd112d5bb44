"""An answer to a task: checked, stored once (idempotent on its response id), counted in the
participant's counters and as a guess on its snippet; a learning snippet's last guess resolves
it and drives the run that waits for it.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, NamedTuple

from sqlalchemy.orm import Session

from server.driver import Driver, Sql, sql_literal
from server.enums import AssignmentStatus, ParticipantStatus, SnippetKind, SnippetMode, SnippetStatus
from server.errors import ApiError
from server.participants.identity import Participation, authenticate_with, hash_token, participation_query
from server.participants.schemas import ResponseRequest
from server.runs.service import SnippetTally, WaitingRun, advance_after, resolution
from server.studies.configs_schema import LearningStudyConfig

#: The participant (authenticated by their token), the task the answer is for with what counting
#: it needs of its snippet, the participant's response of that ``response_id`` if one is stored,
#: and the run that waits for the snippet, with its state when this guess may be its last (what
#: resolving it reads next: one statement fewer an answer; SQLite only, see submit_response).
_ANSWER_CONTEXT = participation_query(
    f"""a.id, a.participant_id, a.status, a.expires_at, a.snippet_id, sn.kind, sn.target_goal, sn.status,
        sn.guesses, sn.guesses_needed, sn.target_guesses, sn.run_id, sn.mode, sn.step, sn.fraction,
        r.assignment_id, r.kind, r.correct, r.snippet_id, ru.study_id, ru.waiting_snippet_id,
        CASE WHEN sn.kind = {sql_literal(SnippetKind.LEARNING)} AND sn.guesses + 1 >= sn.guesses_needed
            THEN ru.state END""",
    """LEFT JOIN assignments a ON a.public_id = :public_id LEFT JOIN snippets sn ON sn.id = a.snippet_id
        LEFT JOIN responses r ON r.participant_id = p.id AND r.response_id = :response_id
        LEFT JOIN runs ru ON ru.id = sn.run_id""",
)
#: PostgreSQL: the token's participant row locked, before ``_ANSWER_CONTEXT`` reads (submit_response).
_LOCK_PARTICIPANT = Sql("""
    SELECT p.id FROM participant_tokens t JOIN participants p ON p.id = t.participant_id
    WHERE t.token_hash = :token_hash""", locks="FOR UPDATE OF p")  # fmt: skip
_LOCK_GUESSES = Sql(
    "SELECT status, guesses, guesses_needed, target_guesses FROM snippets WHERE id = :snippet_id", locks="FOR UPDATE"
)
_RESPONSE_COLUMNS = (
    "response_id", "participant_id", "snippet_id", "assignment_id", "kind", "goal", "shown_index", "correct",
    "counted", "confidence", "response_time_ms", "stop_step", "stop_time_ms", "fraction_shown", "client_shown_at",
    "client_answered_at", "focus_lost", "created_at",
)  # fmt: skip
#: Positional: binding 18 values by name cost the driver twice the rest of the call.
_INSERT_RESPONSE = Sql(
    f"INSERT INTO responses ({', '.join(_RESPONSE_COLUMNS)}) VALUES ({', '.join('?' * len(_RESPONSE_COLUMNS))})",
    positional=True,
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
        status = CASE WHEN :failed = 1 AND status = {sql_literal(ParticipantStatus.ACTIVE)} AND attention_failed + 1 >= :max_failures
                      THEN {sql_literal(ParticipantStatus.EXCLUDED)} ELSE status END
    WHERE id = :participant_id""")  # fmt: skip
_TARGET = Sql("SELECT target_goal FROM snippets WHERE id = :snippet_id")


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
    mode: str
    step: int | None
    fraction: float | None
    """A judgement snippet's fraction of its trajectory (stop mode: the part played)."""


def submit_response(
    session: Session, *, token: str | None, body: ResponseRequest, now: datetime
) -> dict[str, Any]:
    """Store a guess of the participant of ``token``. Idempotent on ``response_id`` (unique per
    participant); a refused guess writes nothing. One statement authenticates and reads the task
    and any response already stored under that id.

    On PostgreSQL the participant's row is locked first: their answers and their withdrawal
    take their turns (SQLite's write lock does so already), so a second device's answer to
    the same task, or the same answer sent twice at once, sees the first one stored, and an
    answer never lands after the withdrawal that should have deleted it (authenticating reads
    after the lock: a withdrawal committed meanwhile is seen).
    """
    driver = Driver.of(session)
    if driver.postgres and token:
        driver.one(_LOCK_PARTICIPANT, {"token_hash": hash_token(token)})  # an unknown token: 401 next
    participant, row = authenticate_with(session, token, sql=_ANSWER_CONTEXT,
                                         params={"public_id": body.task_id, "response_id": body.response_id})  # fmt: skip
    stored_for, kind, correct, snippet_id = row[15:19]
    if stored_for is not None:  # a response id is the participant's own: another's is no concern here
        if stored_for != row[0]:  # stored for another task (or for none of this id)
            raise ApiError(409, "response_id_taken", "you used this response_id for another answer already")
        stored = {
            "response_id": body.response_id,
            "kind": kind,
            "correct": bool(correct),
            "snippet_id": snippet_id,
        }
        return _ack(driver, stored, participant=participant, duplicate=True)
    task = _check_assignment(_task_row(driver, row[:15]), participant=participant, body=body, now=now)
    goal = participant.goal_order[body.goal]
    correct = goal == task.target_goal
    counted = _counted(driver, task, participant=participant)
    driver.run(_INSERT_RESPONSE, (  # in _RESPONSE_COLUMNS' order
        body.response_id, participant.id, task.snippet_id, task.id, task.kind, goal, body.goal, correct,
        counted is not None, body.confidence, body.response_time_ms, body.stop_step, body.stop_time_ms,
        _fraction_shown(task, body), body.client_shown_at, body.client_answered_at, body.focus_lost, driver.time(now),
    ))  # fmt: skip
    driver.run(_ANSWERED, {"assignment_id": task.id})
    _count_answer(driver, participant, kind=task.kind, correct=correct)
    if counted is not None:
        # SQLite: the run's row as the first statement read it, under the write lock held since
        # BEGIN (on PostgreSQL resolving locks it and reads it then)
        run = None if driver.postgres else WaitingRun(*row[19:])
        _add_guess(session, counted, correct=correct, participant=participant, now=now, run=run)
    stored = {
        "response_id": body.response_id,
        "kind": task.kind,
        "correct": correct,
        "snippet_id": task.snippet_id,
    }
    return _ack(driver, stored, participant=participant, duplicate=False)


def _task_row(driver: Driver, row: tuple[Any, ...]) -> TaskRow | None:
    if row[0] is None:  # no task of that id
        return None
    (assignment_id, owner, status, expires_at, snippet_id, kind, target_goal, snippet_status, guesses, needed,
     target_guesses, run_id, mode, step, fraction) = row  # fmt: skip
    return TaskRow(id=assignment_id, participant_id=owner, status=status, expires_at=driver.read_time(expires_at),
                   snippet_id=snippet_id, kind=kind, target_goal=target_goal, snippet_status=snippet_status,
                   guesses=guesses, guesses_needed=needed, target_guesses=target_guesses, run_id=run_id,
                   mode=mode, step=step, fraction=fraction)  # fmt: skip


def _fraction_shown(task: TaskRow, body: ResponseRequest) -> float | None:
    """The fraction of the trajectory the participant saw: a prefix's own; in stop mode the
    page's ``fraction_shown`` of the part it played (that part's share of the trajectory is the
    snippet's fraction), or else its ``stop_step`` of the trajectory's steps."""
    if task.fraction is None:  # learning, practice and attention snippets
        return None
    if task.mode != SnippetMode.STOP:
        return task.fraction
    if body.fraction_shown is not None:
        return body.fraction_shown * task.fraction
    if body.stop_step is not None and task.step:
        return min(body.stop_step / task.step, task.fraction)
    return None


def _counted(driver: Driver, task: TaskRow, *, participant: Participation) -> TaskRow | None:
    """The task's row as counting this answer as a guess finds it; None if the answer does not
    count as one.

    A learning snippet is locked before its guesses are counted: concurrent answers to one
    snippet queue here, so it never collects more guesses than it needs, and once resolved
    (its O-hat applied) it is never changed again; its tally as returned is the one this
    guess adds to. Known-answer rows are shared by everyone: never locked.
    """
    if (
        task.kind not in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT)
        or participant.status not in (ParticipantStatus.ACTIVE, ParticipantStatus.COMPLETED)
        or not participant.counts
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
    session: Session, task: TaskRow, *, correct: bool, participant: Participation, now: datetime,
    run: WaitingRun | None,
) -> None:  # fmt: skip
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
    advance_after(session, snippet=tally, o_hat=o_hat, now=now, study=study, waiting=run)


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
