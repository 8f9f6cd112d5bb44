"""legibility.rule, the one learning rule: by hand, and a batch equals its rows one at a time."""

import numpy as np
import pytest

from legibility.rule import first_argmax, q_update, shaped_reward, step_reward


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
