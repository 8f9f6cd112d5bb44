"""legibility.rule, the one learning rule: by hand, and a batch equals its rows one at a time;
its scalar twins (``*_one``, the single learner's), and those of the step draw and of Q-OBS-L's
formula, bit for bit against the array forms."""

import itertools
import struct

import numpy as np
import pytest

from legibility.inference import prefix_legibility
from legibility.observers import prefix_legibility_one
from legibility.parameters import SHAPINGS
from legibility.randomness import explore_and_action, explore_and_action_one, step_bits, step_bits_one
from legibility.rule import (
    first_argmax,
    first_argmax_one,
    maximum_one,
    q_update,
    q_update_one,
    shaped_reward,
    shaped_reward_one,
    step_reward,
    step_reward_one,
)


def test_step_reward_by_hand_for_scalars_and_arrays():
    rewards = dict(r_goal=1.0, r_step=-0.01, r_revisit=-0.05)
    assert float(step_reward(True, True, **rewards)) == 1.0  # the target wins over a revisit
    assert float(step_reward(False, True, **rewards)) == -0.05
    assert float(step_reward(False, False, **rewards)) == -0.01
    batch = step_reward(np.array([True, False, False]), np.array([False, True, False]), **rewards)
    assert batch.tolist() == [1.0, -0.05, -0.01]


def test_q_update_on_a_batch_equals_the_update_row_by_row():
    rng = np.random.default_rng(3)
    q = rng.uniform(size=(6, 4))
    rows, actions, next_rows = np.array([0, 2, 5]), np.array([1, 3, 0]), np.array([2, 4, 1])
    terminated = np.array([False, True, False])
    shaped, alpha, gamma = np.array([0.2, 1.0, -0.1]), 0.1, 0.9
    expected = q.copy()
    for row, a, nxt, done, r in zip(rows, actions, next_rows, terminated, shaped, strict=True):
        target = r if done else r + gamma * q[nxt].max()
        expected[row, a] = q[row, a] + alpha * (target - q[row, a])
    q_update(q, rows, actions=actions, next_rows=next_rows, shaped=shaped, terminated=terminated,
             alpha=alpha, gamma=gamma)  # fmt: skip
    assert q.tobytes() == expected.tobytes()


def test_q_update_refuses_a_table_it_could_not_write_through():
    q = np.zeros((4, 8))[:, ::2]  # a strided view: a flat reshape would be a copy
    with pytest.raises(ValueError, match="q: must be C-contiguous"):
        q_update(q, np.array([0]), actions=np.array([0]), next_rows=np.array([1]), shaped=1.0,
                 terminated=False, alpha=0.5, gamma=0.9)  # fmt: skip


def test_first_argmax_keeps_the_lowest_index_on_ties_like_argmax():
    rows = np.array([[0, 0, 0, 0], [1, 2, 2, 0], [0, 1, 0, 1], [3, 1, 3, 3], [0, 0, 0, 5]], dtype=float)
    assert first_argmax(rows).tolist() == np.argmax(rows, axis=1).tolist() == [0, 1, 1, 0, 3]


def test_shaped_reward_forms_by_hand_and_an_unknown_form_by_name():
    assert shaped_reward("paper", -0.01, o_hat=0.5, beta=2.0, gamma=0.9) == pytest.approx(0.99)
    assert shaped_reward("cost", -0.01, o_hat=0.5, beta=2.0, gamma=0.9) == pytest.approx(-1.01)
    value = shaped_reward("potential", -0.01, o_hat=0.5, beta=2.0, gamma=0.9, o_hat_here=0.25)
    assert float(value) == pytest.approx(-0.01 + 0.9 * 1.0 - 0.5)
    with pytest.raises(ValueError, match="shaping: unknown 'linear'"):
        shaped_reward("linear", 0.0, o_hat=0.0, beta=1.0, gamma=0.9)


#: Values where a careless max, comparison or sum would differ from numpy's: signed zeros, NaN,
#: infinities, ties, subnormals, and ordinary Q-values.
SPECIAL = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1.0, 1.0, -0.2, 5e-324, 0.7300000000000001]


def bits(x: float) -> bytes:
    """The IEEE bits of a float, 0.0 and -0.0 apart; every NaN alike (IEEE leaves a NaN's sign and
    payload to the operand order the compiler picks, numpy's and Python's alike)."""
    x = float(x)
    return b"nan" if x != x else struct.pack("<d", x)


