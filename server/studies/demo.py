"""The demo studies `make run` creates (once; running it again keeps the data)."""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy import select

from server.db import Database
from server.models import Study, utcnow
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig
from server.studies.service import create_study
from server.studies.templates import ENV5_PLANE_STUDY

DEMO_LEARNING = {
    "kind": "learning",
    "slug": "demo-learning",
    "title": "Where is the agent going? (learning demo)",
    "environment": "env1",
    "episodes": 30,
    "seed": 0,
    "conditions": [
        {"observer": "human", "runs": 3},
        {"observer": "Q-L", "runs": 10},
        {"observer": "Q-OBS-D", "runs": 10},
        {"observer": "Q-OBS-P", "runs": 10},
        {"observer": "Q-OBS-L", "runs": 10},
    ],
    "human_feedback": {
        "judged_episodes": [0, 1, 2, 5, 10, 20, 29],
        "every_steps": 2,
        "guesses_per_snippet": 1,
        "deadline_seconds": 600,
        "fallback_observer": "Q-OBS-P",
    },
    "tasks_per_participant": 15,
    "ask_confidence": True,
    # practice never names the target: its answer would give every learning task away
    "practice": [{"path": [[8, 4], [8, 3], [7, 3], [7, 2], [6, 2], [5, 2], [4, 2], [3, 2], [3, 1]], "goal": 1}],
    "attention_checks": {
        "items": [{"path": [[8, 4], [7, 4], [6, 4], [6, 3], [5, 3], [4, 3], [4, 2], [3, 2], [3, 1]], "goal": 1}],
        "every": 6,
        "max_failures": 2,
    },
    "questionnaire": [
        {"id": "strategy", "text": "How did you decide which goal the agent was heading to?", "kind": "text",
         "required": False},
        {"id": "difficulty", "text": "How hard was it to tell? (1 easy - 7 hard)", "kind": "likert"},
    ],
    "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
    "no_consent_url": "https://app.prolific.com/submissions/complete?cc=NOCONSENT",
}  # fmt: skip

DEMO_JUDGEMENT = {
    "kind": "judgement",
    "slug": "demo-judgement",
    "title": "Where is the agent going? (judgement demo)",
    "environment": "env2",
    "mode": "prefix",
    "prefix_fractions": [0.25, 0.5, 0.75],
    "trajectories": [
        {"label": "straight then right", "path": [[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]]},
        {"label": "right early", "path": [[8, 4], [8, 5], [8, 6], [8, 7], [7, 7], [6, 7], [5, 7], [4, 7], [3, 7], [2, 7]]},
        {"label": "diagonal", "path": [[8, 4], [7, 4], [7, 5], [6, 5], [6, 6], [5, 6], [5, 7], [4, 7], [3, 7], [2, 7]]},
    ],
    "tasks_per_participant": 3,
    "ask_confidence": True,
    "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
    "no_consent_url": "https://app.prolific.com/submissions/complete?cc=NOCONSENT",
}  # fmt: skip


def demo_plane() -> dict[str, Any]:
    """The env5 plane template (server.studies.templates): the paper's fifth environment in
    continuous motion, its direct path, its detour and the metric's most legible path, in stop mode."""
    template: dict[str, Any] = json.loads(ENV5_PLANE_STUDY.read_text())
    return {**template, "slug": "demo-plane", "title": "Where is the agent going? (continuous motion demo)"}


def ensure_demo_studies(db: Database) -> list[str]:
    """Create the demo studies that do not exist yet; returns every demo slug."""
    slugs = []
    demos = ((DEMO_LEARNING, LearningStudyConfig), (DEMO_JUDGEMENT, JudgementStudyConfig),
             (demo_plane(), JudgementStudyConfig))  # fmt: skip
    for raw, model in demos:
        config = model.model_validate(raw)
        with db.transaction() as session:
            if session.scalars(select(Study).where(Study.slug == config.slug)).first() is None:
                create_study(session, config=config, now=utcnow())
        slugs.append(config.slug)
    return slugs
