"""Runs: what the API answers about one learner (the dashboard's run view)."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from server.api import Answer
from server.enums import RunStatus


class RunDetail(Answer):
    """A run with its current greedy trajectory (stored results only for simulation studies)."""

    run: int
    condition: str | None
    index: int
    status: RunStatus
    episode: int
    step: int
    environment: dict[str, Any]
    greedy_trajectory: list[list[int]] | list[list[float]] | None = Field(
        description="Cells [row, col] on a grid; on a plane, the lattice cells' centres [x, y] (environment.lattice "
        "says its resolution)."
    )
    greedy_reached: bool | None
    greedy_legibility: float | None
    current_trajectory: list[list[int]] | list[list[float]]
