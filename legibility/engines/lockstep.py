"""The numpy engine: the portable lockstep loop of the batched fast path.

Each numpy operation advances all active sessions by one step, through the
rule of ``legibility.rule``. Sessions are independent: when one finishes an
episode it starts the next at once, so the loop runs for as many iterations
as the longest session has steps. Sessions are kept sorted by observer, so
each observer sees one contiguous slice per iteration, and finished sessions
are compacted away.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from legibility.engines.batch import Batch, Trained
from legibility.environment import N_ACTIONS
from legibility.learner import state_value_table
from legibility.observers import Observer, Prefixes, running_sums
from legibility.parameters import SHAPINGS
from legibility.randomness import explore_and_action, explore_threshold, step_bits
from legibility.rule import first_argmax, q_update, shaped_reward, step_reward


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


def train_lockstep(batch: Batch, *, record: bool, progress: Callable[[int], None] | None) -> Trained:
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
