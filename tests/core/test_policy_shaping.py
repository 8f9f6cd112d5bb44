"""Policy shaping (Advise, Griffith et al. 2013): the combination by hand, the simulated
observers' labels, Q-L unchanged, and every learner agreeing bit for bit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from legibility.engines import SessionSpec, compiled_available, train_sessions
from legibility.environment import PRESETS, Environment
from legibility.learner import StepLearner, cell_tables
from legibility.observers import ALGORITHMS, Prefixes, make_observer, running_sums
from legibility.parameters import LearningParameters
from legibility.rule import (
    advise_policy,
    advise_policy_one,
    draw_action,
    draw_action_one,
    epsilon_greedy_policy,
    epsilon_greedy_policy_one,
    policy_label,
    policy_label_one,
)
from tests.core.test_learner import step_learner_run
from tests.factories import WALLED_GRID

WALLED = Environment.from_dict(WALLED_GRID)
POLICY = LearningParameters(shaping="policy")


def test_the_advise_combination_by_hand():
    """4 actions, Delta = [2, 0, -1, 0], C = 0.8, epsilon-greedy (0.1) with action 1 greedy.

    pi_F ~ C^D (1 - C)^(S - D), S = 1: [0.8^2 / 0.2, 0.2, 0.2^2 / 0.8, 0.2] = [3.2, 0.2, 0.05, 0.2];
    the learner's policy is [0.025, 0.925, 0.025, 0.025]; the product [0.08, 0.185, 0.00125, 0.005]
    sums to 0.27125.
    """
    q = np.array([[0.0, 1.0, 0.5, 0.5]])
    own = epsilon_greedy_policy(q, 0.1)
    assert own.tolist() == [[0.025, 0.925, 0.025, 0.025]] == [epsilon_greedy_policy_one(q.reshape(-1), 0, 0.1)]
    expected = np.array([0.08, 0.185, 0.00125, 0.005]) / 0.27125
    combined = advise_policy(own, np.array([[2, 0, -1, 0]]), 0.8)
    assert combined[0] == pytest.approx(expected, abs=1e-12)
    assert combined.sum() == pytest.approx(1.0)
    assert advise_policy_one(own[0].tolist(), [2, 0, -1, 0], 0.8) == combined[0].tolist()
    # the draw: u below 0.2949... is action 0, then action 1 up to 0.9769..., and so on
    u = np.array([0.0, 0.29, 0.30, 0.976, 0.977, 0.99, 1 - 2**-53])
    assert draw_action(np.repeat(combined, len(u), axis=0), u).tolist() == [0, 0, 1, 1, 2, 3, 3]
    # no labels (or as many for every action): pi_F is uniform and the product is the learner's policy
    assert advise_policy(own, np.array([[3, 3, 3, 3]]), 0.8)[0] == pytest.approx(own[0])


def test_the_array_and_scalar_forms_agree_bit_for_bit():
    rng = np.random.default_rng(4)
    q = rng.uniform(-1, 2, size=(500, 4))
    q[::7, 2] = q[::7, 0]  # ties
    delta = rng.integers(-40, 40, size=(500, 4))
    delta[::5] = rng.integers(-1500, 1500, size=(100, 4))  # pi_F underflowing for some actions
    eps = rng.choice([0.0, 0.1, 0.5, 1.0], size=500)
    c = rng.choice([0.55, 0.8, 0.99], size=500)
    own = epsilon_greedy_policy(q, eps)
    combined = advise_policy(own, delta, c)
    u = rng.random(500)
    actions = draw_action(combined, u)
    for i in range(500):
        own_one = epsilon_greedy_policy_one(q[i].tolist(), 0, float(eps[i]))
        assert own_one == own[i].tolist()
        one = advise_policy_one(own_one, delta[i].tolist(), float(c[i]))
        assert one == combined[i].tolist(), i
        assert draw_action_one(one, float(u[i])) == actions[i]
        assert combined[i][actions[i]] > 0
    assert np.isfinite(combined).all() and np.allclose(combined.sum(axis=1), 1.0)


def o_hat(observer, env, cells):
    """The observer's O-hat of the prefix ``cells`` (its start value for the start alone)."""
    tables = cell_tables(env)
    index = [env.index(c) for c in cells]
    if len(index) == 1:
        return float(observer.start_feedback(tables, np.array(index))[0])
    belief = observer.belief_table(tables)
    p_sum, kp_sum = belief[index[0]], 0.0
    for k in range(1, len(index)):
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=belief[index[k]])
    prefixes = Prefixes(tables=tables, cell=np.array([index[-1]]), steps=np.array([len(index) - 1]),
                        p_sum=np.array([p_sum]), kp_sum=np.array([kp_sum]))  # fmt: skip
    return float(observer.feedback(prefixes)[0])


