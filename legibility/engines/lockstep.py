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
from dataclasses import dataclass, fields

import numpy as np

from legibility.engines.batch import Batch, Trained
from legibility.inference import segment_sums
from legibility.learner import state_value_table
from legibility.observers import CellTables, KnownGoals, LegibilityObserver, Observer, Prefixes, running_sums
from legibility.parameters import SHAPINGS, Shaping
from legibility.randomness import explore_and_action, explore_threshold, step_bits
from legibility.rule import (
    advise_policy,
    boltzmann_policy,
    draw_action,
    first_argmax,
    policy_label,
    q_update,
    shaped_reward,
    step_reward,
)


@dataclass
class _Sessions:
    """Per-session state, one entry per active session in observer order; ``compact`` drops the finished."""

    sid: np.ndarray
    """Position of the session in the specs."""
    group: np.ndarray
    """Index of the session's observer in ``_Observers.observers``."""
    offset: np.ndarray
    start: np.ndarray
    target: np.ndarray
    episodes: np.ndarray
    key: np.ndarray
    alpha: np.ndarray
    gamma: np.ndarray
    explore_at: np.ndarray
    beta: np.ndarray
    shaping: np.ndarray
    r_goal: np.ndarray
    r_step: np.ndarray
    r_revisit: np.ndarray
    max_steps: np.ndarray
    q: np.ndarray
    """``[sessions, width, 4]``."""
    p_start: np.ndarray
    """P(g* | s_0), where every episode's running sum starts."""
    pos: np.ndarray
    step: np.ndarray
    episode: np.ndarray
    visited: np.ndarray
    """``[sessions, width]``: cells visited in the current episode."""
    p_sum: np.ndarray
    kp_sum: np.ndarray
    time: np.ndarray
    """On a plane's lattice, the prefix's duration (``p_sum``, ``kp_sum`` are then its polyline's S0, S1)."""
    belief: np.ndarray
    """Offset of the session's P(g* | .) (its observer's ``belief_table``) in the stacked beliefs."""
    policy: np.ndarray
    """Whether the session is policy-shaped (Advise)."""
    temperature: np.ndarray
    consistency: np.ndarray
    delta: np.ndarray
    """``[sessions, width, actions]`` Delta(s, a) of policy shaping (``[sessions, 0, actions]`` when no
    session is; 4 actions on a grid, 8 on a plane's lattice)."""
    o_start: np.ndarray
    """The start alone's ``Observer.start_feedback``: what an episode's first step's label compares with."""
    o_before: np.ndarray
    """``Observer.label_feedback`` of the current prefix: what the next step's label compares with."""

    def compact(self, keep: np.ndarray) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name)[keep])


@dataclass(frozen=True)
class _Observers:
    """The batch's distinct observers; sessions are sorted by observer so each reads one slice."""

    observers: list[Observer]
    group_of: np.ndarray
    """Per spec, the index of its observer."""

    @classmethod
    def of(cls, batch: Batch) -> _Observers:
        keys: list[tuple[str, str]] = []
        observers: list[Observer] = []
        for spec in batch.specs:
            key = (type(spec.observer).__name__, repr(spec.observer))
            if key not in keys:
                keys.append(key)
                observers.append(spec.observer)
        group_of = np.array([keys.index((type(s.observer).__name__, repr(s.observer))) for s in batch.specs])
        return cls(observers, group_of)

    def slices(self, st: _Sessions) -> list[tuple[Observer, slice]]:
        bounds = np.searchsorted(st.group, np.arange(len(self.observers) + 1))
        return [
            (self.observers[g], slice(bounds[g], bounds[g + 1]))
            for g in range(len(self.observers))
            if bounds[g + 1] > bounds[g]
        ]


