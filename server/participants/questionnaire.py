"""The questionnaire at the end: its answers checked against the study's questions and stored."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from server.db import table_of
from server.enums import ParticipantStatus
from server.errors import ApiError
from server.models import Participant, QuestionnaireAnswer, Study
from server.participants.identity import refuse_withdrawn
from server.participants.schemas import QuestionnaireRequest
from server.participants.withdrawal import lock_participant
from server.studies.configs_schema import study_config


def answer_questionnaire(
    session: Session, *, participant: Participant, body: QuestionnaireRequest
) -> dict[str, Any]:
    lock_participant(session, participant)  # a withdrawal in flight deletes these answers, or comes after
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