def label(observer, env, before, step):
    return policy_label_one(o_hat(observer, env, [*before, step]), o_hat(observer, env, before))


@pytest.mark.parametrize("algorithm", ["Q-OBS-D", "Q-OBS-P"])
def test_a_cell_observer_labels_a_rise_a_fall_and_a_tie(algorithm):
    """env1: start [8, 4], target [2, 7], the alternative [2, 1], both 9 steps away. Right moves
    towards the target and away from the alternative (O-hat rises), left the other way (falls), up
    nearer to both by one (the same odds: a tie)."""
    env, observer = PRESETS["env1"], make_observer(algorithm)
    start = [(8, 4)]
    assert o_hat(observer, env, start) == 0.5
    assert label(observer, env, start, (8, 5)) == 1
    assert label(observer, env, start, (8, 3)) == -1
    assert label(observer, env, start, (7, 4)) == 0
    assert label(observer, env, [(8, 4), (8, 5)], (8, 4)) == -1  # back again: a fall


def test_q_obs_l_labels_a_step_by_the_prefix_it_extends_and_q_l_never_labels():
    """The prefix legibility gives the last point weight 0: a first step is always a tie (lambda of
    one step is P(g* | s_0), whatever the step), and a second step rises after a first step that
    raised P, falls after one that lowered it, whichever way the second step goes."""
    env, observer = PRESETS["env1"], make_observer("Q-OBS-L")
    start = [(8, 4)]
    for step in ((8, 5), (8, 3), (7, 4)):
        assert label(observer, env, start, step) == 0
    for second in ((8, 6), (7, 5), (8, 4)):
        assert label(observer, env, [(8, 4), (8, 5)], second) == 1
        assert label(observer, env, [(8, 4), (8, 3)], (second[0], 8 - second[1])) == -1
    assert label(observer, env, [(8, 4), (7, 4)], (6, 4)) == 0
    q_l = make_observer("Q-L")
    for step in ((8, 5), (8, 3), (7, 4)):
        assert label(q_l, env, start, step) == 0
    assert policy_label(np.array([0.2, 0.1, 0.1]), np.array([0.1, 0.2, 0.1])).tolist() == [1, -1, 0]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_delta_is_the_sum_of_the_labels_of_the_steps_taken(algorithm):
    env, observer = PRESETS["env2"], make_observer(algorithm)
    learner = StepLearner(env, seed=3, run=1, episodes=3, params=POLICY)
    expected = np.zeros((env.n_cells, 4), dtype=np.int64)
    for _ in range(3):
        episode = learner.episode
        while learner.episode == episode:
            snippet = learner.propose()
            assert snippet is not None
            cells = snippet.cells
            expected[snippet.indices[-2], snippet.action] += label(observer, env, list(cells[:-1]), cells[-1])
            learner.advance_with_model(observer, max_steps=1)
    state = learner.to_state()
    assert np.array_equal(np.array(state["delta"]).reshape(-1, 4), expected)
    if algorithm == "Q-L":
        assert not expected.any()
    else:
        assert expected.any()


ENGINES = ["numpy", pytest.param("compiled", marks=pytest.mark.skipif(not compiled_available(), reason="not built"))]


@pytest.mark.parametrize("engine", ENGINES)
def test_policy_shaped_q_l_is_q_l_bit_for_bit(engine):
    specs = [
        SessionSpec(PRESETS[name], make_observer("Q-L"), seed=0, run=run, episodes=60, params=params)
        for params in (LearningParameters(), POLICY)
        for name in ("env1", "env4")
        for run in range(4)
    ]
    result = train_sessions(specs, record=True, engine="numpy")
    reference = train_sessions(specs[:8], record=True, engine=engine)  # the paper's Q-L, on either engine
    assert result.trajectories is not None and reference.trajectories is not None
    for i in range(8):
        assert np.array_equal(result.q[i + 8], reference.q[i])
        assert all(np.array_equal(a, b) for a, b in zip(result.trajectories[i + 8], reference.trajectories[i],
                                                         strict=True))  # fmt: skip
        assert np.array_equal(result.greedy[i + 8], reference.greedy[i])
        assert result.delta is not None and not result.delta[i + 8].any()
    learner, _ = step_learner_run(specs[8])
    assert np.array_equal(learner.q, reference.q[0])


