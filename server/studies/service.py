"""What experimenters do: create, list, pause and resume studies, and watch progress."""

from __future__ import annotations

import hashlib
import json
import re
import secrets
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from legibility.colours import condition_colours as legibility_condition_colours
from legibility.environment import N_ACTIONS
from legibility.frontier import standing
from legibility.observers import ObserverName
from legibility.workspace import GridWorkspace, Workspace
from server.db import Database
from server.enums import ParticipantStatus, RunStatus, SnippetKind, SnippetMode, StudyKind, StudyState
from server.errors import ApiError, not_found
from server.limits import STUDY_BYTES_PER_TRANSACTION
from server.models import (
    Condition,
    Episode,
    Feedback,
    Participant,
    RefusalCount,
    Response,
    Run,
    Snippet,
    Study,
)
from server.runs.consistency import condition_form
from server.runs.learned import learned_progress
from server.runs.service import (
    NewRun,
    build_learners,
    create_runs,
    prefix_key,
    store_new_runs,
    withdrawn_updates,
)
from server.studies.configs_schema import (
    SLUG_PATTERN,
    JudgementStudyConfig,
    LearningStudyConfig,
    StudyBase,
    study_config,
)
from server.studies.warnings import design_warnings

SLUG = re.compile(SLUG_PATTERN)



def get_study(session: Session, slug: str) -> Study:
    if not SLUG.fullmatch(slug):  # no study has such a slug (and NUL cannot reach PostgreSQL)
        raise not_found(f"study {slug[:80]!r}")
    study = session.scalars(select(Study).where(Study.slug == slug)).first()
    if study is None:
        raise not_found(f"study {slug!r}")
    return study


def participant_of(session: Session, *, slug: str, public_id: str) -> Participant:
    """A participant of the study by their public id (404 if the study has none such)."""
    study = get_study(session, slug)
    participant = session.scalars(
        select(Participant).where(Participant.study_id == study.id, Participant.public_id == public_id)
    ).first()
    if participant is None:
        raise not_found(f"participant {public_id!r}")
    return participant


def public_view(session: Session, slug: str) -> dict[str, Any]:
    """What a participant sees before joining: title, consent and instructions."""
    study = get_study(session, slug)
    config = study_config(study)
    return {
        "slug": study.slug,
        "kind": study.kind,
        "title": config.title,
        "status": study.status,
        "consent_text": config.consent_text,
        "instructions_text": config.instructions_text,
        "tasks_per_participant": config.tasks_per_participant,
        "practice": len(config.practice),
        "ask_confidence": config.ask_confidence,
        "mode": getattr(config, "mode", SnippetMode.PREFIX),
        "no_consent_url": config.no_consent_url,
        "animation_step_ms": config.animation_step_ms,
        "animation_speed": config.animation_speed,
        "external_id_required": config.external_id_required,
    }


def prepare_study(config: LearningStudyConfig | JudgementStudyConfig) -> list[list[NewRun]] | None:
    """What creating the study computes (a learning study's learners: seconds for a big grid),
    computed before its transaction, so that no participant waits on it; None for a judgement study."""
    if not isinstance(config, LearningStudyConfig):
        return None
    problem = config.size_problem()
    if problem:
        raise ApiError(422, "invalid_request", problem)
    return build_learners(config)


def create_study(
    session: Session,
    *,
    config: LearningStudyConfig | JudgementStudyConfig,
    now: datetime,
    prepared: list[list[NewRun]] | None = None,
    status: StudyState = StudyState.ACTIVE,
    completion_code: str | None = None,
) -> Study:
    """The study and everything it starts with, stored; ``prepared``: ``prepare_study``'s (computed
    here if not given); ``completion_code``: the one to keep when the config gives none (else drawn)."""
    _refuse_unservable(session, config)
    # a judgement study's trajectories are read first: one from an unknown study is refused
    # before anything is written
    judgement_paths = _judgement_paths(session, config) if isinstance(config, JudgementStudyConfig) else []
    study = Study(
        slug=config.slug,
        kind=config.kind,
        config=config.model_dump(mode="json"),
        pilot=config.pilot,
        exclusive_group=config.exclusive_group,
        completion_code=config.completion_code or completion_code or secrets.token_hex(4).upper(),
        status=status,
        created_at=now,
    )
    session.add(study)
    session.flush()
    _add_known_answer_snippets(session, study, config=config, now=now)
    if isinstance(config, LearningStudyConfig):
        create_runs(session, study=study, config=config, learners=prepared)
    else:
        _add_judgement_snippets(session, study, config=config, paths=judgement_paths, now=now)
    session.flush()
    return study


