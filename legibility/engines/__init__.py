"""The batched fast path: thousands of learning sessions trained at once.

Every session is the same learner as :class:`legibility.learner.StepLearner`
(same random numbers, same rule ``legibility.rule``, same tables), so they
agree bit for bit. Two engines train a batch:

* ``compiled`` (``legibility.engines.compiled``): the C loop of
  ``legibility/engines/_kernel.c`` (built at install when a C compiler is
  there) runs one session after another with the GIL released, chunks of the
  batch on as many threads as there are cores;
* ``numpy`` (``legibility.engines.lockstep``): the portable lockstep loop,
  where each numpy operation advances all active sessions by one step.

``auto`` takes the compiled loop when it is built and every observer is one
it knows (O-hat from a per-cell table, or the prefix's legibility of every
goal), whatever the shaping (policy shaping's Advise included).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from legibility.engines.batch import Batch, BatchResult, SessionSpec
from legibility.engines.compiled import compiled_available, compiled_layout, train_compiled
from legibility.engines.lockstep import train_lockstep
from legibility.learner import AdviseTables, greedy_rollouts, rollout_legibility
from legibility.parameters import SHAPINGS, Shaping

__all__ = ["BatchResult", "Engine", "SessionSpec", "compiled_available", "train_sessions"]

Engine = Literal["auto", "compiled", "numpy"]


def _refuse_compiled(batch: Batch) -> None:
    """Why ``engine="compiled"`` cannot train this batch."""
    if not compiled_available():
        raise ValueError("engine: the compiled step loop is not built")
    if batch.lattice:
        raise ValueError("engine: the compiled step loop runs grids (4 moves); a plane's lattice runs on numpy (or auto)")
    raise ValueError(
        "engine: an observer is neither a per-cell table nor the prefix legibility of every goal "
        "(a Q-OBS-L that knows some goals only runs on numpy)"
    )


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
    batch = Batch(specs)
    layout = compiled_layout(batch) if compiled_available() and engine != "numpy" else None
    if engine == "compiled" and layout is None:
        _refuse_compiled(batch)
    if layout is not None:
        q_out, lengths_out, trajectories, delta = train_compiled(batch, layout, record=record, progress=progress)
    else:
        q_out, lengths_out, trajectories, delta = train_lockstep(batch, record=record, progress=progress)

    advise = None
    if delta is not None:
        advise = AdviseTables(delta=delta, policy=batch.shaping == SHAPINGS.index(Shaping.POLICY),
                              temperature=batch.param("temperature"), consistency=batch.param("consistency"))  # fmt: skip
    greedy, reached = greedy_rollouts(
        batch.tables, q_out, env_index=batch.env_index, start=batch.start, target=batch.target,
        max_len=batch.n_cells, advise=advise,
    )  # fmt: skip
    legibility = np.array(
        [
            rollout_legibility(batch.tables, int(batch.env_index[b]), cells=greedy[b]) if reached[b] else np.nan
            for b in range(len(specs))
        ]
    )
    return BatchResult(
        q=[q_out[b, : spec.env.n_cells].copy() for b, spec in enumerate(specs)],  # [n_cells, n_actions]
        episode_lengths=[lengths_out[b, : spec.episodes].copy() for b, spec in enumerate(specs)],
        steps_trained=lengths_out.sum(axis=1),
        greedy=greedy,
        reached=reached,
        legibility=legibility,
        trajectories=trajectories,
        delta=None if advise is None else [
            advise.delta[b, : spec.env.n_cells].copy() if advise.policy[b] else None for b, spec in enumerate(specs)
        ],
    )
