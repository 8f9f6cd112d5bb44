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
#: Goals an environment may have: the participant page tells goals apart by colour, and its
#: palette (Okabe-Ito, ``server.participants.identity.PALETTE``) has eight.
MAX_GOALS = 8
#: Cells x goals of an environment: the size of each of its per-goal tables (goal distances,
#: goal probabilities), which a study's creation computes. 100 x 100 cells x 8 goals.
MAX_CELL_GOALS = 80_000
#: Learner state stored per transaction while a big study is created (bytes): each
#: transaction holds SQLite's write lock, which every participant's request waits for.
STUDY_BYTES_PER_TRANSACTION = 2 * 1024 * 1024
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
#: How long a join that has answered nothing holds its quota slot at most (``Settings.join_hold_seconds``).
DEFAULT_JOIN_HOLD_SECONDS = 90.0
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
