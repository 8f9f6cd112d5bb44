"""Which integration form each condition of a learning study uses, and, for people, how
consistent their guesses are with the method's goal inference (policy shaping's C
estimated from the study's own answers; the dashboard and the export report it)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from legibility.environment import Environment
from legibility.human_model import Guesses, guess_consistency
from legibility.observers import ObserverName
from legibility.parameters import Shaping
from server.enums import SnippetKind
from server.models import Condition, Response, Run, Snippet
from server.studies.configs_schema import LearningStudyConfig, condition_name


def condition_guess_cells(session: Session, condition_id: int, *, env: Environment) -> Guesses:
    """Every counted guess on a human condition's snippets (a per-step run's and a learned
    condition's queries alike): the cell its prefix reached and the goal named."""
    rows = session.execute(
        select(Snippet.cells, Response.goal)
        .join(Response, Response.snippet_id == Snippet.id)
        .outerjoin(Run, Run.id == Snippet.run_id)
        .where(
            Snippet.kind == SnippetKind.LEARNING,
            or_(Snippet.condition_id == condition_id, Run.condition_id == condition_id),
            Response.counted.is_(True),
        )
        .order_by(Response.id)
    ).all()
    return Guesses.of([env.index(tuple(cells[-1])) for cells, _ in rows], [goal for _, goal in rows])


def condition_form(session: Session, condition: Condition, *, config: LearningStudyConfig) -> dict[str, Any]:
    """A condition's integration form (``shaping``), its C when policy-shaped, and for a human
    condition the estimated C: the share of its guesses naming the goal the method's
    inference finds most likely (``legibility.human_model.guess_consistency``)."""
    spec = next(c for c in config.conditions if condition_name(c) == condition.name)
    params = config.condition_parameters(spec)
    out: dict[str, Any] = {
        "shaping": params.shaping.value,
        "consistency": params.consistency if params.shaping == Shaping.POLICY else None,
    }
    if condition.observer == ObserverName.HUMAN:
        env = config.env()
        estimate = guess_consistency(env, condition_guess_cells(session, condition.id, env=env))
        out |= {"estimated_consistency": estimate.consistency, "consistency_guesses": estimate.guesses}
    else:
        out |= {"estimated_consistency": None, "consistency_guesses": 0}
    return out
