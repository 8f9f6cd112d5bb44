"""The study service's limits and defaults, each named once (documented in the README's
"Identity, concurrency and limits"). What an operator may change is a ``Settings`` field
instead (``server/settings.py``: lock timeout, worker interval, ...).
"""

from __future__ import annotations

# ------------------------------------------------------------------ study size
#: What one server can train and store.
MAX_RUNS = 400
MAX_RUN_EPISODES = 100_000
MAX_EPISODE_STEPS = 10_000
#: Longest trajectory a config may give (cells); an episode is at most 10,000 steps anyway.
MAX_PATH_CELLS = 2_000
#: Largest integer a database column holds on every backend (PostgreSQL's INTEGER).
MAX_INT32 = 2**31 - 1

# ------------------------------------------------------------------ request bodies
#: Largest request body per route family (bytes); anything longer is refused with 413
#: before it is parsed.
BODY_LIMITS: tuple[tuple[str, int], ...] = (
    ("/api/v1/admin/", 4 * 1024 * 1024),  # study configs with their trajectories
    ("/api/v1/participant/questionnaire", 512 * 1024),
    ("/api/v1/", 16 * 1024),  # joins, answers, withdrawals: a few hundred bytes each
)
DEFAULT_BODY_LIMIT = 16 * 1024

# ------------------------------------------------------------------ participants
#: The confidence scale a participant answers on when a study asks (a 1-7 Likert item).
CONFIDENCE_MIN = 1
CONFIDENCE_MAX = 7
#: How long a participant of a judgement study holds a task (learning studies set
#: ``human_feedback.lease_seconds``); a join that never answers frees its quota place after it.
JUDGEMENT_LEASE_SECONDS = 300.0

# ------------------------------------------------------------------ retry hints (seconds)
#: ``Retry-After`` of a 503 busy answer (a lock not granted within the lock timeout).
BUSY_RETRY_SECONDS = 1
#: ``Retry-After`` of a 503 storage_unavailable answer (a full disk, an unreachable database):
#: longer than a lock wait, since someone has to free space or restart a server.
STORAGE_RETRY_SECONDS = 5
#: ``retry_after`` of a wait while no snippet is ready yet.
NOT_READY_RETRY_SECONDS = 2.0
#: ``retry_after`` of a wait while the study is paused.
PAUSED_RETRY_SECONDS = 10.0
