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
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from legibility.workspace import target_probability_at
from server.enums import ParticipantStatus, SnippetKind
from server.export.codebook import CODEBOOK, PAYMENTS, codebook_table
from server.models import (
    Condition,
    Episode,
    Feedback,
    Identity,
    ModelVersion,
    Participant,
    QuestionnaireAnswer,
    RefusalCount,
    Response,
    Run,
    Snippet,
    Study,
)
from server.runs.consistency import condition_form
from server.runs.service import withdrawn_updates
from server.studies.configs_schema import LearningStudyConfig, study_config
from server.studies.service import get_study

if TYPE_CHECKING:  # a grid's export does not load shapely
    from legibility.lattice import Lattice

#: The tables of an export and their columns, from the codebook (one definition).
TABLES: dict[str, list[str]] = {name: [c.name for c in columns] for name, columns in CODEBOOK.items()}
PAYMENT_COLUMNS = [c.name for c in PAYMENTS]
#: How a participation ended (payments' ``outcome``): none yet while active, none when withdrawn.
OUTCOMES = {ParticipantStatus.COMPLETED: "completed", ParticipantStatus.EXCLUDED: "screened_out"}
#: Practice and attention snippets are known-answer items: they never resolve.
KNOWN_ANSWER = (SnippetKind.PRACTICE, SnippetKind.ATTENTION)


def _iso(value: Any) -> Any:
    return value.isoformat() if hasattr(value, "isoformat") else value


@dataclass(frozen=True)
class _Records:
    """A study's rows every table refers to, read once: conditions, runs, participants (pilots
    only when asked for), snippets, and the model version number of each version id."""

    study: Study
    conditions: dict[int, Condition]
    runs: dict[int, Run]
    participants: dict[int, Participant]
    snippets: dict[int, Snippet]
    versions: dict[int | None, int]
    lattice: Lattice | None
    """A plane's learning study: the lattice its learners move on (their cells are exported as its points)."""

    def path(self, cells: list[Any] | None) -> list[Any] | None:
        """A learner's path as exported: its cells [row, col], or on a plane the lattice centres [x, y]."""
        if cells is None or self.lattice is None:
            return cells
        return self.lattice.points_of_cells(cells)

    def snippet_cells(self, snippet: Snippet) -> list[Any]:
        """A snippet's path as exported: a learning snippet's is a learner's (``path``)."""
        cells: list[Any] = snippet.cells
        return self.path(cells) if snippet.kind == SnippetKind.LEARNING else cells  # type: ignore[return-value]

    def run_condition(self, run_id: int | None) -> str | None:
        return self.conditions[self.runs[run_id].condition_id].name if run_id in self.runs else None

    def snippet_condition(self, snippet: Snippet) -> str | None:
        # a learned condition's queries belong to the condition, not to one run
        if snippet.condition_id in self.conditions:
            return self.conditions[snippet.condition_id].name
        return self.run_condition(snippet.run_id)


def _records(session: Session, study: Study, *, include_pilot: bool) -> _Records:
    conditions = {c.id: c for c in session.scalars(select(Condition).where(Condition.study_id == study.id))}
    runs = session.scalars(select(Run).where(Run.study_id == study.id).order_by(Run.id))
    participants = session.scalars(
        select(Participant).where(Participant.study_id == study.id).order_by(Participant.id)
    )
    snippets = session.scalars(select(Snippet).where(Snippet.study_id == study.id).order_by(Snippet.id))
    versions = session.execute(
        select(ModelVersion.id, ModelVersion.version).where(ModelVersion.condition_id.in_(list(conditions)))
    )
    return _Records(
        study=study,
        conditions=conditions,
        runs={r.id: r for r in runs},
        # a withdrawn participant is in no table (their answers are deleted; their number is on the dashboard)
        participants={
            p.id: p
            for p in participants
            if (include_pilot or not p.pilot) and p.status != ParticipantStatus.WITHDRAWN
        },
        snippets={s.id: s for s in snippets},
        versions={version_id: version for version_id, version in versions.all()},
        lattice=study_lattice(study),
    )


