"""The compiled engine: the C step loop of ``legibility/engines/_kernel.c``.

The C loop cannot call Python, so it does not call ``legibility.rule``: it
repeats each expression of the rule (step reward, shaped target, Q-update,
Q-OBS-L's running sums and formula) in the same order, and
``tests/test_learner.py::test_batched_and_step_learners_agree_bit_for_bit``
holds it to them bit for bit. The arrays are laid out and checked here; the
C file checks their sizes again.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from legibility.engines.batch import Batch, Trained
from legibility.observers import LegibilityObserver
from legibility.randomness import explore_threshold

try:
    from legibility.engines import _kernel
except ImportError:  # built without a C compiler: the numpy engine does the work
    _kernel = None

#: Sessions per call of the compiled loop: small enough to balance the threads
#: and report progress often, large enough that a call's overhead is nothing.
_CHUNK = 16


def compiled_available() -> bool:
    """Whether the compiled step loop was built."""
    return _kernel is not None


def compiled_layout(batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Per session the observer kind and the row of its O-hat table, and the
    stacked tables; None when an observer is not one the compiled loop knows."""
    assert _kernel is not None
    # Row 0 is Q-L's zeros, so that every session (Q-OBS-L too) names a valid row.
    tables: list[np.ndarray] = [batch.tables.zeros]
    kind = np.full(len(batch.specs), _kernel.OBSERVER_CELL_TABLE, dtype=np.int64)
    row = np.zeros(len(batch.specs), dtype=np.int64)
    row_of: dict[int, int] = {id(batch.tables.zeros): 0}
    for b, spec in enumerate(batch.specs):
        if isinstance(spec.observer, LegibilityObserver):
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


def train_compiled(
    batch: Batch,
    layout: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    record: bool,
    progress: Callable[[int], None] | None,
) -> Trained:
    assert _kernel is not None
    kernel = _kernel
    kind, table_row, feedback_tables = layout
    n, width, max_episodes = len(batch.specs), batch.width, batch.max_episodes()
    columns: dict[str, np.ndarray] = {
        "offset": batch.offset, "start": batch.start, "target": batch.target, "episodes": batch.episodes,
        "max_steps": batch.param("max_steps", np.int64), "observer": kind, "table": table_row,
        "trajectory": np.zeros(n, dtype=np.int64), "trajectory_end": np.zeros(n, dtype=np.int64),
        "shaping": batch.shaping, "key": batch.key, "explore_at": explore_threshold(batch.param("epsilon")),
        **{name: batch.param(name) for name in kernel.FLOAT_COLUMNS},
    }  # fmt: skip

    def table(names: tuple[str, ...], dtype: type) -> np.ndarray:
        """One row per session, the kernel's columns in its order."""
        return np.ascontiguousarray(np.column_stack([columns[name] for name in names]), dtype=dtype)

    ints, floats = table(kernel.INT_COLUMNS, np.int64), table(kernel.FLOAT_COLUMNS, np.float64)
    uints = table(kernel.UINT_COLUMNS, np.uint64)
    shared = (
        np.ascontiguousarray(batch.tables.transitions),
        np.ascontiguousarray(batch.tables.p_target),
        feedback_tables,
    )
    chunks = [slice(lo, min(lo + _CHUNK, n)) for lo in range(0, n, _CHUNK)]

    def run(q: np.ndarray, lengths: np.ndarray, trajectory: np.ndarray, report: bool) -> None:
        def train_chunk(sl: slice) -> int:
            return kernel.train(
                ints[sl], floats[sl], uints[sl], *shared, q[sl], lengths[sl], trajectory, width, max_episodes
            )

        threads = min(len(chunks), _threads())
        with ThreadPoolExecutor(max_workers=max(threads, 1)) as pool:
            for steps in pool.map(train_chunk, chunks):  # in order; each chunk as soon as it is done
                if report and progress is not None:
                    progress(steps)

    q = batch.initial_q()
    lengths = np.zeros((n, max_episodes), dtype=np.int64)
    no_trajectory = np.zeros(0, dtype=np.int64)
    if not record:
        run(q, lengths, no_trajectory, report=True)
        return q, lengths, None
    # Recording: a first pass finds how long every trajectory is, a second one
    # (the same bits again) writes them into one buffer of exactly that size.
    run(q.copy(), lengths, no_trajectory, report=False)
    points = lengths + 1  # each episode's points, its start included
    points[np.arange(max_episodes)[None, :] >= batch.episodes[:, None]] = 0
    sizes = points.sum(axis=1)
    ends = np.cumsum(sizes)
    first, last = kernel.INT_COLUMNS.index("trajectory"), kernel.INT_COLUMNS.index("trajectory_end")
    ints[:, first], ints[:, last] = ends - sizes, ends
    buffer = np.zeros(int(ends[-1]), dtype=np.int64)
    run(q, lengths, buffer, report=True)
    trajectories = []
    for b in range(n):
        split = np.cumsum(points[b, : batch.episodes[b]])[:-1]
        trajectories.append(np.split(buffer[ints[b, first] : ints[b, last]], split))
    return q, lengths, trajectories
