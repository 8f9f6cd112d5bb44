"""The batched fast path: thousands of learning sessions trained at once.

Every session is the same learner as :class:`legibility.learner.StepLearner`
(same random numbers, same expressions, same tables), so the two agree bit
for bit. Two engines train a batch:

* ``compiled``: the C loop of ``legibility._kernel`` (built at install when a
  C compiler is there) runs one session after another with the GIL
  released, chunks of the batch on as many threads as there are cores;
* ``numpy``: the portable lockstep loop, where each numpy operation advances
  all active sessions by one step. Sessions are independent: when one
  finishes an episode it starts the next at once, so the loop runs for as
  many iterations as the longest session has steps. Sessions are kept sorted
  by observer, so each observer sees one contiguous slice per iteration, and
  finished sessions are compacted away.

``auto`` takes the compiled loop when it is built and every observer is one
it knows (O-hat from a per-cell table, or the prefix's legibility).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from legibility.environment import N_ACTIONS, Environment
from legibility.learner import greedy_rollouts, rollout_legibility, state_value_table
from legibility.observers import CellTables, LegibilityObserver, Observer, Prefixes, running_sums
from legibility.parameters import SHAPINGS, LearningParameters
from legibility.randomness import (
    explore_and_action,
    explore_threshold,
    initial_q_table,
    step_bits,
    stream_key,
)
from legibility.rule import first_argmax, q_update, shaped_reward, step_reward

try:
    from legibility import _kernel
except ImportError:  # built without a C compiler: the numpy engine does the work
    _kernel = None

Engine = Literal["auto", "compiled", "numpy"]

#: Sessions per call of the compiled loop: small enough to balance the threads
#: and report progress often, large enough that a call's overhead is nothing.
_CHUNK = 16


def compiled_available() -> bool:
    """Whether the compiled step loop was built."""
    return _kernel is not None


@dataclass(frozen=True)
class SessionSpec:
    """One learning session: a run of one observer's learner in one environment."""

    env: Environment
    observer: Observer
    seed: int
    run: int
    episodes: int
    params: LearningParameters = field(default_factory=LearningParameters)


@dataclass
class BatchResult:
    """Per session, in the order of the specs."""

    q: list[np.ndarray]
    """Final Q-table, ``[n_cells, 4]``."""
    episode_lengths: list[np.ndarray]
    """Steps of each training episode."""
    steps_trained: np.ndarray
    greedy: list[np.ndarray]
    """Greedy evaluation trajectory (local cell indices, start included)."""
    reached: np.ndarray
    legibility: np.ndarray
    """lambda of the greedy trajectory; NaN where it does not reach the target."""
    trajectories: list[list[np.ndarray]] | None = None
    """Training trajectory of every episode (only with ``record=True``)."""