def study_lattice(study: Study) -> Lattice | None:
    """The lattice a plane's learning study's learners move on (None for any other study)."""
    config = study_config(study)
    if not isinstance(config, LearningStudyConfig) or config.workspace().kind == "grid":
        return None
    from legibility.lattice import Lattice

    env = config.env()
    assert isinstance(env, Lattice)
    return env


def study_header(study: Study) -> dict[str, Any]:
    """What an export says of its study (study.json): its slug, kind and config, and for a plane's
    learning study its lattice (resolution, rows, cols), which its learners' paths are points of."""
    lattice = study_lattice(study)
    return {"slug": study.slug, "kind": study.kind, "config": study.config,
            **({} if lattice is None else {"lattice": lattice.describe()})}  # fmt: skip


def export_tables(session: Session, *, slug: str, include_pilot: bool = False) -> dict[str, pd.DataFrame]:
    """Every table of the codebook, one row per record, in the codebook's column order."""
    records = _records(session, get_study(session, slug), include_pilot=include_pilot)
    rows: dict[str, list[list[Any]]] = {
        "conditions": _condition_rows(session, records),
        "runs": _run_rows(session, records),
        "episodes": _episode_rows(session, records),
        "snippets": [_snippet_row(s, records) for s in records.snippets.values()],
        "participants": [_participant_row(p) for p in records.participants.values()],
        "responses": _response_rows(session, records),
        "judgements": _judgement_rows(session, records),
        "feedback": _feedback_rows(session, records),
        "model_versions": _model_version_rows(session, records),
        "questionnaire": _questionnaire_rows(session, records),
        "refusals": [
            [_iso(r.day), r.refusals]
            for r in session.scalars(
                select(RefusalCount).where(RefusalCount.study_id == records.study.id).order_by(RefusalCount.day)
            )
        ],
    }
    _known_answer_counts(rows)
    return {name: _typed(name, pd.DataFrame(rows[name], columns=columns)) for name, columns in TABLES.items()}


def _condition_rows(session: Session, records: _Records) -> list[list[Any]]:
    """Each condition, with its integration form and policy shaping's C (set and estimated)."""
    config = study_config(records.study)
    rows = []
    for c in records.conditions.values():
        form = condition_form(session, c, config=config) if isinstance(config, LearningStudyConfig) else {}
        rows.append([c.name, c.observer, c.runs, form.get("shaping"), form.get("consistency"),
                     form.get("estimated_consistency"), form.get("consistency_guesses")])  # fmt: skip
    return rows


def _typed(table: str, frame: pd.DataFrame) -> pd.DataFrame:
    """The codebook's integer columns as nullable integers: a column with an empty cell (a
    learned query has no run) would otherwise be float, and ``9.0`` joins no version 9."""
    for column in CODEBOOK[table]:
        if column.type == "integer":
            frame[column.name] = frame[column.name].astype("Int64")
    return frame


def _run_rows(session: Session, records: _Records) -> list[list[Any]]:
    withdrawn = withdrawn_updates(session, study_id=records.study.id)
    return [
        [r.id, records.run_condition(r.id), records.conditions[r.condition_id].observer, r.index, r.seed,
         r.status, r.episode, r.step, r.steps_trained, r.final_legibility, r.final_reached,
         json.dumps(records.path(r.final_trajectory)), withdrawn.get(r.id, 0), records.versions.get(r.model_version_id)]
        for r in records.runs.values()
    ]  # fmt: skip


