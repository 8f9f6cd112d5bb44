"""The study builder's routes (``/admin/builder``) and the judgement panel of the dashboard.

Behind the admin token, and none of them stores anything:

- ``POST /admin/builder/validate``: a study config checked exactly as ``POST /admin/studies``
  checks it (the same pydantic model, so the same 422 body), without creating the study;
  what creation would still refuse or what looks unintended comes back as warnings.
- ``POST /admin/builder/score``: a path's legibility and P(g* | prefix) at each point, on a grid
  or a plane, the numbers of ``legibility score --json``.
- ``POST /admin/builder/trajectories``: a judgement config with trajectories read from JSON or
  CSV files, checked as ``validate`` checks a config.
- ``POST /admin/builder/frontier``: the most legible path of each length, as ``legibility frontier --json``.
- ``GET /admin/studies/{slug}/judgement``: a judgement study's guesses per trajectory and
  prefix, people's share naming the target beside the model's P(g* | prefix).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Body
from fastapi.exceptions import RequestValidationError
from pydantic import Field
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from legibility.environment import PRESETS, Environment, IllegalPath, InvalidEnvironment
from legibility.frontier import frontier, shortest_length
from legibility.inference import sampled_legibility
from legibility.plane import IllegalSegment
from legibility.workspace import GridWorkspace, Workspace, cached_workspace, shown_target_probability
from server.api import Answer, Strict, errors
from server.dependencies import AdminDep, DatabaseDep
from server.enums import ParticipantStatus, SnippetKind
from server.errors import ApiError
from server.limits import MAX_CELL_GOALS, MAX_GOALS, MAX_PATH_CELLS
from server.models import Participant, Response, Snippet, Study
from server.participants.identity import goal_set_key
from server.studies.configs_schema import (
    JudgementStudyConfig,
    LearningStudyConfig,
    PathList,
    StudyConfig,
    study_config,
)
from server.studies.service import get_study
from server.studies.trajectories import TrajectoryImportError, with_trajectories
from server.studies.warnings import design_warnings

router = APIRouter(prefix="/api/v1/admin", tags=["builder"])

#: Lengths past the shortest that the frontier route computes at most (as ``legibility frontier``).
MAX_FRONTIER_EXTRA = 200


# ------------------------------------------------------------------ bodies and answers
class Note(Answer):
    field: str
    message: str


class Validated(Answer):
    ok: bool
    warnings: list[Note]


class ScoreRequest(Strict):
    environment: str | dict[str, Any] = Field(description="A preset name (env1..env5), a grid or a plane object.")
    path: PathList = Field(
        min_length=1, max_length=MAX_PATH_CELLS,
        description="From the start: cells [row, col] on a grid, points [x, y] (or [x, y, t]) on a plane.",
    )  # fmt: skip


class Score(Answer):
    env: str
    legibility: float | None
    target_probability: list[float | None]
    goal_probabilities: list[list[float | None]]
    length: int | float = Field(description="Steps on a grid; the path's length on a plane.")
    path: list[list[int] | list[float]]


class FrontierRequest(Strict):
    environment: str | dict[str, Any] = Field(description="A preset name (env1..env5) or an environment object.")
    extra: int = Field(6, ge=0, le=MAX_FRONTIER_EXTRA, description="Lengths from the shortest to the shortest + extra.")


class FrontierAnswer(Answer):
    env: str
    environment: dict[str, Any] = Field(description="The environment as an object (a preset's too).")
    shortest: int
    frontier: list[dict[str, Any]]


class JudgementPrefix(Answer):
    prefix_length: int | float = Field(description="How long the prefix is: steps on a grid, its length (or last time) on a plane.")
    fraction: float = Field(description="The fraction of the trajectory's duration it shows.")
    guesses: int
    target_guesses: int
    human_p_target: float | None = Field(description="People's share naming the target (None before any guess).")
    model_p_target: float = Field(description="The model's P(g* | prefix) at the prefix's last point.")
    mean_stop_step: float | None = None
    mean_fraction_shown: float | None = Field(None, description="Stop mode: where people stopped, on average.")


class JudgementTrajectory(Answer):
    position: int
    label: str | None
    length: int | float = Field(description="Steps on a grid; the length (or last time) on a plane.")
    path: list[list[int] | list[float]]
    model_legibility: float
    human_legibility: float | None
    model_legibility_same_points: float | None
    prefixes: list[JudgementPrefix]


class JudgementProgress(Answer):
    slug: str
    mode: str
    target: int
    participant_quota: int
    joined: int = Field(description="Participants who consented, pilot participants aside.")
    completed: int = Field(description="Of those, how many completed.")
    pilots: int = Field(description="Pilot participants (preview links, bots): left out of the panel, as of the export.")
    guesses_target: int = Field(description="Guesses each prefix gets when the quota is full.")
    excluded_guesses: int = Field(description="Guesses of participants the attention checks excluded (left out).")
    trajectories: list[JudgementTrajectory]


class TrajectoryFile(Strict):
    name: str = Field(min_length=1, max_length=200, description="The file's name: a .csv is read as CSV, else JSON.")
    text: str = Field(max_length=4 * 1024 * 1024)


class TrajectoryImport(Strict):
    config: dict[str, Any] = Field(description="A judgement study's config (its trajectories are replaced).")
    files: list[TrajectoryFile] = Field(min_length=1, max_length=500)
    append: bool = Field(False, description="Add the files' trajectories after the config's own.")


class ImportedTrajectories(Answer):
    config: dict[str, Any] = Field(description="The config with the files' trajectories, valid.")
    trajectories: int
    warnings: list[Note]


# ------------------------------------------------------------------ helpers
def _refuse(field: str, message: str) -> ApiError:
    """A 422 in the shape of the app's validation errors (one field)."""
    return ApiError(422, "invalid_request", f"{field}: {message}", errors=[{"field": field, "message": message}])