@pytest.mark.parametrize("known", [None, (0, 2)])
def test_the_numpy_engine_and_the_step_learner_agree_under_policy_shaping(known):
    """Every observer, some that know goals 0 and 2 only, one batch mixing the forms."""
    specs = [
        SessionSpec(env, make_observer(alg, known_goals=known), seed=5, run=run, episodes=10,
                    params=LearningParameters(shaping=shaping, consistency=c, max_steps=60, epsilon=0.2))
        for env in (PRESETS["env2"], PRESETS["env4"])
        for alg in ALGORITHMS
        for run, (shaping, c) in enumerate([("policy", 0.8), ("policy", 0.6), ("paper", 0.8), ("cost", 0.8)])
    ]  # fmt: skip
    result = train_sessions(specs, record=True, engine="auto")
    assert result.trajectories is not None and result.delta is not None
    for i, spec in enumerate(specs):
        learner, trajectories = step_learner_run(spec)
        assert np.array_equal(learner.q, result.q[i]), i
        assert trajectories == [t.tolist() for t in result.trajectories[i]]
        assert [spec.env.index(c) for c in learner.greedy().cells] == result.greedy[i].tolist()
        if spec.params.shaping == "policy":
            assert np.array_equal(np.array(learner.to_state()["delta"]).reshape(-1, 4), result.delta[i])
        else:
            assert result.delta[i] is None


def test_a_restored_policy_learner_continues_identically():
    observer = make_observer("Q-OBS-P")
    whole = StepLearner(PRESETS["env3"], seed=2, run=0, episodes=8, params=POLICY)
    whole.train(observer)
    learner = StepLearner(PRESETS["env3"], seed=2, run=0, episodes=8, params=POLICY)
    while not learner.done:
        learner.advance_with_model(observer, max_steps=37)
        text = learner.to_json()
        assert json.loads(text) == learner.to_state()
        learner = StepLearner.from_json(text)
    assert learner.q.tobytes() == whole.q.tobytes()
    assert learner.to_state()["delta"] == whole.to_state()["delta"]
    assert learner.greedy() == whole.greedy()


def test_the_compiled_loop_refuses_policy_shaping_by_name_and_auto_runs_it():
    spec = SessionSpec(PRESETS["env1"], make_observer("Q-OBS-P"), seed=0, run=0, episodes=3, params=POLICY)
    if compiled_available():
        with pytest.raises(ValueError, match="compiled step loop does not run policy shaping"):
            train_sessions([spec], engine="compiled")
    assert np.array_equal(train_sessions([spec]).q[0], train_sessions([spec], engine="numpy").q[0])


def test_feedback_under_policy_shaping_needs_a_label():
    learner = StepLearner(WALLED, seed=0, run=0, episodes=1, params=POLICY)
    learner.propose()
    with pytest.raises(ValueError, match="label: policy shaping needs"):
        learner.feedback(0.5)
    with pytest.raises(ValueError, match=r"label: 0\.5"):
        learner.feedback(0.5, label=0.5)  # type: ignore[arg-type]
    learner.feedback(0.5, label=-1)
    assert sum(learner.to_state()["delta"]) == -1
    learner.propose()
    learner.feedback(0.5, label=3)  # three people's labels of one step: positives minus negatives
    assert sum(learner.to_state()["delta"]) == 2


@pytest.mark.parametrize("bad", [0.5, 1.0, 0.2])
def test_the_consistency_must_be_between_a_half_and_one(bad):
    with pytest.raises(ValueError, match="consistency"):
        LearningParameters(shaping="policy", consistency=bad)


def test_simulate_runs_policy_shaping_and_names_the_form(cli, tmp_path):
    args = ["simulate", "--env", "env1", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "6", "--episodes", "30",
            "--json"]  # fmt: skip
    results = json.loads(cli(*args, "--shaping", "paper", "policy", "--consistency", "0.7",
                             "--figures", str(tmp_path / "fig")).stdout)["results"]  # fmt: skip
    assert [(r["shaping"], r["algorithm"], r["consistency"]) for r in results] == [
        (s, a, 0.7) for s in ("paper", "policy") for a in ("Q-L", "Q-OBS-P")
    ]
    paper_q_l, policy_q_l = results[0], results[2]
    for key in ("successes", "mean_legibility", "mean_length"):
        assert paper_q_l[key] == policy_q_l[key]
    assert (tmp_path / "fig" / "consistency-0.7_shaping-policy" / "legibility.png").exists() or any(
        "policy" in p.name for p in (tmp_path / "fig").iterdir()
    )
    refused = cli(*args, "--shaping", "policy", "--engine", "compiled", check=False)
    if compiled_available():
        assert refused.returncode == 2 and "does not run policy shaping" in refused.stderr
