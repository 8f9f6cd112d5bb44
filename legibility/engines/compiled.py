"""The compiled engine: the C step loop of ``legibility/engines/_kernel.c``.

The C loop cannot call Python, so it does not call ``legibility.rule``: it
repeats each expression of the rule (step reward, shaped target, Q-update,
Q-OBS-L's running sums and formula, and policy shaping's Boltzmann policy,
Advise's combination, its draw and the labels) in the same order, and
``tests/core/test_learner.py::test_batched_and_step_learners_agree_bit_for_bit``
holds it to them bit for bit. The arrays are laid out and checked here; the
C file checks their sizes again.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from legibility.engines.batch import Batch, Trained
from legibility.environment import N_ACTIONS
from legibility.observers import LegibilityObserver
from legibility.randomness import explore_threshold

try:
    _kernel: Any = importlib.import_module("legibility.engines._kernel")
except ImportError:  # built without a C compiler: the numpy engine does the work
    _kernel = None

#: Sessions per call of the compiled loop: small enough to balance the threads
#: and report progress often, large enough that a call's overhead is nothing.
_CHUNK = 16


Layout = tuple[np.ndarray, np.ndarray, np.ndarray]
"""Per session the observer kind and the row of its O-hat table, and the stacked tables."""


def compiled_available() -> bool:
    """Whether the compiled step loop was built."""
    return _kernel is not None


def compiled_kernel() -> Any:
    """The compiled loop's module, None when it was not built (``StepLearner`` steps a run's
    stretch of model-answered steps with its ``stretch``)."""
    return _kernel


def compiled_layout(batch: Batch) -> Layout | None:
    """Per session the observer kind and the row of its O-hat table, and the
    stacked tables; None when an observer is not one the compiled loop knows."""
    assert _kernel is not None
    if batch.lattice:  # a plane's lattice (8 moves) runs on the numpy engine only
        return None
    # Row 0 is Q-L's zeros, so that every session (Q-OBS-L too) names a valid row.
    tables: list[np.ndarray] = [batch.tables.zeros]
    kind = np.full(len(batch.specs), _kernel.OBSERVER_CELL_TABLE, dtype=np.int64)
    row = np.zeros(len(batch.specs), dtype=np.int64)
    row_of: dict[int, int] = {id(batch.tables.zeros): 0}
    for b, spec in enumerate(batch.specs):
        if isinstance(spec.observer, LegibilityObserver):
            if spec.observer.belief_table(batch.tables) is not batch.tables.p_target:
                return None  # a Q-OBS-L that knows some goals only: its running sums are not the loop's
            kind[b] = _kernel.OBSERVER_LEGIBILITY
            continue
        table = spec.observer.cell_table(batch.tables)
        if table is None:
            return None
        if np.shape(table) != (batch.tables.n_cells,):
            raise ValueError(
                f"{spec.observer!r}.cell_table: shape {np.shape(table)}, expected ({batch.tables.n_cells},)"
            )
        row[b] = row_of.setdefault(id(table), len(tables))
        if row[b] == len(tables):
            tables.append(table)
    return kind, row, np.ascontiguousarray(np.stack(tables))


def _threads() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@dataclass(frozen=True)
class _Arguments:
    """The kernel's per-session tables (one row per session, its columns in its order) and shared tables."""

    ints: np.ndarray
    floats: np.ndarray
    uints: np.ndarray
    shared: tuple[np.ndarray, np.ndarray, np.ndarray]
    """transitions, p_target and the O-hat tables."""

    @classmethod
    def of(cls, batch: Batch, layout: Layout) -> _Arguments:
        assert _kernel is not None
        kind, table_row, feedback_tables = layout
        n = len(batch.specs)
        columns: dict[str, np.ndarray] = {
            "offset": batch.offset, "start": batch.start, "target": batch.target, "episodes": batch.episodes,
            "max_steps": batch.param("max_steps", np.int64), "observer": kind, "table": table_row,
            "trajectory": np.zeros(n, dtype=np.int64), "trajectory_end": np.zeros(n, dtype=np.int64),
            "shaping": batch.shaping, "key": batch.key, "explore_at": explore_threshold(batch.param("epsilon")),
            **{name: batch.param(name) for name in _kernel.FLOAT_COLUMNS},
        }  # fmt: skip

        def table(names: tuple[str, ...], dtype: type) -> np.ndarray:
            return np.ascontiguousarray(np.column_stack([columns[name] for name in names]), dtype=dtype)

        shared = (np.ascontiguousarray(batch.tables.transitions), np.ascontiguousarray(batch.tables.p_target),
                  feedback_tables)  # fmt: skip
        return cls(table(_kernel.INT_COLUMNS, np.int64), table(_kernel.FLOAT_COLUMNS, np.float64),
                   table(_kernel.UINT_COLUMNS, np.uint64), shared)  # fmt: skip