class _Batch:
    """The sessions of a (non-empty) batch as arrays, in the order of the specs."""

    def __init__(self, specs: Sequence[SessionSpec]) -> None:
        self.specs = list(specs)
        self.envs: list[Environment] = list(dict.fromkeys(spec.env for spec in specs))
        self.tables = CellTables(self.envs)
        self.width = max(env.n_cells for env in self.envs)
        env_of = {env: e for e, env in enumerate(self.envs)}
        self.env_index = np.array([env_of[s.env] for s in specs], dtype=np.int64)
        self.offset = self.tables.offsets[self.env_index]
        self.start = np.array([s.env.start_index for s in specs], dtype=np.int64)
        self.target = np.array([s.env.target_index for s in specs], dtype=np.int64)
        self.n_cells = np.array([s.env.n_cells for s in specs], dtype=np.int64)
        self.episodes = np.array([s.episodes for s in specs], dtype=np.int64)
        self.key = np.array([stream_key(s.seed, s.run) for s in specs], dtype=np.uint64)
        #: index of each session's shaping in SHAPINGS (the compiled loop's codes too)
        self.shaping = np.array([SHAPINGS.index(s.params.shaping) for s in specs], dtype=np.int64)
        for s in specs:
            if s.params.shaping == "potential":
                state_value_table(s.observer, self.tables)  # refuses a prefix-based observer

    def param(self, name: str, dtype: type = np.float64) -> np.ndarray:
        return np.array([getattr(s.params, name) for s in self.specs], dtype=dtype)

    def initial_q(self) -> np.ndarray:
        q = np.zeros((len(self.specs), self.width, N_ACTIONS))
        drawn: dict[tuple[int, int, int, float, float], int] = {}  # same draw -> copy the first row
        for b, s in enumerate(self.specs):
            p, n_cells = s.params, s.env.n_cells
            same = drawn.setdefault((s.seed, s.run, n_cells, p.q_init_low, p.q_init_high), b)
            q[b, :n_cells] = (
                q[same, :n_cells]
                if same != b
                else initial_q_table(s.seed, s.run, n_cells, N_ACTIONS, p.q_init_low, p.q_init_high)
            )
        return q

    def max_episodes(self) -> int:
        return int(self.episodes.max(initial=0))

    def compiled_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Per session the observer kind and the row of its O-hat table, and the
        stacked tables; None when an observer is not one the compiled loop knows."""
        assert _kernel is not None
        # Row 0 is Q-L's zeros, so that every session (Q-OBS-L too) names a valid row.
        tables: list[np.ndarray] = [self.tables.zeros]
        kind = np.full(len(self.specs), _kernel.OBSERVER_CELL_TABLE, dtype=np.int64)
        row = np.zeros(len(self.specs), dtype=np.int64)
        row_of: dict[int, int] = {id(self.tables.zeros): 0}
        for b, spec in enumerate(self.specs):
            if isinstance(spec.observer, LegibilityObserver):
                kind[b] = _kernel.OBSERVER_LEGIBILITY
                continue
            table = spec.observer.cell_table(self.tables)
            if table is None:
                return None
            if np.shape(table) != (self.tables.n_cells,):
                raise ValueError(
                    f"{spec.observer!r}.cell_table: shape {np.shape(table)}, expected ({self.tables.n_cells},)"
                )
            row[b] = row_of.setdefault(id(table), len(tables))
            if row[b] == len(tables):
                tables.append(table)
        return kind, row, np.ascontiguousarray(np.stack(tables))


class _Sessions:
    """Per-session state arrays, one entry per active session; ``compact`` drops the finished."""

    def __init__(self, **arrays: np.ndarray) -> None:
        self.__dict__.update(arrays)

    def compact(self, keep: np.ndarray) -> None:
        for name, values in list(vars(self).items()):
            setattr(self, name, values[keep])


def _end_episodes(
    st: _Sessions,
    ended: np.ndarray,
    lengths_out: np.ndarray,
    trajectories: list[list[list[int]]] | None,
) -> None:
    """Record the length of each ended episode and reset those sessions to the start."""
    live = ended[st.episode[ended] < st.episodes[ended]]
    lengths_out[st.sid[live], st.episode[live]] = st.step[live]
    st.episode[ended] += 1
    st.pos[ended] = st.start[ended]
    st.step[ended] = 0
    st.visited[ended] = False
    st.visited[ended, st.start[ended]] = True
    st.p_sum[ended] = st.p_start[ended]
    st.kp_sum[ended] = 0.0
    if trajectories is not None:
        for b in ended[st.episode[ended] < st.episodes[ended]]:
            trajectories[st.sid[b]].append([int(st.start[b])])


def train_sessions(
    specs: Sequence[SessionSpec],
    *,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
    engine: Engine = "auto",
) -> BatchResult:
    """Train every session to its last episode, then evaluate it greedily.

    ``progress`` is called with the number of agent steps done since its last
    call. ``engine`` picks the step loop (module docstring); both give the
    same bits.
    """
    if not specs:
        return BatchResult(
            q=[], episode_lengths=[], steps_trained=np.zeros(0, dtype=np.int64), greedy=[],
            reached=np.zeros(0, dtype=bool), legibility=np.zeros(0), trajectories=[] if record else None,
        )  # fmt: skip
    batch = _Batch(specs)
    layout = batch.compiled_layout() if _kernel is not None and engine != "numpy" else None
    if engine == "compiled" and layout is None:
        raise ValueError(
            "engine: the compiled step loop is not built"
            if _kernel is None
            else "engine: an observer is neither a per-cell table nor the prefix legibility"
        )
    if layout is not None:
        q_out, lengths_out, trajectories = _train_compiled(batch, layout, record=record, progress=progress)
    else:
        q_out, lengths_out, trajectories = _train_numpy(batch, record=record, progress=progress)

    greedy, reached = greedy_rollouts(
        batch.tables, q_out, batch.env_index, batch.start, batch.target, batch.n_cells
    )
    legibility = np.array(
        [
            rollout_legibility(batch.tables, int(batch.env_index[b]), greedy[b]) if reached[b] else np.nan
            for b in range(len(specs))
        ]
    )
    return BatchResult(
        q=[q_out[b, : spec.env.n_cells].copy() for b, spec in enumerate(specs)],
        episode_lengths=[lengths_out[b, : spec.episodes].copy() for b, spec in enumerate(specs)],
        steps_trained=lengths_out.sum(axis=1),
        greedy=greedy,
        reached=reached,
        legibility=legibility,
        trajectories=trajectories,
    )


Trained = tuple[np.ndarray, np.ndarray, list[list[np.ndarray]] | None]
"""Final Q-tables ``[n, width, 4]``, episode lengths ``[n, max episodes]`` and the
recorded trajectories, in the order of the specs."""


def _threads() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _train_compiled(
    batch: _Batch,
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


def _mixed_shaping(
    st: _Sessions,
    shapings: list[tuple[int, str]],
    state_tables: list[np.ndarray | None],
    slices: list[tuple[Observer, slice]],
    reward: np.ndarray,
    o_hat: np.ndarray,
    o_here: np.ndarray,
    terminated: np.ndarray,
) -> np.ndarray:
    """Each session's shaped reward when the batch mixes forms or uses potential shaping."""
    active = len(st.sid)
    for _, sl in slices:  # each slice is one observer's group (group_slices)
        table = state_tables[int(st.group[sl.start])]
        if table is not None:
            o_here[sl] = table[st.offset[sl] + st.pos[sl]]
    shaped = np.empty(active)
    for code, name in shapings:
        chosen = st.shaping == code
        value = shaped_reward(
            name,
            reward,
            o_hat,
            beta=st.beta,
            gamma=st.gamma,
            o_hat_here=o_here[:active],
            terminated=terminated,
        )
        shaped = np.where(chosen, value, shaped)
    return shaped