def _episode_rows(session: Session, records: _Records) -> list[list[Any]]:
    episodes = session.scalars(
        select(Episode).join(Run, Run.id == Episode.run_id).where(Run.study_id == records.study.id)
        .order_by(Episode.run_id, Episode.episode)
    )  # fmt: skip
    return [
        [e.run_id, records.run_condition(e.run_id), e.episode, e.length, e.terminated,
         json.dumps(records.path(e.trajectory)), e.greedy_reached, e.greedy_legibility,
         json.dumps(records.path(e.greedy_trajectory))]
        for e in episodes
    ]  # fmt: skip


def _snippet_row(s: Snippet, records: _Records) -> list[Any]:
    # reused_from stays an (always empty) column: the export's columns do not change.
    # A reused prefix is the same snippet; its feedback rows name every run that applied it.
    return [
        s.id, s.kind, s.mode, s.label, s.position, s.run_id, records.snippet_condition(s), s.episode,
        len(s.cells) - 1, json.dumps(records.snippet_cells(s)), json.dumps(s.trajectory) if s.trajectory else None, s.fraction,
        s.target_goal, s.guesses, s.target_guesses, s.status, s.o_hat, None, _iso(s.created_at),
        _iso(s.resolved_at), s.query_score, records.versions.get(s.chosen_by_version_id),
    ]  # fmt: skip


def _participant_row(p: Participant) -> list[Any]:
    return [
        p.public_id, p.status, p.pilot, _iso(p.consented_at), _iso(p.completed_at), p.practice_done,
        p.tasks_done, p.attention_done, p.attention_failed, p.questionnaire_done, json.dumps(sorted(p.goal_order)),
    ]  # fmt: skip


def _response_rows(session: Session, records: _Records) -> list[list[Any]]:
    # Plain rows, not ORM objects: a large study has hundreds of thousands of responses.
    table = Response.__table__
    rows: list[list[Any]] = []
    for resp in session.execute(
        select(table).where(table.c.participant_id.in_(list(records.participants))).order_by(table.c.id)
    ):
        s = records.snippets[resp.snippet_id]
        p = records.participants[resp.participant_id]
        rows.append(
            [resp.response_id, p.public_id, p.pilot, s.id, resp.kind, s.mode, s.run_id,
             records.snippet_condition(s), s.episode, len(s.cells) - 1, resp.goal, resp.shown_index,
             s.target_goal, resp.correct, resp.counted, resp.confidence, resp.response_time_ms, resp.stop_step,
             resp.stop_time_ms, resp.fraction_shown, resp.client_shown_at, resp.client_answered_at, resp.focus_lost,
             _iso(resp.created_at)]
        )  # fmt: skip
    return rows


def _judgement_rows(session: Session, records: _Records) -> list[list[Any]]:
    """One row per answer to a judgement snippet, beside the model's P(target) where it was given."""
    table = Response.__table__
    answers = session.execute(
        select(table).where(table.c.participant_id.in_(list(records.participants)),
                            table.c.kind == SnippetKind.JUDGEMENT).order_by(table.c.id)
    )  # fmt: skip
    config = study_config(records.study)
    workspace = config.workspace()
    model: dict[tuple[int, float | None, tuple[int, ...]], float | None] = {}
    rows: list[list[Any]] = []
    for resp in answers:
        s = records.snippets[resp.snippet_id]
        p = records.participants[resp.participant_id]
        shown = tuple(sorted(p.goal_order))  # the goals this participant saw (shown_goals)
        key = (s.position, resp.fraction_shown, shown)
        if key not in model:  # the model's belief depends on the trajectory, the fraction and the goals seen
            model[key] = None if resp.fraction_shown is None or not s.trajectory else target_probability_at(
                workspace, workspace.read_path(s.trajectory), resp.fraction_shown, shown_goals=shown
            )
        rows.append(
            [p.public_id, p.pilot, s.position, s.label, s.mode, resp.fraction_shown, resp.goal, s.target_goal,
             resp.correct, resp.confidence, resp.response_time_ms, resp.stop_time_ms, model[key], resp.counted]
        )  # fmt: skip
    return rows


