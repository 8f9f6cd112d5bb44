"""Counter-based random numbers: every draw is a pure function of (seed, run, episode, step).

the method (docs/method.md) asks that the batched fast path and the step-by-step learner
consume identical random numbers, and that a learner restored from storage
continue exactly. A counter-based generator gives both for free: the bits for
a step are ``mix64(key(seed, run) + counter(episode, step) * GOLDEN)``, the
SplitMix64 output at that counter, so nothing but (episode, step) has to be
saved, and thousands of sessions draw in one vectorised numpy expression
(a single learner draws with the Python-int twins ``*_one``, held to them bit
for bit by ``tests/core/test_rule.py``).

The per-run key and the initial Q-table come from ``numpy.random.SeedSequence``
with ``spawn_key=(run, purpose)``, so runs are independent streams.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S32, _S11 = (np.uint64(s) for s in (30, 27, 31, 32, 11))
_Q_INIT, _STEPS = 0, 1  # purposes within one run's SeedSequence


def run_seed_sequence(seed: int, run: int, *, purpose: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(entropy=seed, spawn_key=(run, purpose))


# Run i of every condition of a protocol shares (seed, i): derive each key once.
@lru_cache(maxsize=4096)
def stream_key(seed: int, run: int) -> np.uint64:
    """The 64-bit key of one run's step stream."""
    result: np.uint64 = run_seed_sequence(seed, run, purpose=_STEPS).generate_state(1, np.uint64)[0]
    return result


def initial_q_table(seed: int, run: int, *, shape: tuple[int, int], low: float, high: float) -> np.ndarray:
    """The run's Q-table at the start (``shape``: cells x actions): i.i.d. uniform on [low, high)."""
    rng = np.random.default_rng(run_seed_sequence(seed, run, purpose=_Q_INIT))
    return rng.uniform(low, high, size=shape)


def step_bits(key: npt.ArrayLike, episode: npt.ArrayLike, step: npt.ArrayLike) -> np.ndarray:
    """64 random bits for each (key, episode, step); arrays broadcast, dtype uint64."""
    counter = (np.asarray(episode, dtype=np.uint64) << _S32) | np.asarray(step, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = np.asarray(key, dtype=np.uint64) + counter * _GOLDEN
        z = (z ^ (z >> _S30)) * _M1
        z = (z ^ (z >> _S27)) * _M2
    bits: np.ndarray = z ^ (z >> _S31)
    return bits


_MASK = (1 << 64) - 1


def step_bits_one(key: int, episode: int, *, step: int) -> int:
    """:func:`step_bits` of one (key, episode, step), on Python ints (arithmetic modulo 2^64)."""
    z = (key + (((episode << 32) | step) & _MASK) * 0x9E3779B97F4A7C15) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def explore_threshold(epsilon: float | np.ndarray) -> np.ndarray:
    """The integer form of epsilon for :func:`explore_and_action`."""
    return np.ceil(np.asarray(epsilon, dtype=np.float64) * 2.0**53).astype(np.uint64)


def explore_and_action(bits: np.ndarray, threshold: np.ndarray, *, actions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Split a step's bits into (explore?, uniformly random action of the ``actions``).

    The top 53 bits m give a uniform double u = m 2^-53 in [0, 1); explore iff
    u < epsilon, i.e. m < ceil(epsilon 2^53) (``explore_threshold``), exactly.
    The lowest bits give the random action: two of them on a grid's 4, three on a lattice's 8.
    """
    if actions & (actions - 1):
        raise ValueError(f"actions: {actions} is not a power of 2")
    return (bits >> _S11) < threshold, (bits & np.uint64(actions - 1)).astype(np.int64)


def explore_and_action_one(bits: int, threshold: int, actions: int = 4) -> tuple[bool, int]:
    """:func:`explore_and_action` of one step's bits (Python ints; ``threshold`` as an int)."""
    return (bits >> 11) < threshold, bits & (actions - 1)
