"""What a study will do that its config may not mean: the ``warnings`` of ``POST /studies`` (and of
``PUT /studies/{slug}/config``, and the builder's validation). A warning refuses nothing; the
numbers are those the participant loop (``server.participants.tasks``) will give."""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.enums import SnippetKind, SnippetMode
from server.models import Snippet, Study
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig


def design_warnings(
    session: Session | None, *, study: Study | None, config: LearningStudyConfig | JudgementStudyConfig
) -> list[str]:
    """The warnings of a study (``session`` and ``study``: read its stored judgement snippets;
    without them, a judgement study's shape comes from its config's own trajectories)."""
    warnings: list[str] = []
    tasks = config.tasks_per_participant
    shape = None
    if isinstance(config, JudgementStudyConfig):
        if session is not None and study is not None:
            shape = judgement_shape(session, study_id=study.id)
        elif config.from_study is None:  # a from_study's trajectories are known once it is read
            counts = [_prefixes_shown(config, item.path) for item in config.trajectories]
            shape = len(counts), max(counts, default=0)
    if shape is not None and shape[0] < tasks:
        trajectories, lengths = shape
        warnings.append(
            f"tasks_per_participant: each participant will get {trajectories} tasks, not {tasks}: "
            f"{trajectories} trajectories x 1 length each (a participant sees each trajectory once"
            + (f", at one of its {lengths} lengths)" if lengths > 1 else ")")
        )
        tasks = trajectories
    warnings += attention_warnings(config, tasks=tasks)
    return warnings + placeholder_warnings(config)


#: The template's places still to fill in (``[your name]``): a warning, not an error.
_PLACEHOLDER = re.compile(r"\[[^\]\n]{1,80}\]")
_TEXTS = ("title", "consent_text", "instructions_text")


def placeholder_warnings(config: LearningStudyConfig | JudgementStudyConfig) -> list[str]:
    """A text that still holds the builder template's places to fill in (``[your name]``), each
    named once: participants would read them as they are."""
    out = []
    for name in _TEXTS:
        found = list(dict.fromkeys(_PLACEHOLDER.findall(getattr(config, name))))
        if found:
            verb = "is" if len(found) == 1 else "are"
            out.append(f"{name}: the template's {', '.join(found)} {verb} still to be filled in")
    return out


def _prefixes_shown(config: JudgementStudyConfig, path: list[list[Any]]) -> int:
    """How many prefixes of a trajectory the study stores (as ``service`` makes its snippets)."""
    if config.mode == SnippetMode.STOP:
        return 1
    workspace = config.workspace()
    return len(workspace.prefixes(workspace.read_path(path), config.prefix_fractions))


def judgement_shape(session: Session, *, study_id: int) -> tuple[int, int]:
    """A judgement study's trajectories, and the most lengths (prefixes) one of them has."""
    per_position = (
        select(Snippet.position, func.count().label("lengths"))
        .where(Snippet.study_id == study_id, Snippet.kind == SnippetKind.JUDGEMENT)
        .group_by(Snippet.position)
        .subquery()
    )
    row = session.execute(select(func.count(), func.max(per_position.c.lengths)).select_from(per_position)).one()
    return int(row[0] or 0), int(row[1] or 0)


def attention_warnings(config: LearningStudyConfig | JudgementStudyConfig, *, tasks: int) -> list[str]:
    """Checks that will never be shown (one comes after every ``every`` tasks, none after the last),
    and a screen-out that nothing can trigger."""
    checks = config.attention_checks
    if checks is None:
        if config.screen_out_url or config.screen_out_code:
            field = "screen_out_url" if config.screen_out_url else "screen_out_code"
            return [f"{field}: the study has no attention_checks, so nobody is screened out"]
        return []
    out = []
    shown = min(len(checks.items), max(tasks - 1, 0) // checks.every)
    if shown < len(checks.items):
        seen = "no attention check" if shown == 0 else f"{shown} of the {len(checks.items)} attention checks"
        out.append(
            f"attention_checks: each participant will see {seen}: one comes after every {checks.every} tasks, "
            f"none after the last of their {tasks} tasks"
        )
    if 0 < shown < checks.max_failures:
        out.append(
            f"attention_checks.max_failures: {checks.max_failures}, but each participant sees only {shown} "
            f"attention check{'s' if shown > 1 else ''} (each check is shown once), so nobody is excluded or "
            "screened out: lower max_failures or add checks"
        )
    return out