def environment_of(value: str | dict[str, Any]) -> Environment:
    """The environment of a builder request, checked as a study config's is."""
    if isinstance(value, str):
        if value not in PRESETS:
            raise _refuse("environment", f"unknown preset {value!r}; presets are {', '.join(PRESETS)}")
        return PRESETS[value]
    goals = value.get("goals")
    if isinstance(goals, list) and len(goals) > MAX_GOALS:
        raise _refuse("environment.goals", f"{len(goals)} goals; a study has at most {MAX_GOALS} goals")
    try:
        env = Environment.from_dict(value)
    except InvalidEnvironment as exc:
        raise _refuse(f"environment.{exc.field}", exc.message) from None
    if env.n_cells * env.n_goals > MAX_CELL_GOALS:
        raise _refuse(
            "environment.goals",
            f"{env.n_cells} cells x {env.n_goals} goals = {env.n_cells * env.n_goals}; at most {MAX_CELL_GOALS}",
        )
    return env


def workspace_of(value: str | dict[str, Any]) -> Workspace[Any]:
    """The workspace of a builder request, grid or plane, checked as a study config's is."""
    if isinstance(value, str):
        return GridWorkspace(environment_of(value))
    if value.get("kind", "grid") == "grid":
        return GridWorkspace(environment_of({k: v for k, v in value.items() if k != "kind"}))
    try:
        return cached_workspace(value)  # a plane's own rules and caps (legibility.plane)
    except InvalidEnvironment as exc:
        raise _refuse(f"environment.{exc.field}", exc.message) from None


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _warnings(config: LearningStudyConfig | JudgementStudyConfig, *, taken: bool) -> list[dict[str, str]]:
    out = []
    if taken:
        out.append({"field": "slug", "message": f"a study {config.slug!r} exists already (only its draft can be replaced)"})
    env = config.workspace()
    if isinstance(config, JudgementStudyConfig):
        goal = env.drawing()["goals"][env.target]
        for i, item in enumerate(config.trajectories):
            if [float(v) for v in item.path[-1][:2]] != [float(v) for v in goal]:
                out.append({"field": f"trajectories[{i}].path",
                            "message": f"ends at {list(item.path[-1])}, not at the target {goal}"})  # fmt: skip
        if config.from_study is not None:
            out.append({"field": "from_study", "message": "its trajectories are read (and checked) when the study is saved"})
    if not config.completion_url:
        out.append({"field": "completion_url", "message": "none: participants are not sent back to a platform when done"})
    # what creating it would warn about: fewer tasks than asked, checks never shown or never
    # excluding, the template's places left in a text
    for line in design_warnings(None, study=None, config=config):
        field, _, message = line.partition(": ")
        out.append({"field": field, "message": message})
    return out


