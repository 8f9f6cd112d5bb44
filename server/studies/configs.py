"""A study's validated config by its id, read through the driver (the participant loop's path;
``server.studies.schemas.study_config`` is the same for a loaded ``Study``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from server.driver import Driver, Sql
from server.studies.schemas import JudgementStudyConfig, LearningStudyConfig, cached_config

_STUDY_KEY = Sql("SELECT slug, created_at FROM studies WHERE id = :study_id")
_STUDY_CONFIG = Sql("SELECT config FROM studies WHERE id = :study_id")


def config_of_study(
    driver: Driver, *, study_id: int, slug: str, created_at: Any
) -> LearningStudyConfig | JudgementStudyConfig:
    """The config of the study with this id, slug and (stored) creation time: parsed once per
    process (``cached_config``), its column read on a miss only."""

    def load() -> dict[str, Any]:
        found = driver.one(_STUDY_CONFIG, {"study_id": study_id})
        assert found is not None
        loaded: dict[str, Any] = driver.read_json(found[0])
        return loaded

    moment = created_at if isinstance(created_at, datetime) else driver.read_time(created_at)
    return cached_config(study_id=study_id, slug=slug, created_at=moment, load=load)


def config_of(session: Session, study_id: int) -> LearningStudyConfig | JudgementStudyConfig:
    """A study's config by its id."""
    driver = Driver.of(session)
    row = driver.one(_STUDY_KEY, {"study_id": study_id})
    if row is None:
        raise LookupError(f"no study {study_id}")
    return config_of_study(driver, study_id=study_id, slug=row[0], created_at=row[1])


def learning_config_of(session: Session, study_id: int) -> LearningStudyConfig:
    config = config_of(session, study_id)
    assert isinstance(config, LearningStudyConfig)
    return config