def random_floats(rng: np.random.Generator, n: int) -> list[float]:
    """Ordinary values, ties and the special ones, mixed."""
    pool = [*SPECIAL, *rng.uniform(-2, 2, size=8).tolist()]
    return [pool[i] for i in rng.integers(len(pool), size=n)]


def test_maximum_one_is_numpy_maximum_bit_for_bit_on_special_values():
    for a, b in itertools.product(SPECIAL, repeat=2):
        assert bits(maximum_one(a, b)) == bits(np.maximum(np.array([a]), np.array([b]))[0]), (a, b)


def test_first_argmax_one_is_first_argmax_on_every_row_of_special_values():
    rows = np.array(list(itertools.product([0.0, -0.0, float("nan"), 1.0, 2.0], repeat=4)))
    expected = first_argmax(rows)
    flat = rows.reshape(-1).tolist()
    assert [first_argmax_one(flat, r) for r in range(len(rows))] == expected.tolist()


@pytest.mark.parametrize("seed", range(3))
@np.errstate(all="ignore")
def test_q_update_one_is_q_update_of_a_batch_of_one_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for _ in range(400):
        q = np.array(random_floats(rng, 12)).reshape(3, 4)
        row, nxt, action = int(rng.integers(3)), int(rng.integers(3)), int(rng.integers(4))
        shaped, alpha, gamma = random_floats(rng, 1)[0], float(rng.uniform(0.01, 1)), float(rng.uniform(0, 1))
        terminated = bool(rng.integers(2))
        expected = q.copy()
        q_update(expected, np.array([row]), actions=np.array([action]), next_rows=np.array([nxt]),
                 shaped=shaped, terminated=terminated, alpha=alpha, gamma=gamma)  # fmt: skip
        flat = q.reshape(-1).tolist()
        q_update_one(flat, row, action=action, next_row=nxt, shaped=shaped, terminated=terminated,
                     alpha=alpha, gamma=gamma)  # fmt: skip
        assert [bits(v) for v in flat] == [bits(v) for v in expected.reshape(-1)]


@np.errstate(all="ignore")  # inf - inf and the like, on purpose
def test_step_and_shaped_reward_ones_are_the_array_forms_bit_for_bit():
    rng = np.random.default_rng(4)
    for _ in range(300):
        r_goal, r_step, r_revisit, o_hat, beta, gamma, here = random_floats(rng, 7)
        for terminated, revisit in itertools.product([False, True], repeat=2):
            rewards = dict(r_goal=r_goal, r_step=r_step, r_revisit=r_revisit)
            reward = step_reward_one(terminated, revisit, **rewards)
            assert bits(reward) == bits(step_reward(terminated, revisit, **rewards))
            for shaping in SHAPINGS:
                form = dict(o_hat=o_hat, beta=beta, gamma=gamma, o_hat_here=here, terminated=terminated)
                one = shaped_reward_one(shaping, reward, **form)
                assert bits(one) == bits(shaped_reward(shaping, np.float64(reward), **form)), shaping
    with pytest.raises(ValueError, match="shaping: unknown 'nope'"):
        shaped_reward_one("nope", 0.0, o_hat=0.0, beta=0.2, gamma=0.9)


def test_step_bits_one_and_its_split_are_the_numpy_draw_bit_for_bit():
    rng = np.random.default_rng(5)
    keys = [0, 1, 2**64 - 1, *rng.integers(0, 2**63, size=5).tolist()]
    counters = [(0, 0), (0, 1), (7, 999), (2**31, 2**32 - 1), (119, 1000)]
    thresholds = [0, 1, 2**52, 2**53]
    for key, (episode, step) in itertools.product(keys, counters):
        expected = step_bits(np.uint64(key), episode, step)
        one = step_bits_one(key, episode, step=step)
        assert one == int(expected)
        for threshold in thresholds:
            explore, action = explore_and_action(expected, np.uint64(threshold))
            assert explore_and_action_one(one, threshold) == (bool(explore), int(action))


def test_prefix_legibility_one_is_the_array_form_bit_for_bit():
    rng = np.random.default_rng(6)
    for steps in [1, 2, 3, 17, 999, 10**6]:
        for p_sum, kp_sum in rng.uniform(0, steps, size=(50, 2)).tolist():
            expected = prefix_legibility(np.array([steps]), p_sum=np.array([p_sum]), kp_sum=np.array([kp_sum]))
            assert bits(prefix_legibility_one(steps, p_sum=p_sum, kp_sum=kp_sum)) == bits(expected[0])