def _train_numpy(batch: _Batch, *, record: bool, progress: Callable[[int], None] | None) -> Trained:
    specs, tables, width = batch.specs, batch.tables, batch.width
    n = len(specs)
    # Sort by observer so that each observer reads one contiguous slice.
    group_keys: list[tuple[str, str]] = []
    observers: list[Observer] = []
    for spec in specs:
        key = (type(spec.observer).__name__, repr(spec.observer))
        if key not in group_keys:
            group_keys.append(key)
            observers.append(spec.observer)
    group_of = np.array([group_keys.index((type(s.observer).__name__, repr(s.observer))) for s in specs])
    order = np.argsort(group_of, kind="stable")

    # ---- per-session state, in sorted order; sid is the position in the specs
    start = batch.start[order]
    st = _Sessions(
        sid=order,
        group=group_of[order],
        offset=batch.offset[order],
        start=start,
        target=batch.target[order],
        episodes=batch.episodes[order],
        key=batch.key[order],
        alpha=batch.param("alpha")[order],
        gamma=batch.param("gamma")[order],
        explore_at=explore_threshold(batch.param("epsilon"))[order],
        beta=batch.param("beta")[order],
        shaping=batch.shaping[order],
        r_goal=batch.param("reward_goal")[order],
        r_step=batch.param("reward_step")[order],
        r_revisit=batch.param("reward_revisit")[order],
        max_steps=batch.param("max_steps", np.int64)[order],
        q=batch.initial_q()[order],
        pos=start.copy(),
        step=np.zeros(n, dtype=np.int64),
        episode=np.zeros(n, dtype=np.int64),
        visited=np.zeros((n, width), dtype=bool),
        p_sum=np.zeros(n),
        kp_sum=np.zeros(n),
    )
    st.p_start = tables.p_target[st.offset + start]
    st.p_sum[:] = st.p_start
    st.visited[np.arange(n), start] = True

    # ---- outputs, in the order of the specs
    q_out = np.zeros_like(st.q)
    lengths_out = np.zeros((n, batch.max_episodes()), dtype=np.int64)
    trajectories: list[list[list[int]]] | None = (
        [[[int(batch.start[b])]] for b in range(n)] if record else None
    )

    def group_slices() -> list[tuple[Observer, slice]]:
        bounds = np.searchsorted(st.group, np.arange(len(observers) + 1))
        return [
            (observers[g], slice(bounds[g], bounds[g + 1]))
            for g in range(len(observers))
            if bounds[g + 1] > bounds[g]
        ]

    slices = group_slices()
    o_hat = np.empty(n)
    # Potential shaping reads each observer's value of the cell a step leaves.
    potential = SHAPINGS.index("potential")
    shapings = [(code, name) for code, name in enumerate(SHAPINGS) if (batch.shaping == code).any()]
    state_tables = [
        state_value_table(obs, tables) if (st.shaping[st.group == g] == potential).any() else None
        for g, obs in enumerate(observers)
    ]
    o_here = np.zeros(n)
    base = np.arange(0)
    alive = n  # sessions still training; finished ones idle until the next compaction
    pending_progress = 0
    while alive:
        active = len(st.sid)
        if len(base) != active:  # flat row offsets into q ([sessions * width, 4]) and visited
            base = np.arange(active) * width
        q = st.q.reshape(-1, N_ACTIONS)
        visited = st.visited.reshape(-1)
        bits = step_bits(st.key, st.episode, st.step)
        explore, random_action = explore_and_action(bits, st.explore_at)
        here = base + st.pos
        action = np.where(explore, random_action, first_argmax(np.take(q, here, axis=0)))
        nxt = tables.transitions[st.offset + st.pos, action]
        there = base + nxt
        terminated = nxt == st.target
        reward = step_reward(terminated, visited[there], r_goal=st.r_goal, r_step=st.r_step,
                             r_revisit=st.r_revisit)  # fmt: skip
        k = st.step + 1
        st.p_sum, st.kp_sum = running_sums(st.p_sum, st.kp_sum, steps=k, p=tables.p_target[st.offset + nxt])
        for observer, sl in slices:
            o_hat[sl] = observer.feedback(
                Prefixes(tables=tables, cell=st.offset[sl] + nxt[sl], steps=k[sl],
                         p_sum=st.p_sum[sl], kp_sum=st.kp_sum[sl])
            )  # fmt: skip
        if len(shapings) == 1 and shapings[0][1] != "potential":  # one form: one expression
            shaped = shaped_reward(shapings[0][1], reward, o_hat[:active], beta=st.beta, gamma=st.gamma)
        else:
            shaped = _mixed_shaping(st, shapings, state_tables, slices, reward, o_hat[:active], o_here,
                                    terminated)  # fmt: skip
        q_update(q, here, actions=action, next_rows=there, shaped=shaped, terminated=terminated,
                 alpha=st.alpha, gamma=st.gamma)  # fmt: skip
        visited[there] = True
        if trajectories is not None:
            for b in np.flatnonzero(st.episode < st.episodes):
                trajectories[st.sid[b]][-1].append(int(nxt[b]))
        st.pos = nxt
        st.step = k
        pending_progress += alive

        ended = np.flatnonzero(terminated | (k >= st.max_steps))
        if len(ended):
            _end_episodes(st, ended, lengths_out, trajectories)
            finished = ended[st.episode[ended] == st.episodes[ended]]
            if len(finished):
                q_out[st.sid[finished]] = st.q[finished]
                alive -= len(finished)
                # Compacting copies every array: do it only when a quarter idles.
                if alive == 0 or active - alive >= active // 4:
                    st.compact(st.episode < st.episodes)
                    slices = group_slices()
        if progress is not None and pending_progress >= 100_000:
            progress(pending_progress)
            pending_progress = 0
    if progress is not None and pending_progress:
        progress(pending_progress)
    recorded = (
        [[np.array(t) for t in session] for session in trajectories] if trajectories is not None else None
    )
    return q_out, lengths_out, recorded
