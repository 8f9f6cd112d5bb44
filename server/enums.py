"""The study service's names: each status and kind one ``StrEnum``, used by the models, the
schemas and the code. The values are the strings the database, the API and the export have
always held; the science's names (observers, shaped rewards, strategies) live in
``legibility``. The pages import them from ``web/js/constants.js`` (``server/constants_js.py``).
"""

from __future__ import annotations

from enum import StrEnum

from legibility.planning import Strategy

__all__ = [
    "JUDGED_KINDS", "AssignmentStatus", "ParticipantStatus", "RunStatus", "SnippetKind", "SnippetMode",
    "SnippetStatus", "Strategy", "StudyKind", "StudyState",
]  # Strategy: the science's (legibility.planning), re-exported beside the service's


class StudyKind(StrEnum):
    LEARNING = "learning"
    """People's guesses shape learners as they train."""
    JUDGEMENT = "judgement"
    """People judge fixed trajectories."""
    SIMULATION = "simulation"
    """Model observers only (``legibility simulate --db``): no participant."""


class StudyState(StrEnum):
    """A study's status (not "StudyStatus": that names the answer of pause and resume)."""

    DRAFT = "draft"
    """Created, not launched: its config can still change, and only preview links join it."""
    ACTIVE = "active"
    PAUSED = "paused"


class RunStatus(StrEnum):
    WAITING = "waiting"
    """For the guesses on a snippet of its current episode."""
    RUNNING = "running"
    """Trained by the background worker (model observers)."""
    LEARNING = "learning"
    """Learned strategy: retrained on each new model version."""
    DONE = "done"


class SnippetKind(StrEnum):
    LEARNING = "learning"
    JUDGEMENT = "judgement"
    ATTENTION = "attention"
    PRACTICE = "practice"


#: The snippets whose guesses are data (the others are checks and practice).
JUDGED_KINDS: tuple[SnippetKind, ...] = (SnippetKind.LEARNING, SnippetKind.JUDGEMENT)


class SnippetStatus(StrEnum):
    OPEN = "open"
    RESOLVED = "resolved"
    """It has the guesses it needs."""
    FALLBACK = "fallback"
    """Its deadline passed: a model observer answered for people."""


class SnippetMode(StrEnum):
    PREFIX = "prefix"
    """People see a prefix and guess."""
    STOP = "stop"
    """People watch the trajectory play and stop it when they know."""


class ParticipantStatus(StrEnum):
    ACTIVE = "active"
    COMPLETED = "completed"
    EXCLUDED = "excluded"
    """Failed ``max_failures`` attention checks."""
    WITHDRAWN = "withdrawn"


class AssignmentStatus(StrEnum):
    LEASED = "leased"
    ANSWERED = "answered"
