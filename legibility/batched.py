"""The batched fast path: thousands of learning sessions trained in lockstep.

Every session is the same learner as :class:`legibility.learner.StepLearner`
(same random numbers, same expressions, same tables), so the two agree bit
for bit; here each numpy operation advances all active sessions by one step.
Sessions are independent: when one finishes an episode it starts the next
at once, so the loop runs for as many iterations as the longest session has
steps, not for the sum of the longest episodes. Sessions are kept sorted by
observer, so each observer sees one contiguous slice per iteration, and
finished sessions are compacted away.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from legibility.environment import N_ACTIONS, Environment
from legibility.learner import first_argmax, greedy_rollouts, rollout_legibility, row_max
from legibility.observers import CellTables, Observer, Prefixes
from legibility.parameters import LearningParameters
from legibility.randomness import (
    explore_and_action,
    explore_threshold,
    initial_q_table,
    step_bits,
    stream_key,
)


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


def _param_array(specs: Sequence[SessionSpec], name: str, dtype: type = np.float64) -> np.ndarray:
    return np.array([getattr(s.params, name) for s in specs], dtype=dtype)


def train_sessions(
    specs: Sequence[SessionSpec],
    *,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
) -> BatchResult:
    """Train every session to its last episode, then evaluate it greedily.

    ``progress`` is called with the number of agent steps done since its last call.
    """
    n = len(specs)
    envs: list[Environment] = []
    for spec in specs:
        if spec.env not in envs:
            envs.append(spec.env)
    tables = CellTables(envs)
    width = max(env.n_cells for env in envs) if envs else 1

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
    sorted_specs = [specs[i] for i in order]

    # ---- per-session state, in sorted order
    env_index = np.array([envs.index(s.env) for s in sorted_specs], dtype=np.int64)
    start = np.array([s.env.start_index for s in sorted_specs], dtype=np.int64)
    st = _Sessions(
        sid=np.arange(n),  # position in sorted order
        group=group_of[order],
        offset=tables.offsets[env_index],
        start=start,
        target=np.array([s.env.target_index for s in sorted_specs], dtype=np.int64),
        episodes=np.array([s.episodes for s in sorted_specs], dtype=np.int64),
        key=np.array([stream_key(s.seed, s.run) for s in sorted_specs], dtype=np.uint64),
        alpha=_param_array(sorted_specs, "alpha"),
        gamma=_param_array(sorted_specs, "gamma"),
        explore_at=explore_threshold(_param_array(sorted_specs, "epsilon")),
        beta=np.array([s.params.beta for s in sorted_specs]),
        r_goal=_param_array(sorted_specs, "reward_goal"),
        r_step=_param_array(sorted_specs, "reward_step"),
        r_revisit=_param_array(sorted_specs, "reward_revisit"),
        max_steps=_param_array(sorted_specs, "max_steps", np.int64),
        q=np.zeros((n, width, N_ACTIONS)),
        pos=start.copy(),
        step=np.zeros(n, dtype=np.int64),
        episode=np.zeros(n, dtype=np.int64),
        visited=np.zeros((n, width), dtype=bool),
        p_sum=np.zeros(n),
        kp_sum=np.zeros(n),
    )
    for b, s in enumerate(sorted_specs):
        p = s.params
        st.q[b, : s.env.n_cells] = initial_q_table(
            s.seed, s.run, s.env.n_cells, N_ACTIONS, p.q_init_low, p.q_init_high
        )
    st.p_start = tables.p_target[st.offset + start]
    st.p_sum[:] = st.p_start
    st.visited[np.arange(n), start] = True

    # ---- outputs, in sorted order
    q_out = np.zeros_like(st.q)
    lengths_out = np.zeros((n, int(st.episodes.max(initial=0))), dtype=np.int64)
    trajectories: list[list[list[int]]] | None = [[[int(start[b])]] for b in range(n)] if record else None

    def group_slices() -> list[tuple[Observer, slice]]:
        bounds = np.searchsorted(st.group, np.arange(len(observers) + 1))
        return [
            (observers[g], slice(bounds[g], bounds[g + 1]))
            for g in range(len(observers))
            if bounds[g + 1] > bounds[g]
        ]

    slices = group_slices()
    o_hat = np.empty(n)
    base = np.arange(0)
    alive = n  # sessions still training; finished ones idle until the next compaction
    pending_progress = 0
    while alive:
        active = len(st.sid)
        if len(base) != active:  # flat row offsets into q ([sessions * width, 4]) and visited
            base = np.arange(active) * width
        q = st.q.reshape(-1, N_ACTIONS)
        q_flat = st.q.reshape(-1)
        visited = st.visited.reshape(-1)
        bits = step_bits(st.key, st.episode, st.step)
        explore, random_action = explore_and_action(bits, st.explore_at)
        here = base + st.pos
        action = np.where(explore, random_action, first_argmax(np.take(q, here, axis=0)))
        nxt = tables.transitions[st.offset + st.pos, action]
        there = base + nxt
        terminated = nxt == st.target
        reward = np.where(terminated, st.r_goal, np.where(visited[there], st.r_revisit, st.r_step))
        k = st.step + 1
        p = tables.p_target[st.offset + nxt]
        st.p_sum += p
        st.kp_sum += k * p
        for observer, sl in slices:
            o_hat[sl] = observer.feedback(
                Prefixes(tables=tables, cell=st.offset[sl] + nxt[sl], steps=k[sl],
                         p_sum=st.p_sum[sl], kp_sum=st.kp_sum[sl])
            )  # fmt: skip
        shaped = reward + st.beta * o_hat[:active]
        next_max = row_max(np.take(q, there, axis=0))
        target_value = np.where(terminated, shaped, shaped + st.gamma * next_max)
        flat = here * N_ACTIONS + action
        old = np.take(q_flat, flat)
        q_flat[flat] = old + st.alpha * (target_value - old)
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

    # ---- greedy evaluation of every session
    greedy, reached = greedy_rollouts(
        tables,
        q_out,
        env_index,
        start,
        np.array([s.env.target_index for s in sorted_specs], dtype=np.int64),
        np.array([s.env.n_cells for s in sorted_specs], dtype=np.int64),
    )
    leg = np.array(
        [rollout_legibility(tables, int(env_index[b]), greedy[b]) if reached[b] else np.nan for b in range(n)]
    )

    # ---- back to the order of the specs
    inverse = np.empty(n, dtype=np.int64)
    inverse[order] = np.arange(n)
    return BatchResult(
        q=[q_out[inverse[i], : specs[i].env.n_cells].copy() for i in range(n)],
        episode_lengths=[lengths_out[inverse[i], : specs[i].episodes].copy() for i in range(n)],
        steps_trained=lengths_out.sum(axis=1)[inverse],
        greedy=[greedy[inverse[i]] for i in range(n)],
        reached=reached[inverse],
        legibility=leg[inverse],
        trajectories=(
            [[np.array(t) for t in trajectories[inverse[i]]] for i in range(n)]
            if trajectories is not None
            else None
        ),
    )
