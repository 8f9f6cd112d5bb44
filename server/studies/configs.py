"""A study's validated config by its id, read through the driver (the participant loop's path;
``server.studies.configs_schema.study_config`` is the same for a loaded ``Study``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy.orm import Session

from server.driver import Driver, Sql
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig, cached_config

_STUDY_KEY = Sql("SELECT slug, created_at FROM studies WHERE id = :study_id")
_STUDY_CONFIG = Sql("SELECT config FROM studies WHERE id = :study_id")


def config_of_study(
    driver: Driver, *, study_id: int, slug: str, created_at: Any
) -> LearningStudyConfig | JudgementStudyConfig:
    """The config of the study with this id, slug and (stored) creation time: parsed once per
    process (``cached_config``), its column read on a miss only."""
    return study_of(driver, study_id=study_id, slug=slug, created_at=created_at)[1]


#: Per study as its row stores it (id, slug, creation time as read): its creation time and
#: config, both fixed once a study exists; every request of the participant loop asks.
_STUDIES: dict[tuple[int, str, Any], tuple[datetime, LearningStudyConfig | JudgementStudyConfig]] = {}


def study_of(
    driver: Driver, *, study_id: int, slug: str, created_at: Any
) -> tuple[datetime, LearningStudyConfig | JudgementStudyConfig]:
    """The study's creation time (``created_at`` as stored, read) and config."""
    key = (study_id, slug, created_at)
    found = _STUDIES.get(key)
    if found is None:

        def load() -> dict[str, Any]:
            row = driver.one(_STUDY_CONFIG, {"study_id": study_id})
            assert row is not None
            loaded: dict[str, Any] = driver.read_json(row[0])
            return loaded

        moment = created_at if isinstance(created_at, datetime) else driver.read_time(created_at)
        if len(_STUDIES) > 1024:
            _STUDIES.clear()
        found = _STUDIES[key] = (moment, cached_config(study_id=study_id, slug=slug, created_at=moment, load=load))
    return found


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
