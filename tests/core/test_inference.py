import math

import numpy as np
import pytest

from legibility.environment import PRESETS, Environment
from legibility.inference import (
    goal_probabilities,
    goal_probability_table,
    legibility,
    legibility_of_probabilities,
    prefix_legibility,
)
from legibility.observers import CellTables, Prefixes, make_observer, running_sums
from tests.factories import WALLED

E = math.e


def test_goal_probability_hand_computed_env1():
    env1 = PRESETS["env1"]
    p = goal_probabilities(env1, [(8, 4), (8, 5), (8, 6)])
    # d(s0,g*) = 9, d(s0,alt) = 9; at (8,5): 8 and 10; at (8,6): 7 and 11
    np.testing.assert_allclose(p[0], [0.5, 0.5])
    np.testing.assert_allclose(p[1, 0], E / (E + 1 / E))
    np.testing.assert_allclose(p[2, 0], E**2 / (E**2 + E**-2))
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


def test_goal_probability_with_walls_and_prior():
    walled = Environment.from_dict(WALLED)
    # d(s0, g0) = 4 around the wall, d(s0, g1) = 2; at (1,1) both are 2.
    p = goal_probabilities(walled, [(2, 0), (2, 1), (1, 1)])
    np.testing.assert_allclose(p[1], [0.5, 0.5])
    np.testing.assert_allclose(p[2, 0], E**2 / (E**2 + 1))
    skewed = Environment.from_dict({**WALLED, "prior": [1, 3]})
    q = goal_probabilities(skewed, [(2, 0), (1, 1)])
    np.testing.assert_allclose(q[0], [0.25, 0.75])
    np.testing.assert_allclose(q[1, 0], 0.25 * E**2 / (0.25 * E**2 + 0.75))
    assert np.isnan(goal_probability_table(walled)[walled.index((1, 0))]).all()


def test_legibility_hand_computed():
    env1 = PRESETS["env1"]
    assert legibility(env1, [(8, 4)]) == 1.0
    assert legibility(env1, [(8, 4), (8, 5)]) == pytest.approx(0.5)
    p1 = E / (E + 1 / E)
    assert legibility(env1, [(8, 4), (8, 5), (8, 6)]) == pytest.approx((2 * 0.5 + p1) / 3)
    assert legibility_of_probabilities(np.array([0.2, 0.4, 0.9, 1.0])) == pytest.approx(
        (3 * 0.2 + 2 * 0.4 + 0.9) / 6
    )


def test_env5_straight_path_scores_0_388():
    env5 = PRESETS["env5"]
    assert legibility(env5, [(r, 4) for r in range(8, 0, -1)]) == pytest.approx(0.388, abs=5e-4)


def test_prefix_legibility_from_running_sums_equals_direct_computation():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=40)
    p_sum, kp_sum = p[0], 0.0
    for k in range(1, len(p)):
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=p[k])
        fast = prefix_legibility(np.array([k]), p_sum=np.array([p_sum]), kp_sum=np.array([kp_sum]))
        assert fast[0] == pytest.approx(legibility_of_probabilities(p[: k + 1]), rel=1e-12)


def _prefixes(env, path):
    tables = CellTables([env])
    p = tables.p_target[[env.index(c) for c in path]]
    k = np.arange(len(path))
    return Prefixes(
        tables=tables,
        cell=np.array([env.index(path[-1])]),
        steps=np.array([len(path) - 1]),
        p_sum=np.array([p.sum()]),
        kp_sum=np.array([(k * p).sum()]),
    )


def test_observers_hand_computed():
    env1 = PRESETS["env1"]
    path = [(8, 4), (8, 5), (8, 6)]
    pre = _prefixes(env1, path)
    assert make_observer("Q-L").feedback(pre)[0] == 0.0
    # Q-OBS-D at (8,6): d* = 7, d_alt = 11
    expected_d = math.exp(-0.3 * 7) / (math.exp(-0.3 * 7) + math.exp(-0.3 * 11))
    assert make_observer("Q-OBS-D").feedback(pre)[0] == pytest.approx(expected_d)
    assert make_observer("Q-OBS-D", sigma=1.0).feedback(pre)[0] == pytest.approx(1 / (1 + math.exp(-4)))
    assert make_observer("Q-OBS-P").feedback(pre)[0] == pytest.approx(E**2 / (E**2 + E**-2))
    assert make_observer("Q-OBS-L").feedback(pre)[0] == pytest.approx(legibility(env1, path))


def test_distance_observer_respects_walls():
    walled = Environment.from_dict(WALLED)
    pre = _prefixes(walled, [(2, 0), (2, 1)])
    # from (2,1): d(g0) = 3 around the wall, d(g1) = 1
    expected = math.exp(-0.9) / (math.exp(-0.9) + math.exp(-0.3))
    assert make_observer("Q-OBS-D").feedback(pre)[0] == pytest.approx(expected)


def test_unknown_algorithm_is_refused():
    with pytest.raises(ValueError, match="algorithm"):
        make_observer("Q-OBS-X")