def _feedback_rows(session: Session, records: _Records) -> list[list[Any]]:
    table = Feedback.__table__
    feedback = session.execute(
        select(table).join(Run, Run.id == table.c.run_id).where(Run.study_id == records.study.id)
        .order_by(table.c.run_id, table.c.seq)
    )  # fmt: skip
    return [
        [f.run_id, records.run_condition(f.run_id), f.seq, f.episode, f.step, f.o_hat, f.source, f.snippet_id,
         f.guesses, f.withdrawn_guesses]
        for f in feedback
    ]  # fmt: skip


def _model_version_rows(session: Session, records: _Records) -> list[list[Any]]:
    versions = session.scalars(
        select(ModelVersion).where(ModelVersion.condition_id.in_(list(records.conditions)))
        .order_by(ModelVersion.id)
    )  # fmt: skip
    return [
        [records.conditions[v.condition_id].name, v.version, v.family, json.dumps(v.parameters),
         json.dumps(v.intervals), json.dumps(v.held_out), v.log_likelihood, v.n_guesses, v.withdrawn_guesses,
         v.success_rate, v.mean_legibility, v.mean_model_legibility, json.dumps(v.guesses),
         json.dumps(v.target_table), _iso(v.created_at)]
        for v in versions
    ]  # fmt: skip


def _questionnaire_rows(session: Session, records: _Records) -> list[list[Any]]:
    answers = session.scalars(
        select(QuestionnaireAnswer).where(QuestionnaireAnswer.participant_id.in_(list(records.participants)))
    )
    return [[records.participants[a.participant_id].public_id, a.question_id, a.answer] for a in answers]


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
             i.external_session if i else None, p.status, OUTCOMES.get(p.status), p.pilot, p.receipt,
             _iso(p.completed_at)]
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


def from_csv(table: str, text: str) -> pd.DataFrame:
    """A table ``to_csv`` wrote, read back with the codebook's types: integers nullable, numbers
    float, booleans True/False, every other column text (an empty cell None), each formula's
    neutralising apostrophe taken off again. Raises ``ValueError`` naming a missing column."""
    frame = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
    missing = [c.name for c in CODEBOOK[table] if c.name not in frame.columns]
    if missing:
        raise ValueError(f"{table}.csv has no column {missing[0]!r}")
    out = {}
    for column in CODEBOOK[table]:
        cells = frame[column.name]
        if column.type == "integer":
            out[column.name] = pd.array([None if v == "" else int(v) for v in cells], dtype="Int64")
        elif column.type == "number":
            out[column.name] = pd.to_numeric(cells.replace("", None), errors="raise").astype(float)
        elif column.type == "boolean":
            out[column.name] = cells.map({"True": True, "False": False, "": None}).astype(object)
        else:
            out[column.name] = cells.map(_text_cell).astype(object)
    return pd.DataFrame(out, columns=TABLES[table])


def _text_cell(value: str) -> str | None:
    """A text cell as written before ``neutralise_formula`` (empty: None)."""
    if value == "":
        return None
    return value[1:] if value.startswith("'") and value[1:].startswith(FORMULA_STARTS) else value


def export_zip(session: Session, *, slug: str, include_pilot: bool = False) -> bytes:
    study = get_study(session, slug)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(
            "study.json",
            json.dumps(study_header(study), indent=2),
        )
        for name, frame in export_tables(session, slug=slug, include_pilot=include_pilot).items():
            archive.writestr(f"{name}.csv", to_csv(frame))
        archive.writestr("codebook.csv", to_csv(codebook_table()))
    return buffer.getvalue()


def export_json(session: Session, *, slug: str, include_pilot: bool = False) -> dict[str, Any]:
    study: Study = get_study(session, slug)
    tables = export_tables(session, slug=slug, include_pilot=include_pilot)
    return {
        "study": study_header(study),
        **{name: json.loads(frame.to_json(orient="records")) for name, frame in tables.items()},
        "codebook": json.loads(codebook_table().to_json(orient="records")),
    }