def create_study_in_parts(
    db: Database,
    *,
    config: LearningStudyConfig | JudgementStudyConfig,
    now: datetime,
    status: StudyState = StudyState.ACTIVE,
) -> dict[str, Any]:
    """Create a study as the admin route does: its learners computed before any transaction
    (``prepare_study``), and a big learning study's runs stored a few megabytes of learner
    state a transaction (``STUDY_BYTES_PER_TRANSACTION``), so that no participant's request
    waits long on the write lock. Meanwhile the study is paused (a join is told to retry
    later), and if anything fails it is deleted again. ``status``: active, or draft (``POST
    /studies?draft=true``)."""
    prepared = prepare_study(config)
    total = sum(len(state) for runs in prepared or [] for _, state in runs)
    if prepared is None or not isinstance(config, LearningStudyConfig) or total <= STUDY_BYTES_PER_TRANSACTION:
        with db.transaction() as session:
            study = create_study(session, config=config, now=now, prepared=prepared, status=status)
            return {**_created(study), "warnings": design_warnings(session, study=study, config=config)}
    with db.transaction() as session:
        study = create_study(session, config=config, now=now, prepared=[[] for _ in prepared])
        study.status = StudyState.PAUSED
        study_id, answer = study.id, _created(study)
        conditions = [c.id for c in study.conditions]
    try:
        for condition, runs in zip(conditions, prepared, strict=True):
            part: list[tuple[int, NewRun]] = []
            size = 0
            for index, new_run in enumerate(runs):
                part.append((index, new_run))
                size += len(new_run.state)
                if size >= STUDY_BYTES_PER_TRANSACTION or index == len(runs) - 1:
                    with db.transaction() as session:
                        store_new_runs(session, study_id=study_id, config=config, condition=condition,
                                       runs=part, now=now)  # fmt: skip
                    # each part copied out of SQLite's write-ahead log at once, without the write
                    # lock: else the commit that takes the log past its automatic threshold copies
                    # it all (~80 MB for a 100 x 100 grid's 200 runs) while every writer waits
                    db.checkpoint()
                    part, size = [], 0
        with db.transaction() as session:
            session.execute(update(Study).where(Study.id == study_id).values(status=status))
    except BaseException:
        with db.transaction() as session:  # its conditions, runs and snippets go with it
            session.execute(delete(Study).where(Study.id == study_id))
        raise
    answer["status"] = status
    answer["warnings"] = design_warnings(None, study=None, config=config)
    return answer


def _created(study: Study) -> dict[str, Any]:
    return {"slug": study.slug, "kind": study.kind, "status": study.status, "completion_code": study.completion_code}


def _refuse_unservable(session: Session, config: LearningStudyConfig | JudgementStudyConfig) -> None:
    # Limits on what the server trains (stored simulation results are not trained here).
    problem = config.size_problem() if isinstance(config, LearningStudyConfig) else None
    if problem:
        raise ApiError(422, "invalid_request", problem)
    if session.scalar(select(func.count()).select_from(Study).where(Study.slug == config.slug)):
        raise ApiError(409, "slug_taken", f"slug: a study {config.slug!r} exists already")


def _judgement_paths(session: Session, config: JudgementStudyConfig) -> list[tuple[str, list[list[Any]]]]:
    """The labelled trajectories people judge: the config's, then a learning study's final ones."""
    paths: list[tuple[str, list[list[Any]]]] = [
        (t.label or f"trajectory {i}", list(t.path)) for i, t in enumerate(config.trajectories)
    ]
    if config.from_study is not None:
        paths += _paths_from_learning_study(session, config)
    return paths


