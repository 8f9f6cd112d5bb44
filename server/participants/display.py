"""What a task shows the participant: the workspace (a grid or a plane), the goals in their order and colours, the
snippet's cells, its kind and mode (an attention check looks like any other task), and the
progress counts; and the last screen, with the completion code.
"""

from __future__ import annotations

import json
from collections.abc import Hashable
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from typing import Any

from legibility.workspace import Workspace
from server.driver import Driver, Sql, sql_literal
from server.enums import ParticipantStatus, SnippetKind, SnippetMode, StudyKind
from server.participants.identity import Participation
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig, StudyBase


def _aware(moment: datetime) -> datetime:
    # SQLite returns naive datetimes; every stored time is UTC.
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


#: A judgement study's trajectories (its snippets' positions), for the task count it shows.
_JUDGEMENT_TRAJECTORIES = Sql(f"""
    SELECT count(DISTINCT position) FROM snippets
    WHERE study_id = :study_id AND kind = {sql_literal(SnippetKind.JUDGEMENT)}""")  # fmt: skip


@dataclass(frozen=True)
class Shown:
    """A snippet as a task shows it."""

    id: int
    kind: str
    mode: str
    cells: list[Any]


def task_payload(
    snippet: Shown, *, task_id: str, expires_at: datetime, participant: Participation, tasks: int
) -> dict[str, Any]:
    config = participant.config
    env = config.workspace()
    # An attention check looks like any other task: same kind, mode and lease.
    study_kind = StudyKind.LEARNING if isinstance(config, LearningStudyConfig) else StudyKind.JUDGEMENT
    kind = SnippetKind.PRACTICE if snippet.kind == SnippetKind.PRACTICE else study_kind
    mode = (
        snippet.mode
        if snippet.kind in (SnippetKind.LEARNING, SnippetKind.JUDGEMENT)
        else getattr(config, "mode", SnippetMode.PREFIX)
    )
    # a stop-mode task plays all of its path but the arrival on a goal, which would name it
    cells = _played(env, snippet.cells) if mode == SnippetMode.STOP else [list(c) for c in snippet.cells]
    if snippet.kind == SnippetKind.LEARNING and env.kind != "grid":  # lattice cells: shown as the plane's points
        cells = _lattice_points(config.env(), json.dumps(cells))
    places = _shown_of(env)["goals"]  # type: ignore[arg-type]
    goals = [
        {"index": i, "cell": places[goal], "colour": participant.palette[i]}
        for i, goal in enumerate(participant.goal_order)
    ]
    shown = _shown(env)
    return {
        "status": "task",
        "task": {
            "id": task_id,
            "kind": kind,
            "mode": mode,
            **({"grid": shown} if shown["kind"] == "grid" else {}),  # the grid as before, for old pages
            "workspace": shown,
            "goals": goals,
            "cells": cells,
            "ask_confidence": config.ask_confidence,
            "expires_at": _aware(expires_at).isoformat(),
        },
        "progress": progress(participant, tasks=tasks),
    }


def _lattice_points(lattice: Hashable, cells: str) -> list[list[float]]:
    points: list[list[float]] = json.loads(_lattice_points_json(lattice, cells))
    return points


@lru_cache(maxsize=4096)
def _lattice_points_json(lattice: Hashable, cells: str) -> str:
    """A learning snippet's lattice cells [row, col] as the centres [x, y] the page moves the
    agent along (``Lattice.points``), once per snippet and process."""
    env: Any = lattice  # a legibility.lattice.Lattice (imported by the study's config, not here)
    return json.dumps(env.points_of_cells(json.loads(cells)))


def _played(env: Workspace[Any], cells: list[Any]) -> list[Any]:
    played: list[Any] = json.loads(_played_json(env, json.dumps(cells)))  # type: ignore[arg-type]
    return played


@lru_cache(maxsize=4096)
def _played_json(env: Hashable, cells: str) -> str:
    # read (and checked) once per snippet and process: a plane's check is shapely's work
    workspace: Workspace[Any] = env  # type: ignore[assignment]  # workspaces are frozen dataclasses
    return json.dumps(workspace.path_json(workspace.played(workspace.read_path(json.loads(cells)))))


def _shown(env: Workspace[Any]) -> dict[str, Any]:
    return _shown_of(env)["shown"]  # type: ignore[arg-type, no-any-return]  # workspaces are frozen dataclasses


@lru_cache(maxsize=256)
def _shown_of(env: Hashable) -> dict[str, Any]:
    """What a task's page draws, and where the goals are (cached per workspace: only ever
    serialised, never changed)."""
    workspace: Workspace[Any] = env  # type: ignore[assignment]
    return {"shown": workspace.shown(), "goals": workspace.drawing()["goals"]}


def _attention_total(config: StudyBase, tasks: int) -> int:
    """How many attention checks a participant who does ``tasks`` tasks sees: check k comes
    after (k + 1) * every tasks, and only while tasks remain (see next_task)."""
    checks = config.attention_checks
    if not checks:
        return 0
    return min(len(checks.items), max(tasks - 1, 0) // checks.every)


#: Judgement snippets per study: made when the study is created, never changed after.
_JUDGEMENT_TASKS: dict[tuple[int, str, datetime], int] = {}


def tasks_total(driver: Driver, participant: Participation) -> int:
    """The tasks this participant will be given: ``tasks_per_participant``, or in a judgement
    study the trajectories there are if fewer (a person judges one prefix of each)."""
    config = participant.config
    if not isinstance(config, JudgementStudyConfig):
        return config.tasks_per_participant
    key = (participant.study_id, participant.slug, participant.created_at)
    if key not in _JUDGEMENT_TASKS:
        row = driver.one(_JUDGEMENT_TRAJECTORIES, {"study_id": participant.study_id})
        _JUDGEMENT_TASKS[key] = int(row[0]) if row else 0
    return min(config.tasks_per_participant, _JUDGEMENT_TASKS[key])


def progress(
    participant: Participation, *, tasks: int | None = None, finished: bool = False
) -> dict[str, int]:
    # done/total count attention checks as tasks, so no number singles them out;
    # screens_*: every screen the participant answers (practice, attention checks, tasks),
    # which is what the page's progress bar counts. Once the tasks are over (a learning
    # study can end early), the totals are what was shown.
    config = participant.config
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


def done_answer(participant: Participation) -> dict[str, Any]:
    """The end: completed, or (excluded by the attention checks) screened out, with the
    screen-out code and URL (by default the completion code and URL)."""
    config = participant.config
    screened_out = participant.status == ParticipantStatus.EXCLUDED
    code = (config.screen_out_code if screened_out else None) or participant.completion_code
    url = (config.screen_out_url if screened_out else None) or config.completion_url
    return {
        "status": "done",
        "outcome": "screened_out" if screened_out else "completed",
        "completion_code": code,
        "receipt": participant.receipt,
        "redirect_url": url.replace("{code}", code) if url else None,
        "progress": progress(participant, finished=True),
    }