class _Beliefs:
    """The observers' P(g* | .) tables stacked (every goal's first), for the running sums."""

    def __init__(self, batch: Batch) -> None:
        tables = batch.tables
        stacked: list[np.ndarray] = [tables.p_target]
        row_of: dict[int, int] = {id(tables.p_target): 0}
        #: the goals each row's observer knows (a lattice's segments are stacked in the same rows)
        self.known: list[KnownGoals] = [None]
        base = np.empty(len(batch.specs), dtype=np.int64)
        start_o = np.empty(len(batch.specs))
        for b, spec in enumerate(batch.specs):
            table = spec.observer.belief_table(tables)
            row = row_of.setdefault(id(table), len(stacked))
            if row == len(stacked):
                stacked.append(table)
                self.known.append(getattr(spec.observer, "known_goals", None))
            base[b] = row * tables.n_cells + batch.offset[b]
            start_o[b] = spec.observer.start_feedback(tables, np.array([batch.offset[b] + batch.start[b]]))[0]
        self.table = stacked[0] if len(stacked) == 1 else np.concatenate(stacked)
        self.base = base
        self.start_feedback = start_o

    def segments(self, tables: CellTables) -> tuple[np.ndarray, np.ndarray]:
        """A lattice's move durations and, row by row of the beliefs, its observer's (A, B) per
        move: a session's edge (s, a) is at ``belief + s`` as its P is."""
        integrals = [tables.segment_integrals(known) for known in self.known]
        return tables.segments[0], integrals[0] if len(integrals) == 1 else np.concatenate(integrals)


def _sessions(batch: Batch, order: np.ndarray, *, group_of: np.ndarray, beliefs: _Beliefs) -> _Sessions:
    """Every session at the start of its first episode, in ``order``."""
    n, start = len(order), batch.start[order]
    # a polyline's sums start at 0 (the start alone lasts no time); a grid's at P(g* | s_0)
    p_start = np.zeros(n) if batch.lattice else beliefs.table[beliefs.base[order] + start]
    policy = batch.shaping[order] == SHAPINGS.index(Shaping.POLICY)
    visited = np.zeros((n, batch.width), dtype=bool)
    visited[np.arange(n), start] = True
    return _Sessions(
        sid=order, group=group_of[order], offset=batch.offset[order], start=start,
        target=batch.target[order], episodes=batch.episodes[order], key=batch.key[order],
        alpha=batch.param("alpha")[order], gamma=batch.param("gamma")[order],
        explore_at=explore_threshold(batch.param("epsilon"))[order], beta=batch.param("beta")[order],
        shaping=batch.shaping[order], r_goal=batch.param("reward_goal")[order],
        r_step=batch.param("reward_step")[order], r_revisit=batch.param("reward_revisit")[order],
        max_steps=batch.param("max_steps", np.int64)[order], q=batch.initial_q()[order], p_start=p_start,
        pos=start.copy(), step=np.zeros(n, dtype=np.int64), episode=np.zeros(n, dtype=np.int64),
        visited=visited, p_sum=p_start.copy(), kp_sum=np.zeros(n), time=np.zeros(n), belief=beliefs.base[order],
        policy=policy, temperature=batch.param("temperature")[order], consistency=batch.param("consistency")[order],
        delta=np.zeros((n, batch.width if policy.any() else 0, batch.n_actions), dtype=np.int64),
        o_start=beliefs.start_feedback[order], o_before=beliefs.start_feedback[order].copy(),
    )  # fmt: skip


