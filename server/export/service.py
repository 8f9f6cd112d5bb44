"""Tidy exports of a study: CSV tables in a zip, or the same tables as JSON.

Participants appear only by their random ``public_id``; recruitment-platform
ids are in the separate payments table. Pilot participants are left out
unless asked for. Every export carries ``codebook.csv`` (``server.export.codebook``),
the definition the tables are built from.
"""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.enums import SnippetKind
from server.export.codebook import CODEBOOK, PAYMENTS, codebook_table
from server.models import (
    Condition,
    Episode,
    Feedback,
    Identity,
    ModelVersion,
    Participant,
    QuestionnaireAnswer,
    Refusal,
    Response,
    Run,
    Snippet,
    Study,
)
from server.runs.service import withdrawn_updates
from server.studies.service import get_study

#: The tables of an export and their columns, from the codebook (one definition).
TABLES: dict[str, list[str]] = {name: [c.name for c in columns] for name, columns in CODEBOOK.items()}
PAYMENT_COLUMNS = [c.name for c in PAYMENTS]
#: Practice and attention snippets are known-answer items: they never resolve.
KNOWN_ANSWER = (SnippetKind.PRACTICE, SnippetKind.ATTENTION)


def _iso(value: Any) -> Any:
    return value.isoformat() if hasattr(value, "isoformat") else value


def export_tables(session: Session, *, slug: str, include_pilot: bool = False) -> dict[str, pd.DataFrame]:
    study = get_study(session, slug)
    conditions = {c.id: c for c in session.scalars(select(Condition).where(Condition.study_id == study.id))}
    runs = {r.id: r for r in session.scalars(select(Run).where(Run.study_id == study.id).order_by(Run.id))}
    participants = {
        p.id: p
        for p in session.scalars(
            select(Participant).where(Participant.study_id == study.id).order_by(Participant.id)
        )
        if include_pilot or not p.pilot
    }

    def cond_of(run_id: int | None) -> str | None:
        return conditions[runs[run_id].condition_id].name if run_id in runs else None

    def snippet_condition(s: Snippet) -> str | None:
        # a learned condition's queries belong to the condition, not to one run
        return conditions[s.condition_id].name if s.condition_id in conditions else cond_of(s.run_id)

    table = Feedback.__table__
    feedback = session.execute(
        select(table).join(Run, Run.id == table.c.run_id).where(Run.study_id == study.id).order_by(table.c.run_id, table.c.seq)
    ).all()  # fmt: skip
    withdrawn = withdrawn_updates(session, study_id=study.id)
    snippets = {
        s.id: s
        for s in session.scalars(select(Snippet).where(Snippet.study_id == study.id).order_by(Snippet.id))
    }
    versions: dict[int | None, int] = dict(
        session.execute(
            select(ModelVersion.id, ModelVersion.version).where(ModelVersion.condition_id.in_(list(conditions)))
        ).all()
    )
    rows: dict[str, list[list[Any]]] = {name: [] for name in TABLES}
    for c in conditions.values():
        rows["conditions"].append([c.name, c.observer, c.runs])
    for r in runs.values():
        rows["runs"].append(
            [r.id, cond_of(r.id), conditions[r.condition_id].observer, r.index, r.seed, r.status, r.episode,
             r.step, r.steps_trained, r.final_legibility, r.final_reached, json.dumps(r.final_trajectory),
             withdrawn.get(r.id, 0), versions.get(r.model_version_id)]
        )  # fmt: skip
    for e in session.scalars(
        select(Episode).join(Run, Run.id == Episode.run_id).where(Run.study_id == study.id).order_by(Episode.run_id, Episode.episode)
    ):  # fmt: skip
        rows["episodes"].append(
            [e.run_id, cond_of(e.run_id), e.episode, e.length, e.terminated, json.dumps(e.trajectory),
             e.greedy_reached, e.greedy_legibility, json.dumps(e.greedy_trajectory)]
        )  # fmt: skip
    for s in snippets.values():
        rows["snippets"].append(
            [s.id, s.kind, s.mode, s.label, s.position, s.run_id, snippet_condition(s), s.episode, len(s.cells) - 1,
             json.dumps(s.cells), json.dumps(s.trajectory) if s.trajectory else None, s.target_goal, s.guesses, s.target_guesses, s.status, s.o_hat,
             s.reused_from_id, _iso(s.created_at), _iso(s.resolved_at), s.query_score, versions.get(s.chosen_by_version_id)]
        )  # fmt: skip
    for p in participants.values():
        rows["participants"].append(
            [p.public_id, p.status, p.pilot, _iso(p.consented_at), _iso(p.completed_at), p.practice_done,
             p.tasks_done, p.attention_done, p.attention_failed, p.questionnaire_done]
        )  # fmt: skip
    # Plain rows, not ORM objects: a large study has hundreds of thousands of responses.
    responses = Response.__table__
    for resp in session.execute(
        select(responses).where(responses.c.participant_id.in_(list(participants))).order_by(responses.c.id)
    ):
        s = snippets[resp.snippet_id]
        p = participants[resp.participant_id]
        rows["responses"].append(
            [resp.response_id, p.public_id, p.pilot, s.id, resp.kind, s.mode, s.run_id, snippet_condition(s),
             s.episode, len(s.cells) - 1, resp.goal, resp.shown_index, s.target_goal, resp.correct, resp.counted,
             resp.confidence, resp.response_time_ms, resp.stop_step, resp.stop_time_ms, resp.client_shown_at,
             resp.client_answered_at, resp.focus_lost, _iso(resp.created_at)]
        )  # fmt: skip
    for f in feedback:
        rows["feedback"].append(
            [f.run_id, cond_of(f.run_id), f.seq, f.episode, f.step, f.o_hat, f.source, f.snippet_id, f.guesses,
             f.withdrawn_guesses]
        )  # fmt: skip
    for v in session.scalars(
        select(ModelVersion).where(ModelVersion.condition_id.in_(list(conditions))).order_by(ModelVersion.id)
    ):
        rows["model_versions"].append(
            [conditions[v.condition_id].name, v.version, v.family, json.dumps(v.parameters), json.dumps(v.intervals),
             json.dumps(v.held_out), v.log_likelihood, v.n_guesses, v.withdrawn_guesses, v.success_rate,
             v.mean_legibility, v.mean_model_legibility, json.dumps(v.guesses), json.dumps(v.target_table),
             _iso(v.created_at)]
        )  # fmt: skip
    for a in session.scalars(
        select(QuestionnaireAnswer).where(QuestionnaireAnswer.participant_id.in_(list(participants)))
    ):
        rows["questionnaire"].append([participants[a.participant_id].public_id, a.question_id, a.answer])
    for refusal in session.scalars(select(Refusal).where(Refusal.study_id == study.id)):
        rows["refusals"].append([_iso(refusal.at)])
    _known_answer_counts(rows)
    return {name: pd.DataFrame(rows[name], columns=columns) for name, columns in TABLES.items()}