def _run(
    batch: Batch, arguments: _Arguments, *, q: np.ndarray, delta: np.ndarray, lengths: np.ndarray,
    trajectory: np.ndarray, progress: Callable[[int], None] | None,
) -> None:  # fmt: skip
    """Train every session in place, chunks of ``_CHUNK`` sessions on as many threads as there are cores."""
    assert _kernel is not None
    kernel, a = _kernel, arguments
    n, width, max_episodes = len(batch.specs), batch.width, batch.max_episodes()
    chunks = [slice(lo, min(lo + _CHUNK, n)) for lo in range(0, n, _CHUNK)]

    def train_chunk(sl: slice) -> int:
        steps: int = kernel.train(a.ints[sl], a.floats[sl], a.uints[sl], *a.shared, q[sl],
                                  delta[sl] if len(delta) else delta, lengths[sl], trajectory, width,
                                  max_episodes)  # fmt: skip
        return steps

    with ThreadPoolExecutor(max_workers=max(min(len(chunks), _threads()), 1)) as pool:
        for steps in pool.map(train_chunk, chunks):  # in order; each chunk as soon as it is done
            if progress is not None:
                progress(steps)


def train_compiled(
    batch: Batch, layout: Layout, *, record: bool, progress: Callable[[int], None] | None
) -> Trained:
    """Train every session of the batch to its last episode in the C loop."""
    assert _kernel is not None
    arguments = _Arguments.of(batch, layout)
    n, max_episodes = len(batch.specs), batch.max_episodes()
    q = batch.initial_q()
    # policy shaping's Delta(s, a) per session (none when no session is policy-shaped)
    delta = np.zeros((n, batch.width, N_ACTIONS) if batch.policy else (0,), dtype=np.int64)
    lengths = np.zeros((n, max_episodes), dtype=np.int64)
    no_trajectory = np.zeros(0, dtype=np.int64)
    if not record:
        _run(batch, arguments, q=q, delta=delta, lengths=lengths, trajectory=no_trajectory, progress=progress)
        return q, lengths, None, delta if batch.policy else None
    # Recording: a first pass finds how long every trajectory is, a second one
    # (the same bits again) writes them into one buffer of exactly that size.
    _run(batch, arguments, q=q.copy(), delta=delta.copy(), lengths=lengths, trajectory=no_trajectory, progress=None)
    points = lengths + 1  # each episode's points, its start included
    points[np.arange(max_episodes)[None, :] >= batch.episodes[:, None]] = 0
    sizes = points.sum(axis=1)
    ends = np.cumsum(sizes)
    first, last = _kernel.INT_COLUMNS.index("trajectory"), _kernel.INT_COLUMNS.index("trajectory_end")
    arguments.ints[:, first], arguments.ints[:, last] = ends - sizes, ends
    buffer = np.zeros(int(ends[-1]), dtype=np.int64)
    _run(batch, arguments, q=q, delta=delta, lengths=lengths, trajectory=buffer, progress=progress)
    trajectories = []
    for b in range(n):
        split = np.cumsum(points[b, : batch.episodes[b]])[:-1]
        trajectories.append(np.split(buffer[arguments.ints[b, first] : arguments.ints[b, last]], split))
    return q, lengths, trajectories, delta if batch.policy else None