class _Shaper:
    """Each session's shaped reward (``legibility.rule.shaped_reward``) in its own form."""

    def __init__(self, batch: Batch, observers: _Observers, *, st: _Sessions) -> None:
        potential = SHAPINGS.index(Shaping.POTENTIAL)
        self.forms = [(code, name) for code, name in enumerate(SHAPINGS) if (batch.shaping == code).any()]
        # Potential shaping reads each observer's value of the cell a step leaves.
        self.state_tables = [
            state_value_table(obs, batch.tables) if (st.shaping[st.group == g] == potential).any() else None
            for g, obs in enumerate(observers.observers)
        ]
        self.o_here = np.zeros(len(st.sid))

    def shaped(
        self, st: _Sessions, slices: list[tuple[Observer, slice]], *, reward: np.ndarray, o_hat: np.ndarray,
        terminated: np.ndarray,
    ) -> np.ndarray:  # fmt: skip
        if len(self.forms) == 1 and self.forms[0][1] != "potential":  # one form: one expression
            result: np.ndarray = shaped_reward(self.forms[0][1], reward, o_hat=o_hat, beta=st.beta, gamma=st.gamma)
            return result
        active = len(st.sid)
        for _, sl in slices:  # each slice is one observer's group
            table = self.state_tables[int(st.group[sl.start])]
            if table is not None:
                self.o_here[sl] = table[st.offset[sl] + st.pos[sl]]
        shaped = np.empty(active)
        for code, name in self.forms:
            value = shaped_reward(
                name, reward, o_hat=o_hat, beta=st.beta, gamma=st.gamma, o_hat_here=self.o_here[:active],
                terminated=terminated,
            )  # fmt: skip
            shaped = np.where(st.shaping == code, value, shaped)
        return shaped


def _advise_actions(st: _Sessions, action: np.ndarray, *, bits: np.ndarray, q_rows: np.ndarray) -> np.ndarray:
    """Policy-shaped sessions draw from Advise's product of their Boltzmann policy and the
    feedback policy (``rule.advise_policy``) with u = the top 53 bits 2^-53; the others keep
    the epsilon-greedy ``action``."""
    rows = np.flatnonzero(st.policy)
    if not len(rows):
        return action
    combined = advise_policy(boltzmann_policy(q_rows[rows], st.temperature[rows]), st.delta[rows, st.pos[rows]],
                             st.consistency[rows])  # fmt: skip
    u = (bits[rows] >> np.uint64(11)).astype(np.float64) * 2.0**-53
    action = action.copy()
    action[rows] = draw_action(combined, u)
    return action


