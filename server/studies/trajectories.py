"""Researchers' own motion: trajectories read from JSON or CSV files (``legibility.trajectory_files``)
into a judgement study's config, which is then checked as creating the study would check it.
The one function behind ``legibility trajectories`` and the dashboard's upload
(``POST /admin/builder/trajectories``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from legibility.trajectory_files import TrajectoryFileError, read_trajectories
from server.studies.configs_schema import JudgementStudyConfig, LearningStudyConfig, parse_study_config


class TrajectoryImportError(ValueError):
    """A file that holds no trajectories (``field``: ``files[i]``), or a config the trajectories
    leave invalid (``errors``: pydantic's, each by its place in the config)."""

    def __init__(self, message: str, *, field: str = "", errors: Sequence[Any] = ()) -> None:
        super().__init__(message)
        self.field = field
        self.errors = list(errors)


def with_trajectories(
    config: dict[str, Any], files: Sequence[tuple[str, str]], *, append: bool = False
) -> tuple[dict[str, Any], JudgementStudyConfig]:
    """The config with the files' trajectories (in place of its own, or after them with
    ``append``), and that config validated: each path by the study's workspace, a refusal
    naming its trajectory and its first bad point or segment."""
    items: list[dict[str, Any]] = list(config.get("trajectories") or []) if append else []
    for i, (name, text) in enumerate(files):
        try:
            items += read_trajectories(text, name=name)
        except TrajectoryFileError as exc:
            raise TrajectoryImportError(str(exc), field=f"files[{i}]") from None
    updated = {**config, "kind": config.get("kind", "judgement"), "trajectories": items}
    try:
        checked: LearningStudyConfig | JudgementStudyConfig = parse_study_config(updated)
    except ValidationError as exc:
        raise TrajectoryImportError(str(exc), errors=exc.errors()) from None
    if not isinstance(checked, JudgementStudyConfig):
        raise TrajectoryImportError("kind: trajectories are for judgement studies", field="config.kind")
    return updated, checked