# ------------------------------------------------------------------ routes
@router.post("/builder/validate", response_model=Validated, responses=errors(400, 401))
def validate(config: Annotated[StudyConfig, Body()], *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """Check a study config as creating it would, without storing it (a 422 names each invalid
    field, as ``POST /admin/studies`` does); warnings name what looks unintended."""
    problem = config.size_problem() if isinstance(config, LearningStudyConfig) else None
    if problem:  # as creating the study refuses it
        raise ApiError(422, "invalid_request", problem)
    with db.read() as session:
        taken = bool(session.scalar(select(func.count()).select_from(Study).where(Study.slug == config.slug)))
    return {"ok": True, "warnings": _warnings(config, taken=taken)}


@router.post("/builder/trajectories", response_model=ImportedTrajectories, responses=errors(400, 401))
def import_trajectories(body: TrajectoryImport, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """A judgement study's config with trajectories read from JSON or CSV files (x, y and
    optionally t), checked as ``POST /admin/builder/validate`` checks a config: a refusal names
    the file (``files[i]``: where in it), or the trajectory and its first bad point or segment."""
    try:
        config, checked = with_trajectories(body.config, [(f.name, f.text) for f in body.files], append=body.append)
    except TrajectoryImportError as exc:
        if exc.errors:  # the config's own fields, named as the validation route names them
            raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors]) from None
        raise _refuse(exc.field, str(exc)) from None
    with db.read() as session:
        taken = bool(session.scalar(select(func.count()).select_from(Study).where(Study.slug == checked.slug)))
    return {"config": config, "trajectories": len(checked.trajectories), "warnings": _warnings(checked, taken=taken)}


@router.post("/builder/score", response_model=Score, responses=errors(400, 401))
def score(body: ScoreRequest, _: AdminDep) -> dict[str, Any]:
    """A path's legibility and P(g* | prefix) at each point, on a grid or a plane: ``legibility
    score --json``'s numbers, with every goal's probability and the path read back."""
    env = workspace_of(body.environment)
    try:
        path = env.read_path(body.path)
    except IllegalPath as exc:
        field, _sep, message = str(exc).partition(": ")
        if isinstance(exc, IllegalSegment):  # "segment i crosses ...": segment i ends at path[i]
            field, message = f"path[{exc.index}]", str(exc)
        raise _refuse(field, message) from None
    scored = env.score(path)  # every goal's P at each point, computed once
    return {
        "env": env.name,
        "legibility": _finite(scored["legibility"]),
        "target_probability": [_finite(p) for p in scored["target_probability"]],
        "goal_probabilities": [[_finite(p) for p in row] for row in scored["goal_probabilities"]],
        "length": scored["length"],
        "path": env.path_json(path),
    }


@router.post("/builder/frontier", response_model=FrontierAnswer, responses=errors(400, 401))
def frontier_route(body: FrontierRequest, _: AdminDep) -> dict[str, Any]:
    """The most legible path of each length, from the shortest on: ``legibility frontier --json``'s answer."""
    env = environment_of(body.environment)
    points = [p.to_dict() for p in frontier(env, extra=body.extra)]
    for p in points:
        if isinstance(p["legibility"], float):
            p["legibility"] = _finite(p["legibility"])
    return {"env": env.name, "environment": env.to_dict(), "shortest": shortest_length(env), "frontier": points}


@router.get("/studies/{slug}/judgement", response_model=JudgementProgress, responses=errors(401, 404, 409))
def judgement_progress(slug: str, *, db: DatabaseDep, _: AdminDep) -> dict[str, Any]:
    """A judgement study's guesses per trajectory and prefix (participants the attention checks
    excluded are left out), people's share naming the target beside the model's P(g* | prefix),
    and each trajectory's legibility from people's curve beside the model's."""
    with db.read() as session:
        return judgement_panel(session, slug=slug)