def _step(
    st: _Sessions, tables: CellTables, *, slices: list[tuple[Observer, slice]], shaper: _Shaper,
    o_hat: np.ndarray, base: np.ndarray, beliefs: np.ndarray, segments: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Advance every active session by one step of the rule; returns s' and whether it is the target.

    ``base`` is each session's flat row offset into q (``[sessions * width, actions]``) and visited.
    ``segments`` (a plane's lattice whose Q-OBS-L needs them: ``CellTables.segments``) make the
    running sums the polyline's.
    """
    active = len(st.sid)
    actions = st.q.shape[2]
    q, visited = st.q.reshape(-1, actions), st.visited.reshape(-1)
    bits = step_bits(st.key, st.episode, st.step)
    explore, random_action = explore_and_action(bits, st.explore_at, actions=actions)
    here = base + st.pos
    q_rows = np.take(q, here, axis=0)
    action = np.where(explore, random_action, first_argmax(q_rows))
    if st.delta.shape[1]:  # some session is policy-shaped
        action = _advise_actions(st, action, bits=bits, q_rows=q_rows)
    nxt = tables.transitions[st.offset + st.pos, action]
    there = base + nxt
    terminated = nxt == st.target
    reward = step_reward(terminated, visited[there], r_goal=st.r_goal, r_step=st.r_step, r_revisit=st.r_revisit)
    k = st.step + 1
    if segments is not None:  # the integrals of each session's observer's P (its known goals')
        st.time, st.p_sum, st.kp_sum = segment_sums(st.time, st.p_sum, st.kp_sum,
                                                    duration=segments[0][st.offset + st.pos, action],
                                                    integrals=segments[1][st.belief + st.pos, action])  # fmt: skip
    else:
        st.p_sum, st.kp_sum = running_sums(st.p_sum, st.kp_sum, steps=k, p=beliefs[st.belief + nxt])
    labelled = st.delta.shape[1] > 0  # some session is policy-shaped: its label needs label_feedback
    o_label = np.empty(active) if labelled else o_hat
    for observer, sl in slices:
        prefixes = Prefixes(tables=tables, cell=st.offset[sl] + nxt[sl], steps=k[sl], p_sum=st.p_sum[sl],
                            kp_sum=st.kp_sum[sl], time=None if segments is None else st.time[sl])  # fmt: skip
        o_hat[sl] = observer.feedback(prefixes)
        if labelled:
            o_label[sl] = observer.label_feedback(prefixes)
    shaped = shaper.shaped(st, slices, reward=reward, o_hat=o_hat[:active], terminated=terminated)
    q_update(q, here, actions=action, next_rows=there, shaped=shaped, terminated=terminated,
             alpha=st.alpha, gamma=st.gamma)  # fmt: skip
    if labelled:  # policy shaping: the step's label, label_feedback after against before
        rows = np.flatnonzero(st.policy)
        label = policy_label(o_label[rows], st.o_before[rows])
        st.delta.reshape(-1, actions)[rows * st.delta.shape[1] + st.pos[rows], action[rows]] += label
        st.o_before = o_label[:active].copy()
    visited[there] = True
    st.pos, st.step = nxt, k
    return nxt, terminated


def _end_episodes(
    st: _Sessions, ended: np.ndarray, *, lengths_out: np.ndarray, trajectories: list[list[list[int]]] | None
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
    st.time[ended] = 0.0
    st.o_before[ended] = st.o_start[ended]
    if trajectories is not None:
        for b in ended[st.episode[ended] < st.episodes[ended]]:
            trajectories[st.sid[b]].append([int(st.start[b])])


def train_lockstep(batch: Batch, *, record: bool, progress: Callable[[int], None] | None) -> Trained:
    """Train every session of the batch to its last episode, all of them in lockstep."""
    n = len(batch.specs)
    observers = _Observers.of(batch)
    beliefs = _Beliefs(batch)
    st = _sessions(batch, np.argsort(observers.group_of, kind="stable"), group_of=observers.group_of,
                   beliefs=beliefs)  # fmt: skip
    shaper = _Shaper(batch, observers, st=st)
    # a lattice's Q-OBS-L reads the polyline's sums: its edges' integrals, only when it is there
    needs_segments = batch.lattice and any(isinstance(o, LegibilityObserver) for o in observers.observers)
    segments = beliefs.segments(batch.tables) if needs_segments else None
    q_out = np.zeros_like(st.q)  # outputs in the order of the specs
    delta_out = np.zeros_like(st.delta) if st.delta.shape[1] else None
    lengths_out = np.zeros((n, batch.max_episodes()), dtype=np.int64)
    trajectories = [[[int(batch.start[b])]] for b in range(n)] if record else None
    slices, o_hat = observers.slices(st), np.empty(n)
    alive, pending_progress = n, 0  # sessions still training; finished ones idle until the next compaction
    base = np.arange(n) * batch.width
    while alive:
        active = len(st.sid)
        if len(base) != active:  # after a compaction
            base = np.arange(active) * batch.width
        nxt, terminated = _step(st, batch.tables, slices=slices, shaper=shaper, o_hat=o_hat, base=base,
                                beliefs=beliefs.table, segments=segments)  # fmt: skip
        if trajectories is not None:
            for b in np.flatnonzero(st.episode < st.episodes):
                trajectories[st.sid[b]][-1].append(int(nxt[b]))
        pending_progress += alive
        ended = np.flatnonzero(terminated | (st.step >= st.max_steps))
        if len(ended):
            _end_episodes(st, ended, lengths_out=lengths_out, trajectories=trajectories)
            finished = ended[st.episode[ended] == st.episodes[ended]]
            if len(finished):
                q_out[st.sid[finished]] = st.q[finished]
                if delta_out is not None:
                    delta_out[st.sid[finished]] = st.delta[finished]
                alive -= len(finished)
                # Compacting copies every array: do it only when a quarter idles.
                if alive == 0 or active - alive >= active // 4:
                    st.compact(st.episode < st.episodes)
                    slices = observers.slices(st)
        if progress is not None and (pending_progress >= 100_000 or (not alive and pending_progress)):
            progress(pending_progress)
            pending_progress = 0
    recorded = [[np.array(t) for t in session] for session in trajectories] if trajectories is not None else None
    return q_out, lengths_out, recorded, delta_out
