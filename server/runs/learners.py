"""The learners this process stored last, so that the next answer to a run need not parse its state.

Resolving a snippet reads the run's state text (``runs.state``) and would parse it into a
``StepLearner`` (a visible share of an answer). A learner whose ``to_json()`` this
process just wrote is that state already, so it is kept here and used again when the row's
text is *exactly* the text it wrote. That comparison is what makes the cache safe:

* another process (a second worker, the CLI) wrote the row since: the texts differ, the text
  is parsed;
* the unit of work that stored the kept learner was rolled back (refused, its group, a
  failed commit): the row still holds the text before, which differs, and is parsed;
* the text is the same: the learner is the state the text describes (``from_json`` of
  ``to_json`` restores a learner exactly), whatever happened in between.

A unit *takes* the learner out while it uses it, and keeps it again only after storing its
last state: a unit that fails meanwhile leaves nothing behind, and no two threads ever step
the same learner. The cache is per process, keyed by database and run id, and bounded (the
least recently kept learners go first).
"""

from __future__ import annotations

import threading
from collections.abc import Hashable

from sqlalchemy.orm import Session

from legibility.learner import StepLearner

#: Learners kept at most: one per waiting run of the studies this process serves (a 9 x 9 run
#: is ~8 KB with its state text); past it a run's next answer parses its state, as without.
MAX_LEARNERS = 1024


def database_of(session: Session) -> Hashable:
    """Which database the session writes: run ids are unique within one only."""
    bind = session.bind if session.bind is not None else session.get_bind()
    url = bind.engine.url
    return (url.drivername, url.host, url.port, url.database)


class LearnerCache:
    """Per run: the text this process stored last and the learner that wrote it."""

    def __init__(self, size: int = MAX_LEARNERS) -> None:
        self.size = size
        self._kept: dict[tuple[Hashable, int], tuple[str, StepLearner]] = {}
        self._lock = threading.Lock()

    def take(self, database: Hashable, run_id: int, *, state: str) -> StepLearner:
        """The run's learner in ``state``: the one kept for it if it wrote exactly this text
        (now the caller's alone), else ``state`` parsed."""
        with self._lock:
            kept = self._kept.pop((database, run_id), None)
        if kept is not None and kept[0] == state:
            return kept[1]
        return StepLearner.from_json(state)

    def keep(self, database: Hashable, run_id: int, *, state: str, learner: StepLearner) -> None:
        """Keep ``learner``, which just wrote ``state`` to the run's row; the caller steps it no more."""
        with self._lock:
            self._kept.pop((database, run_id), None)  # kept again: the most recent
            self._kept[(database, run_id)] = (state, learner)
            while len(self._kept) > self.size:
                self._kept.pop(next(iter(self._kept)))

    def __len__(self) -> int:
        return len(self._kept)


#: This process's learners (server.runs.service resolve_snippet and create_runs).
LEARNERS = LearnerCache()