#: A judgement snippet's tally: guesses, those naming the target, the mean stop step and the
#: mean fraction shown (stop mode).
Tally = tuple[int, int, float | None, float | None]


def judgement_panel(session: Session, *, slug: str) -> dict[str, Any]:
    """What the judgement dashboard shows (``judgement_progress``), read in one snapshot."""
    study = get_study(session, slug)
    config = study_config(study)
    if not isinstance(config, JudgementStudyConfig):
        raise ApiError(409, "not_judgement", f"study {slug!r} is a {study.kind} study, not a judgement study")
    snippets = session.execute(
        select(Snippet.id, Snippet.position, Snippet.label, Snippet.cells, Snippet.trajectory, Snippet.fraction)
        .where(Snippet.study_id == study.id, Snippet.kind == SnippetKind.JUDGEMENT)
        .order_by(Snippet.position, Snippet.step)
    ).all()
    tallies = _judgement_tallies(session, study_id=study.id)
    by_set = _answers_by_set(session, study_id=study.id) if config.shown_goals else {}
    counts = _real_participants(session, study_id=study.id)
    trajectories = _trajectory_rows(config, snippets=snippets, tallies=tallies, by_set=by_set)
    tasks = min(config.tasks_per_participant, len(trajectories))
    return {
        "slug": study.slug,
        "mode": config.mode,
        "target": config.workspace().target,
        "participant_quota": config.participant_quota,
        "joined": counts["joined"],
        "completed": counts["completed"],
        "pilots": counts["pilots"],
        "guesses_target": math.ceil(config.participant_quota * tasks / len(snippets)) if snippets else 0,
        "excluded_guesses": sum(v[0] for (_, ex), v in tallies.items() if ex),
        "trajectories": trajectories,
    }


def _real_participants(session: Session, *, study_id: int) -> dict[str, int]:
    """Who joined and completed, pilots (preview links, bots) apart: as the export, the panel
    leaves them out."""
    rows = session.execute(
        select(Participant.pilot, Participant.status, func.count())
        .where(Participant.study_id == study_id)
        .group_by(Participant.pilot, Participant.status)
    ).all()
    real = [(status, n) for pilot, status, n in rows if not pilot]
    return {
        "joined": sum(n for _, n in real),
        "completed": sum(n for status, n in real if status == ParticipantStatus.COMPLETED),
        "pilots": sum(n for pilot, _, n in rows if pilot),
    }


def _judgement_tallies(session: Session, *, study_id: int) -> dict[tuple[int, bool], Tally]:
    """Each judgement snippet's counted guesses, apart for participants the checks excluded;
    pilot participants' guesses are left out."""
    excluded = Participant.status == ParticipantStatus.EXCLUDED
    rows = session.execute(
        select(Response.snippet_id, excluded, func.count(), func.sum(case((Response.correct, 1), else_=0)),
               func.avg(Response.stop_step), func.avg(Response.fraction_shown))
        .join(Participant, Participant.id == Response.participant_id)
        .where(Participant.study_id == study_id, Participant.pilot.is_(False), Response.kind == SnippetKind.JUDGEMENT,
               Response.counted.is_(True))
        .group_by(Response.snippet_id, excluded)
    ).all()  # fmt: skip
    return {
        (snippet_id, bool(is_excluded)): (int(n), int(hits or 0), None if stop is None else float(stop),
                                           None if shown is None else float(shown))
        for snippet_id, is_excluded, n, hits, stop, shown in rows
    }


def _answers_by_set(session: Session, *, study_id: int) -> dict[int, dict[str, int]]:
    """Each judgement snippet's guesses of the panel (``_judgement_tallies``: counted, no pilot's,
    no excluded participant's) by the set of goals their participant was shown (``goal_set``)."""
    rows = session.execute(
        select(Response.snippet_id, Participant.goal_set, func.count())
        .join(Participant, Participant.id == Response.participant_id)
        .where(Participant.study_id == study_id, Participant.pilot.is_(False), Response.kind == SnippetKind.JUDGEMENT,
               Response.counted.is_(True), Participant.status != ParticipantStatus.EXCLUDED)
        .group_by(Response.snippet_id, Participant.goal_set)
    ).all()  # fmt: skip
    by_set: dict[int, dict[str, int]] = {}
    for snippet_id, goal_set, n in rows:
        by_set.setdefault(snippet_id, {})[goal_set] = int(n)
    return by_set


