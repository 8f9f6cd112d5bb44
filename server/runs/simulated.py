"""Store simulated experiments (``legibility simulate --db``) in the study schema.

Each environment becomes a study of kind ``simulation`` whose conditions are
the algorithms and whose runs are the sessions, with their learned greedy
trajectory and legibility, so the analysis code reads them like a study.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import datetime

import pandas as pd
from sqlalchemy.orm import Session

from legibility.experiment import ExperimentConfig
from legibility.observers import ObserverName
from server.db import Database
from server.enums import RunStatus, StudyKind, StudyState
from server.migrate import upgrade
from server.models import Condition, Run, Study, utcnow
from server.studies.configs_schema import ConditionConfig, LearningStudyConfig


def store_simulation(
    url: str, *, configs: Sequence[ExperimentConfig], sessions: pd.DataFrame, prefix: str | None = None
) -> list[str]:
    """Write one study per environment; returns their slugs."""
    upgrade(url)
    db = Database(url)
    now = utcnow()
    prefix = prefix or f"simulation-{now:%Y%m%d-%H%M%S}"
    slugs = []
    try:
        by_env: dict[str, list[ExperimentConfig]] = {}
        for config in configs:
            by_env.setdefault(config.environment.name, []).append(config)
        for env_name, env_configs in by_env.items():
            slug = f"{prefix}-{env_name}".lower()[:63]
            first = env_configs[0]
            env = first.environment
            # an algorithm in several forms (simulate --shaping paper cost): one condition per algorithm
            # and form; each algorithm in its own default form is one condition per algorithm
            several = len({(c.algorithm, c.shaping) for c in env_configs}) > len({c.algorithm for c in env_configs})
            names = [_condition_name(c, several=several) for c in env_configs]
            study_config = LearningStudyConfig(
                slug=slug,
                title=f"Simulated observers, {env_name}",
                environment=env.name if isinstance(first.env, str) else env.to_dict(),
                conditions=[
                    ConditionConfig(name=name, observer=ObserverName(c.algorithm), runs=c.sessions, shaping=c.shaping)
                    for name, c in zip(names, env_configs, strict=True)
                ],
                episodes=first.episodes,
                seed=first.seed,
                parameters=first.learning_parameters,
            )
            with db.transaction() as session:
                study = Study(
                    slug=slug, kind=StudyKind.SIMULATION, config=study_config.model_dump(mode="json"),
                    status=StudyState.ACTIVE, completion_code="-", created_at=now,
                )  # fmt: skip
                session.add(study)
                session.flush()
                for name, config in zip(names, env_configs, strict=True):
                    _store_condition(session, study, config=config, sessions=sessions, now=now, name=name)
            slugs.append(slug)
    finally:
        db.dispose()
    return slugs


def _condition_name(config: ExperimentConfig, *, several: bool) -> str:
    return f"{config.algorithm} {config.shaping}" if several else config.algorithm


def _store_condition(
    session: Session, study: Study, *, config: ExperimentConfig, sessions: pd.DataFrame, now: datetime, name: str
) -> None:
    condition = Condition(study_id=study.id, name=name, observer=config.algorithm, runs=config.sessions)
    session.add(condition)
    session.flush()
    rows = sessions[
        (sessions["env"] == config.environment.name)
        & (sessions["algorithm"] == config.algorithm)
        & (sessions["shaping"] == config.shaping)
    ]
    for row in rows.itertuples():
        state = {"simulated": True, "seed": config.seed, "run": row.session, "episodes": config.episodes}
        session.add(
            Run(
                study_id=study.id, condition_id=condition.id, index=int(row.session), seed=config.seed,
                status=RunStatus.DONE, state=json.dumps(state), episode=config.episodes, step=0,
                steps_trained=int(row.steps_trained),
                final_legibility=float(row.legibility) if row.reached else None,
                final_reached=bool(row.reached), final_trajectory=row.trajectory, updated_at=now,
            )
        )  # fmt: skip