def _known_answer_counts(rows: dict[str, list[list[Any]]]) -> None:
    """Practice and attention snippets never count guesses (they train nothing): give
    them the answers they got, the right ones among them, and status known_answer."""
    snippet, kind, guesses, target, status = (
        TABLES["snippets"].index(c) for c in ("snippet", "kind", "guesses", "target_guesses", "status")
    )
    r_snippet, r_correct = (TABLES["responses"].index(c) for c in ("snippet", "correct"))
    answers: dict[int, list[int]] = {}
    for response in rows["responses"]:
        counts = answers.setdefault(response[r_snippet], [0, 0])
        counts[0] += 1
        counts[1] += bool(response[r_correct])
    for row in rows["snippets"]:
        if row[kind] in KNOWN_ANSWER:
            row[guesses], row[target] = answers.get(row[snippet], [0, 0])
            row[status] = "known_answer"


def payments_table(session: Session, *, slug: str, include_pilot: bool = False) -> pd.DataFrame:
    """Who to pay: platform ids with each participant's status and completion receipt."""
    study = get_study(session, slug)
    rows = session.execute(
        select(Participant, Identity)
        .outerjoin(Identity, Identity.participant_id == Participant.id)
        .where(Participant.study_id == study.id)
        .order_by(Participant.id)
    ).all()
    return pd.DataFrame(
        [
            [p.public_id, i.external_id if i else None, i.external_study if i else None,
             i.external_session if i else None, p.status, p.pilot, p.receipt, _iso(p.completed_at)]
            for p, i in rows
            if include_pilot or not p.pilot
        ],
        columns=PAYMENT_COLUMNS,
    )  # fmt: skip


#: A cell starting with one of these is a formula to a spreadsheet (CSV injection).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def neutralise_formula(value: Any) -> Any:
    """A text cell a spreadsheet would run as a formula gets a leading apostrophe
    (the usual rule); numbers, and everything else, are written as they are."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def to_csv(frame: pd.DataFrame) -> str:
    """Every CSV the server writes goes through here: formulas neutralised."""
    text_columns = [c for c in frame.columns if not pd.api.types.is_numeric_dtype(frame[c])]
    safe = frame.copy()
    for column in text_columns:
        safe[column] = safe[column].map(neutralise_formula)
    text: str = safe.to_csv(index=False)
    return text


def export_zip(session: Session, *, slug: str, include_pilot: bool = False) -> bytes:
    study = get_study(session, slug)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(
            "study.json",
            json.dumps({"slug": study.slug, "kind": study.kind, "config": study.config}, indent=2),
        )
        for name, frame in export_tables(session, slug=slug, include_pilot=include_pilot).items():
            archive.writestr(f"{name}.csv", to_csv(frame))
        archive.writestr("codebook.csv", to_csv(codebook_table()))
    return buffer.getvalue()


def export_json(session: Session, *, slug: str, include_pilot: bool = False) -> dict[str, Any]:
    study: Study = get_study(session, slug)
    tables = export_tables(session, slug=slug, include_pilot=include_pilot)
    return {
        "study": {"slug": study.slug, "kind": study.kind, "config": study.config},
        **{name: json.loads(frame.to_json(orient="records")) for name, frame in tables.items()},
        "codebook": json.loads(codebook_table().to_json(orient="records")),
    }
