"""Withdrawal: a participant's answers and questionnaire deleted, their tokens revoked, and what
learning used the answers flagged or taken back.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import bindparam, select, update
from sqlalchemy.orm import Session

from server.db import table_of
from server.enums import ParticipantStatus, SnippetKind, SnippetStatus
from server.models import Feedback, Participant, ParticipantToken, QuestionnaireAnswer, Response, Snippet
from server.runs.learned import flag_withdrawn_guesses

_LOCK_SNIPPET = (
    select(Snippet)
    .where(Snippet.id == bindparam("snippet_id"))
    .with_for_update()
    .execution_options(populate_existing=True)
)


def lock_participant(session: Session, participant: Participant) -> None:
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
    lock_participant(session, participant)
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