def _trajectory_rows(
    config: JudgementStudyConfig, *, snippets: Sequence[Any], tallies: dict[tuple[int, bool], Tally],
    by_set: dict[int, dict[str, int]],
) -> list[dict[str, Any]]:  # fmt: skip
    """One row per trajectory, its prefixes' guesses beside the model's P(g* | prefix)."""
    env = config.workspace()
    trajectories: dict[int, dict[str, Any]] = {}
    for snippet_id, position, label, cells, trajectory, fraction in snippets:
        item = trajectories.get(position)
        if item is None:
            path = env.read_path(trajectory)
            item = trajectories[position] = {
                "position": position, "label": label, "length": _duration(env, path), "path": env.path_json(path),
                "model_legibility": env.legibility(path), "prefixes": [],
                "_p0": env.goal_probabilities(env.prefix(path, 0.0))[0], "_answers": Counter(),
            }  # fmt: skip
        item["_answers"].update(by_set.get(snippet_id, {}))
        n, hits, stop, shown = tallies.get((snippet_id, False), (0, 0, None, None))
        prefix = env.read_path(cells)
        length = _duration(env, prefix)
        item["prefixes"].append({
            "prefix_length": length, "fraction": fraction if fraction is not None else length / item["length"],
            "guesses": n, "target_guesses": hits, "human_p_target": hits / n if n else None,
            "model_p_target": _model_p_target(config, env.goal_probabilities(prefix)[-1], target=env.target,
                                              answers=by_set.get(snippet_id)),
            **({"mean_stop_step": stop, "mean_fraction_shown": shown} if config.mode == "stop" else {}),
        })  # fmt: skip
    prior_weights = np.asarray(env.prior_weights)
    for item in trajectories.values():
        answers = item.pop("_answers")  # the trajectory's, by set: its curves' start as its answers' sets
        prior = _model_p_target(config, prior_weights, target=env.target, answers=answers)  # over the goals people saw
        p0 = _model_p_target(config, item.pop("_p0"), target=env.target, answers=answers)  # the model's at the start (its table's prior)
        asked = [x for x in item["prefixes"] if x["guesses"]]
        human = model = None
        if config.mode == "prefix" and asked:
            # over the points people were asked at, P at t = 0 being the prior
            t = [0] + [x["prefix_length"] for x in asked]
            human = sampled_legibility([prior] + [x["human_p_target"] for x in asked], t, length=item["length"])
            model = sampled_legibility([p0] + [x["model_p_target"] for x in asked], t, length=item["length"])
        item["human_legibility"], item["model_legibility_same_points"] = human, model
    return list(trajectories.values())


def _model_p_target(
    config: JudgementStudyConfig, probabilities: np.ndarray, *, target: int, answers: dict[str, int] | None = None
) -> float:
    """The model's P(g*) at a prefix's end as the study's participants see the goals: every goal,
    or with ``shown_goals`` P renormalised over each set (``shown_target_probability``, the
    export's and the analysis') averaged as people's share is: weighted by the prefix's
    ``answers`` from each set (by ``goal_set``), and with no answer yet the plain mean over the
    sets (given in turn, to equally many participants)."""
    sets: list[list[int] | None] = list(config.shown_goals) if config.shown_goals else [None]
    weights = [float((answers or {}).get(goal_set_key(s), 0)) if s is not None else 1.0 for s in sets]
    if not sum(weights):
        weights = [1.0] * len(sets)
    p = [shown_target_probability(probabilities, target=target, shown_goals=s) for s in sets]
    return float(np.dot(p, weights) / sum(weights))


def _duration(env: Workspace[Any], path: Any) -> int | float:
    """A path's duration as the panel shows it: a grid's steps are a whole number."""
    duration = env.duration(path)
    return int(duration) if isinstance(env, GridWorkspace) else duration