def _add_known_answer_snippets(
    session: Session, study: Study, *, config: LearningStudyConfig | JudgementStudyConfig, now: datetime
) -> None:
    """Practice and attention items: snippets whose answer is known, never resolved."""
    env = config.workspace()
    known = ((SnippetKind.PRACTICE, config.practice), (SnippetKind.ATTENTION, _attention_items(config)))
    for kind, items in known:
        for position, item in enumerate(items):
            cells = env.path_json(env.read_path(item.path))
            session.add(
                Snippet(
                    study_id=study.id, kind=kind, position=position, cells=cells,
                    prefix_key=snippet_key(env, cells), target_goal=item.goal, guesses_needed=0,
                    created_at=now,
                )
            )  # fmt: skip


def snippet_key(env: Workspace[Any], cells: list[Any]) -> str:
    """A snippet's ``prefix_key``: a grid's is the learners' (``prefix_key``, for reusing
    guesses); another workspace's the SHA-256 of the workspace and the points."""
    if isinstance(env, GridWorkspace):
        return prefix_key(env.env, cells)
    text = json.dumps([env.to_dict(), cells], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _add_judgement_snippets(
    session: Session,
    study: Study,
    *,
    config: JudgementStudyConfig,
    paths: list[tuple[str, list[list[Any]]]],
    now: datetime,
) -> None:
    """Each trajectory's prefixes at the prefix fractions (the whole path in stop mode), each
    with the fraction of the trajectory it shows (stop mode: the part its task plays)."""
    env = config.workspace()
    for position, (label, raw) in enumerate(paths):
        path = env.read_path(raw)
        if config.mode == SnippetMode.STOP:  # the whole path, of which its task plays all but the arrival
            whole = env.duration(path)
            shown = [(env.duration(env.played(path)) / whole if whole else 1.0, path)]
        else:
            shown = env.prefixes(path, config.prefix_fractions)
        for fraction, prefix in shown:
            cells = env.path_json(prefix)
            session.add(
                Snippet(
                    study_id=study.id, kind=SnippetKind.JUDGEMENT, mode=config.mode, label=label,
                    position=position, step=len(cells) - 1, fraction=fraction, cells=cells,
                    trajectory=env.path_json(path), prefix_key=snippet_key(env, cells),
                    target_goal=env.target, guesses_needed=0, created_at=now,
                )
            )  # fmt: skip


def _attention_items(config: StudyBase) -> list[Any]:
    return config.attention_checks.items if config.attention_checks else []


def _judged_path(env: Any, cells: list[list[int]]) -> list[list[Any]]:
    """A learned trajectory as a judgement study shows it: its cells on a grid; on a plane, its
    lattice cells' centres, a blocked move (which lasts no time) left out."""
    if env.n_actions == N_ACTIONS:
        return cells
    points = env.points_of_cells(cells)
    return [p for i, p in enumerate(points) if i == 0 or p != points[i - 1]]


def _environment_name(environment: str | dict[str, Any]) -> str:
    if isinstance(environment, str):
        return f"the preset {environment!r}"
    return f"the {environment.get('kind', 'grid')} {environment.get('name', 'custom')!r}"


def _other_environment(config: JudgementStudyConfig, *, source: StudyBase) -> str:
    """Why a from_study's trajectories do not fit: the two environments, and what was assumed."""
    mine = _environment_name(config.environment)
    if "environment" not in config.model_fields_set:
        mine += " (no environment was given: the default is 'env1')"
    return (f"from_study.study: {config.from_study.study if config.from_study else ''!r} learned on "
            f"{_environment_name(source.environment)}, this study is on {mine}: set environment to the "
            "learning study's")  # fmt: skip


def _paths_from_learning_study(
    session: Session, config: JudgementStudyConfig
) -> list[tuple[str, list[list[Any]]]]:
    source = config.from_study
    assert source is not None
    study = session.scalars(select(Study).where(Study.slug == source.study)).first()
    if study is None or study.kind not in (StudyKind.LEARNING, StudyKind.SIMULATION):
        raise ApiError(422, "invalid_request", f"from_study.study: no learning study {source.study!r}")
    if study_config(study).workspace() != config.workspace():
        raise ApiError(422, "invalid_request", _other_environment(config, source=study_config(study)))
    out: list[tuple[str, list[list[Any]]]] = []
    env = study_config(study).env()
    for condition in study.conditions:
        runs = session.scalars(
            select(Run)
            .where(Run.condition_id == condition.id, Run.status == RunStatus.DONE, Run.final_reached.is_(True))
            .order_by(Run.final_legibility.desc(), Run.index)
        ).all()
        picked = list(runs[: source.best]) + [
            r for r in runs[::-1][: source.worst] if r not in runs[: source.best]
        ]
        for run in picked:
            assert run.final_trajectory is not None
            out.append((f"{study.slug}/{condition.name}/run {run.index}", _judged_path(env, run.final_trajectory)))
    if not out:
        raise ApiError(422, "invalid_request", f"from_study.study: {source.study!r} has no finished runs yet")
    return out


def set_status(session: Session, *, slug: str, status: StudyState) -> dict[str, Any]:
    study = get_study(session, slug)
    if study.status == StudyState.DRAFT:
        raise ApiError(409, "not_launched", "the study is a draft: launch it first (POST .../launch)")
    study.status = status
    return {"slug": study.slug, "status": study.status}


def participant_counts(session: Session, study_ids: list[int]) -> dict[int, dict[str, Any]]:
    """The one definition of a study's participant counts, for the list and the study page.

    ``joined``: everyone who consented and got a token, whatever became of them (the sum of
    ``by_status``: active, completed, excluded, withdrawn). ``declined``: consent refusals,
    which store nothing else and are not participants. ``pilots``: of those joined, the pilot
    participants (preview links, bots), whom the export leaves out. ``screened_out``: the
    participants, pilots aside, whom the attention checks excluded (payments.csv's screened_out).
    """
    out: dict[int, dict[str, Any]] = {
        i: {"joined": 0, "declined": 0, "pilots": 0, "screened_out": 0, "by_status": {}} for i in study_ids
    }
    for study_id, status, pilot, n in session.execute(
        select(Participant.study_id, Participant.status, Participant.pilot, func.count())
        .where(Participant.study_id.in_(study_ids))
        .group_by(Participant.study_id, Participant.status, Participant.pilot)
    ).all():
        by_status = out[study_id]["by_status"]
        by_status[status] = by_status.get(status, 0) + n
        out[study_id]["joined"] += n
        out[study_id]["pilots"] += n if pilot else 0
        out[study_id]["screened_out"] += n if status == ParticipantStatus.EXCLUDED and not pilot else 0
    for study_id, n in session.execute(
        select(RefusalCount.study_id, func.sum(RefusalCount.refusals))
        .where(RefusalCount.study_id.in_(study_ids))
        .group_by(RefusalCount.study_id)
    ).all():
        out[study_id]["declined"] = int(n or 0)
    return out


def condition_colours(conditions: list[Condition]) -> dict[int, str]:
    """Each condition's colour, by ``legibility.colours.condition_colours``'s rule."""
    by_name = legibility_condition_colours([(c.name, c.observer) for c in conditions])
    return {c.id: by_name[c.name] for c in conditions}


def list_studies(session: Session) -> list[dict[str, Any]]:
    studies = session.scalars(select(Study).order_by(Study.id)).all()
    counts = participant_counts(session, [s.id for s in studies])
    return [
        {
            "slug": s.slug,
            "kind": s.kind,
            "title": s.config.get("title"),
            "status": s.status,
            "pilot": s.pilot,
            "participants": counts[s.id]["joined"],
            "declined": counts[s.id]["declined"],
            "pilots": counts[s.id]["pilots"],
            "screened_out": counts[s.id]["screened_out"],
            "created_at": s.created_at.isoformat(),
        }
        for s in studies
    ]


def progress(session: Session, *, slug: str, now: datetime) -> dict[str, Any]:
    """Live progress: participants, snippets, per-run learning state and curves."""
    study = get_study(session, slug)
    counts = participant_counts(session, [study.id])[study.id]
    snippets = dict(
        session.execute(
            select(Snippet.status, func.count())
            .where(Snippet.study_id == study.id, Snippet.kind.in_((SnippetKind.LEARNING, SnippetKind.JUDGEMENT)))
            .group_by(Snippet.status)
        ).all()
    )  # fmt: skip
    responses_q = (
        select(func.count()).select_from(Response).join(Participant).where(Participant.study_id == study.id)
    )
    recent = session.scalar(responses_q.where(Response.created_at >= now - timedelta(minutes=5))) or 0
    out: dict[str, Any] = {
        "slug": study.slug,
        "kind": study.kind,
        "status": study.status,
        "pilot": study.pilot,
        "completion_code": study.completion_code,
        "participants": counts["by_status"],
        "joined": counts["joined"],
        "pilots": counts["pilots"],
        "refusals": counts["declined"],
        "snippets": snippets,
        "responses": session.scalar(responses_q) or 0,
        "answers_per_minute": recent / 5.0,
        "recent_answers": _recent_answers(session, study),
    }
    if study.kind in (StudyKind.LEARNING, StudyKind.SIMULATION):
        out["runs"], out["conditions"] = _runs_progress(session, study)
    return out


def _recent_answers(session: Session, study: Study, *, limit: int = 10) -> list[dict[str, Any]]:
    rows = session.execute(
        select(Response.created_at, Participant.public_id, Participant.pilot, Response.kind, Response.correct, Snippet.step)
        .join(Participant, Participant.id == Response.participant_id)
        .join(Snippet, Snippet.id == Response.snippet_id)
        .where(Participant.study_id == study.id)
        .order_by(Response.id.desc())
        .limit(limit)
    ).all()
    return [
        {"at": at.isoformat(), "participant": pid, "pilot": pilot, "kind": kind, "correct": correct, "prefix_steps": step}
        for at, pid, pilot, kind, correct, step in rows
    ]


def _runs_progress(session: Session, study: Study) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Each run's state and learning curve, and each condition's mean curve and feedback split."""
    conditions = {c.id: c for c in study.conditions}
    colours = condition_colours(list(conditions.values()))
    sources = _feedback_sources(session, study)
    withdrawn = withdrawn_updates(session, study_id=study.id)
    curves = _learning_curves(session, study)
    config = study_config(study)
    env = config.env()
    runs = []
    totals: dict[int, list[int]] = {}
    for run in session.scalars(
        select(Run).where(Run.study_id == study.id).order_by(Run.condition_id, Run.index)
    ):
        human, model = sources.get((run.id, True), 0), sources.get((run.id, False), 0)
        condition = conditions[run.condition_id]
        runs.append(
            {
                "run": run.id, "condition": condition.name, "observer": condition.observer,
                "colour": colours[run.condition_id], "index": run.index, "status": run.status,
                "episode": run.episode, "step": run.step, "steps_trained": run.steps_trained,
                "human_feedback": human, "model_feedback": model, "withdrawn_updates": withdrawn.get(run.id, 0),
                "learning_curve": curves.get(run.id, []), "final_legibility": run.final_legibility,
                "final_reached": run.final_reached,
                # where the learned trajectory stands against the frontier (legibility.frontier)
                **_final_standing(env, run.final_trajectory),
            }
        )  # fmt: skip
        total = totals.setdefault(run.condition_id, [0, 0])
        total[0] += human
        total[1] += model
    summary = [
        _condition_summary(
            session, condition, config=config, colour=colours[cid], runs=runs, feedback=totals.get(cid, [0, 0])
        )
        for cid, condition in conditions.items()
    ]
    return runs, summary


def _feedback_sources(session: Session, study: Study) -> dict[tuple[int, bool], int]:
    """Feedback rows per (run, given by people?)."""
    sources: dict[tuple[int, bool], int] = {}
    for run_id, source, n in session.execute(
        select(Feedback.run_id, Feedback.source, func.count())
        .join(Run, Run.id == Feedback.run_id)
        .where(Run.study_id == study.id)
        .group_by(Feedback.run_id, Feedback.source)
    ).all():
        key = (run_id, source == "participant")
        sources[key] = sources.get(key, 0) + n
    return sources


def _learning_curves(session: Session, study: Study) -> dict[int, list[float | None]]:
    """Per run: the greedy trajectory's legibility after each episode."""
    curves: dict[int, list[float | None]] = {}
    for run_id, legibility in session.execute(
        select(Episode.run_id, Episode.greedy_legibility)
        .join(Run, Run.id == Episode.run_id)
        .where(Run.study_id == study.id)
        .order_by(Episode.run_id, Episode.episode)
    ).all():
        curves.setdefault(run_id, []).append(legibility)
    return curves


def _condition_summary(
    session: Session,
    condition: Condition,
    *,
    config: LearningStudyConfig | JudgementStudyConfig,
    colour: str,
    runs: list[dict[str, Any]],
    feedback: list[int],
) -> dict[str, Any]:
    """A condition's mean learning curve over its runs, and the share of the model's answers
    in a human condition's feedback (``feedback``: people's and the fallback's counts)."""
    human, model = feedback
    learned = isinstance(config, LearningStudyConfig) and condition.observer == ObserverName.HUMAN
    return {
        "condition": condition.name,
        "observer": condition.observer,
        "colour": colour,
        "learning_curve": mean_curve([r["learning_curve"] for r in runs if r["condition"] == condition.name]),
        "runs": condition.runs,
        "fallback_share": (model / (human + model)) if condition.observer == ObserverName.HUMAN and human + model else None,
        # the integration form, and policy shaping's C (set, and estimated from people's guesses)
        **(condition_form(session, condition, config=config) if isinstance(config, LearningStudyConfig) else {}),
        **(learned_progress(session, condition=condition, config=config) if learned and isinstance(config, LearningStudyConfig) else {}),
    }


def _final_standing(env: Any, trajectory: list[list[int]] | None) -> dict[str, Any]:
    if not trajectory:
        return {"final_length": None, "final_frontier_gap": None}
    if env.n_actions != N_ACTIONS:  # a plane's lattice: the polyline's length, against the best lattice path
        from legibility.lattice import lattice_trajectory_standing

        cells = [env.index((row, col)) for row, col in trajectory]
        reached = cells[-1] == env.target_index
        length, _, _, gap = lattice_trajectory_standing(env, cells, reached=reached)
        return {"final_length": length, "final_frontier_gap": gap if reached else None}
    stand = standing(env, [(row, col) for row, col in trajectory])
    return {"final_length": stand["length"], "final_frontier_gap": stand["frontier_gap"]}


def mean_curve(curves: list[list[float | None]]) -> list[dict[str, Any]]:
    """Per episode: the mean greedy legibility over the runs whose greedy rollout reached
    the target after that episode, and how many they are (n); episodes with n = 0 are left out."""
    out = []
    for episode in range(max((len(c) for c in curves), default=0)):
        values = [v for c in curves if episode < len(c) and (v := c[episode]) is not None]
        if values:
            out.append(
                {"episode": episode, "mean": sum(values) / len(values), "n": len(values), "runs": len(curves)}
            )
    return out


def run_detail(session: Session, *, slug: str, run_id: int) -> dict[str, Any]:
    """One run with its current greedy trajectory (for the dashboard)."""
    from legibility.learner import StepLearner

    study = get_study(session, slug)
    run = session.get(Run, run_id)
    if run is None or run.study_id != study.id:
        raise not_found(f"run {run_id}")
    condition = session.get(Condition, run.condition_id)
    if study.kind == StudyKind.SIMULATION:  # stored results only: no learner state to restore
        return {
            "run": run.id, "condition": condition.name if condition else None, "index": run.index,
            "status": run.status, "episode": run.episode, "step": run.step,
            "environment": study_config(study).env().to_dict(), "greedy_trajectory": run.final_trajectory,
            "greedy_reached": run.final_reached, "greedy_legibility": run.final_legibility,
            "current_trajectory": [],
        }  # fmt: skip
    learner = StepLearner.from_json(run.state)
    rollout = learner.greedy()
    env = learner.env
    # on a plane's lattice: the plane as a page draws it, and the paths as the cells' centres
    greedy = [env.index(c) for c in rollout.cells]
    return {
        "run": run.id,
        "condition": condition.name if condition else None,
        "index": run.index,
        "status": run.status,
        "episode": run.episode,
        "step": run.step,
        "environment": {**env.plane.shown(), **env.plane.drawing(), "lattice": env.describe()}  # type: ignore[attr-defined]
        if env.n_actions != N_ACTIONS else env.to_dict(),
        "greedy_trajectory": env.trajectory(greedy),
        "greedy_reached": rollout.reached,
        "greedy_legibility": rollout.legibility,
        "current_trajectory": env.trajectory(learner.trajectory),
    }
