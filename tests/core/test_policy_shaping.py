"""Policy shaping (Advise, Griffith et al. 2013): the combination by hand, the simulated
observers' labels, Q-L unchanged, and every learner agreeing bit for bit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from legibility.engines import SessionSpec, compiled_available, train_sessions
from legibility.engines.batch import Batch
from legibility.engines.compiled import compiled_layout
from legibility.environment import PRESETS, Environment
from legibility.learner import StepLearner, acting_greedy_one, cell_tables
from legibility.observers import ALGORITHMS, Prefixes, make_observer, running_sums
from legibility.parameters import LearningParameters
from legibility.randomness import initial_q_table, step_bits_one, stream_key
from legibility.rule import (
    advise_policy,
    advise_policy_one,
    boltzmann_policy,
    boltzmann_policy_one,
    draw_action,
    draw_action_one,
    exp_nonpositive,
    exp_nonpositive_one,
    policy_label,
    policy_label_one,
)
from tests.core.test_learner import step_learner_run
from tests.factories import WALLED_GRID

WALLED = Environment.from_dict(WALLED_GRID)
POLICY = LearningParameters(shaping="policy")


def test_the_advise_combination_by_hand():
    """4 actions, Delta = [2, 0, -1, 0], C = 0.8, the learner's own policy [0.025, 0.925, 0.025, 0.025].

    pi_F ~ C^D (1 - C)^(S - D), S = 1: [0.8^2 / 0.2, 0.2, 0.2^2 / 0.8, 0.2] = [3.2, 0.2, 0.05, 0.2];
    the product [0.08, 0.185, 0.00125, 0.005] sums to 0.27125 (Advise, Griffith et al. 2013).
    """
    own = np.array([[0.025, 0.925, 0.025, 0.025]])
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


def test_the_boltzmann_policy_by_hand():
    """tau = 0.5 and Q = [0, tau ln 2, tau ln 4, 0]: exp(Q / tau) = [1, 2, 4, 1], so [1, 2, 4, 1] / 8;
    with Delta = [0, 0, -1, 1] and C = 0.75 (rho = 1/3), pi_F ~ [1/3, 1/3, 1/9, 1] and the product
    [1/3, 2/3, 4/9, 1] / 8 normalised is [3, 6, 4, 9] / 22."""
    tau = 0.5
    q = np.array([[0.0, tau * math.log(2), tau * math.log(4), 0.0]])
    own = boltzmann_policy(q, tau)
    assert own[0] == pytest.approx([1 / 8, 2 / 8, 4 / 8, 1 / 8], rel=1e-13)
    assert boltzmann_policy_one(q.reshape(-1).tolist(), 0, tau) == own[0].tolist()
    combined = advise_policy(own, np.array([[0, 0, -1, 1]]), 0.75)
    assert combined[0] == pytest.approx(np.array([3, 6, 4, 9]) / 22, rel=1e-13)
    # a far lower value: its weight underflows to 0, never NaN
    assert boltzmann_policy(np.array([[0.0, -1000.0, 0.0, 0.0]]), 0.01)[0].tolist() == [1 / 3, 0.0, 1 / 3, 1 / 3]


def test_the_advise_combination_over_a_lattices_8_actions_by_hand():
    """8 actions (a plane's lattice), tau = 0.5 and Q = tau ln [1, 2, 1, 1, 1, 1, 3, 1]: the learner's
    own policy is [1, 2, 1, 1, 1, 1, 3, 1] / 11. Delta = [1, 0, 0, -1, 2, 0, 0, 0] and C = 0.75:
    pi_F ~ C^D (1 - C)^(S - D), S = 2, is [3/64, 1/64, 1/64, 1/192, 9/64, 1/64, 1/64, 1/64], i.e.
    [9, 3, 3, 1, 27, 3, 3, 3] / 52; the product [9, 6, 3, 1, 27, 3, 9, 3] sums to 61."""
    tau = 0.5
    q = np.array([[0.0, tau * math.log(2), 0.0, 0.0, 0.0, 0.0, tau * math.log(3), 0.0]])
    own = boltzmann_policy(q, tau)
    assert own[0] == pytest.approx(np.array([1, 2, 1, 1, 1, 1, 3, 1]) / 11, rel=1e-13)
    assert boltzmann_policy_one(q.reshape(-1).tolist(), 0, tau, 8) == own[0].tolist()
    delta = [1, 0, 0, -1, 2, 0, 0, 0]
    combined = advise_policy(own, np.array([delta]), 0.75)
    assert combined[0] == pytest.approx(np.array([9, 6, 3, 1, 27, 3, 9, 3]) / 61, rel=1e-13)
    assert advise_policy_one(own[0].tolist(), delta, 0.75) == combined[0].tolist()
    # cumulative [9, 15, 18, 19, 46, 49, 58, 61] / 61: u picks the first action whose sum exceeds it
    u = np.array([0.0, 0.2, 0.3, 0.5, 0.75, 0.8, 0.9, 0.96, 1 - 2**-53])
    drawn = draw_action(np.repeat(combined, len(u), axis=0), u)
    assert drawn.tolist() == [0, 1, 3, 4, 4, 5, 6, 7, 7]
    assert [draw_action_one(combined[0].tolist(), float(x)) for x in u] == drawn.tolist()
    # the acting (greedy) action is the most probable, the 5th move; a second row, row 1 of a flat table
    flat = np.concatenate([np.zeros(8), q[0]]).tolist()
    assert boltzmann_policy_one(flat, 1, tau, 8) == own[0].tolist()
    assert acting_greedy_one(flat, [0] * 8 + delta, 1, temperature=tau, consistency=0.75, actions=8) == 4


def test_the_learners_exp_is_exp_and_the_same_bits_everywhere():
    z = -np.concatenate([np.linspace(0, 30, 3001), np.geomspace(1e-300, 699.9, 2000), [700.0, 700.5, 1e300]])
    values = exp_nonpositive(z)
    assert values.tolist() == [exp_nonpositive_one(float(x)) for x in z]
    inside = z >= -700.0
    assert np.allclose(values[inside], np.exp(z[inside]), rtol=1e-14, atol=0.0)
    assert (values[~inside] == 0.0).all() and exp_nonpositive(np.array([0.0]))[0] == 1.0


def test_the_array_and_scalar_forms_agree_bit_for_bit():
    """Boltzmann (ties, Q far apart, tiny temperatures), Advise (pi_F underflowing) and the draw."""
    rng = np.random.default_rng(4)
    q = rng.uniform(-1, 2, size=(500, 4))
    q[::7, 2] = q[::7, 0]  # ties
    delta = rng.integers(-40, 40, size=(500, 4))
    delta[::5] = rng.integers(-1500, 1500, size=(100, 4))  # pi_F underflowing for some actions
    q[::11, 3] = q[::11, 1] - 500.0  # far below: its weight underflows
    tau = rng.choice([1e-3, 0.05, 0.3, 2.0], size=500)
    c = rng.choice([0.55, 0.8, 0.99], size=500)
    own = boltzmann_policy(q, tau)
    combined = advise_policy(own, delta, c)
    u = rng.random(500)
    actions = draw_action(combined, u)
    for i in range(500):
        own_one = boltzmann_policy_one(q[i].tolist(), 0, float(tau[i]))
        assert own_one == own[i].tolist()
        one = advise_policy_one(own_one, delta[i].tolist(), float(c[i]))
        assert one == combined[i].tolist(), i
        assert draw_action_one(one, float(u[i])) == actions[i]
        assert combined[i][actions[i]] > 0
    assert np.isfinite(combined).all() and np.allclose(combined.sum(axis=1), 1.0)


@pytest.mark.skipif(not compiled_available(), reason="not built")
def test_the_compiled_policy_is_the_rules_bit_for_bit():
    """The C loop's Advise policy (its own exp, Boltzmann, feedback policy and normalisation) against
    legibility.rule's, on rows where a 1-ulp drift would show: Q values close and far apart, ties,
    tiny and large temperatures, Delta up to pi_F underflowing."""
    from legibility.engines import _kernel

    rng = np.random.default_rng(9)
    q = rng.uniform(-1, 2, size=(3000, 4))
    q[::7, 2] = q[::7, 0]
    q[::11, 3] = q[::11, 1] - 50.0
    q[::13] = np.round(q[::13], 1)
    delta = rng.integers(-40, 40, size=(3000, 4))
    delta[::5] = rng.integers(-1500, 1500, size=(600, 4))
    tau = rng.choice([1e-3, 0.01, 0.05, 0.3, 2.0], size=3000)
    c = rng.choice([0.55, 0.6, 0.8, 0.99], size=3000)
    expected = advise_policy(boltzmann_policy(q, tau), delta, c)
    for i in range(3000):
        found = _kernel.advise(*q[i].tolist(), *delta[i].tolist(), float(tau[i]), float(c[i]))
        assert list(found) == expected[i].tolist(), i


def label_value(observer, env, cells):
    """What the observer's label compares, of the prefix ``cells`` (its start value for the start alone)."""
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
    return float(observer.label_feedback(prefixes)[0])


def label(observer, env, before, step):
    return policy_label_one(label_value(observer, env, [*before, step]), label_value(observer, env, before))


@pytest.mark.parametrize("algorithm", ["Q-OBS-D", "Q-OBS-P"])
def test_a_cell_observer_labels_a_rise_a_fall_and_a_tie(algorithm):
    """env1: start [8, 4], target [2, 7], the alternative [2, 1], both 9 steps away. Right moves
    towards the target and away from the alternative (O-hat rises), left the other way (falls), up
    nearer to both by one (the same odds: a tie)."""
    env, observer = PRESETS["env1"], make_observer(algorithm)
    start = [(8, 4)]
    assert label_value(observer, env, start) == 0.5
    assert label(observer, env, start, (8, 5)) == 1
    assert label(observer, env, start, (8, 3)) == -1
    assert label(observer, env, start, (7, 4)) == 0
    assert label(observer, env, [(8, 4), (8, 5)], (8, 4)) == -1  # back again: a fall


def test_q_obs_l_labels_by_its_estimate_of_the_target_and_q_l_never_labels():
    """Q-OBS-L labels a step by the P(g* | prefix) its legibility is made of, not by its O-hat
    (which gives the cell just entered weight 0): the first step is labelled, and a step back near
    the target is a fall, although the prefix legibility rises along it."""
    env, observer = PRESETS["env1"], make_observer("Q-OBS-L")
    start = [(8, 4)]
    assert label_value(observer, env, start) == 0.5
    assert label(observer, env, start, (8, 5)) == 1
    assert label(observer, env, start, (8, 3)) == -1
    assert label(observer, env, start, (7, 4)) == 0
    path = [(8, 4), (8, 5), (8, 6), (8, 7)]
    assert [label(observer, env, path[:k], path[k]) for k in range(1, 4)] == [1, 1, 1]
    assert label(observer, env, path, (8, 6)) == -1
    assert prefix_o_hat(observer, env, [*path, (8, 6)]) > prefix_o_hat(observer, env, path)
    q_l = make_observer("Q-L")
    for step in ((8, 5), (8, 3), (7, 4)):
        assert label(q_l, env, start, step) == 0
    assert policy_label(np.array([0.2, 0.1, 0.1]), np.array([0.1, 0.2, 0.1])).tolist() == [1, -1, 0]


def prefix_o_hat(observer, env, cells):
    """Q-OBS-L's O-hat (the prefix legibility) of a prefix of at least one step."""
    tables = cell_tables(env)
    index = [env.index(c) for c in cells]
    belief = observer.belief_table(tables)
    p_sum, kp_sum = belief[index[0]], 0.0
    for k in range(1, len(index)):
        p_sum, kp_sum = running_sums(p_sum, kp_sum, steps=k, p=belief[index[k]])
    return float(observer.feedback(Prefixes(tables=tables, cell=np.array([index[-1]]),
                                            steps=np.array([len(index) - 1]), p_sum=np.array([p_sum]),
                                            kp_sum=np.array([kp_sum])))[0])  # fmt: skip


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
def test_policy_shaped_q_l_never_labels_and_draws_from_its_boltzmann_policy(engine):
    """Q-L's O-hat is 0 everywhere: Delta stays 0, so C changes nothing, and each step is drawn
    from the Boltzmann policy over Q alone (not the paper's epsilon-greedy one)."""
    specs = [
        SessionSpec(PRESETS[name], make_observer("Q-L"), seed=0, run=run, episodes=40, params=params)
        for params in (POLICY, LearningParameters(shaping="policy", consistency=0.9), LearningParameters())
        for name in ("env1", "env4")
        for run in range(3)
    ]
    result = train_sessions(specs, record=True, engine=engine)
    assert result.trajectories is not None and result.delta is not None
    for i in range(6):
        assert np.array_equal(result.q[i], result.q[i + 6])
        assert not result.delta[i].any() and not result.delta[i + 6].any()
    assert any(not np.array_equal(result.q[i], result.q[i + 12]) for i in range(6))  # epsilon-greedy differs
    env = specs[0].env
    q0 = initial_q_table(0, 0, shape=(env.n_cells, 4), low=0.0, high=2.0)
    u = (step_bits_one(int(stream_key(0, 0)), 0, step=0) >> 11) * 2.0**-53
    first = draw_action_one(boltzmann_policy_one(q0.reshape(-1).tolist(), env.start_index, POLICY.temperature), u)
    assert result.trajectories[0][0][1] == env.transitions[env.start_index, first]


@pytest.mark.parametrize(("known", "engine"), [(None, "numpy"), ((0, 2), "auto"), (None, "compiled")])
def test_the_engines_and_the_step_learner_agree_under_policy_shaping(known, engine):
    """Every observer, some that know goals 0 and 2 only (Q-OBS-L's then runs on numpy), one batch
    mixing the forms, consistencies and temperatures: Q-tables, trajectories, Delta and rollouts."""
    if engine == "compiled" and not compiled_available():
        pytest.skip("the compiled loop is not built")
    settings = [("policy", 0.8, 0.05), ("policy", 0.6, 0.2), ("policy", 0.55, 0.01), ("paper", 0.8, 0.05),
                ("cost", 0.8, 0.05)]  # fmt: skip
    specs = [
        SessionSpec(env, make_observer(alg, known_goals=known), seed=5, run=run, episodes=10,
                    params=LearningParameters(shaping=shaping, consistency=c, temperature=tau, max_steps=60,
                                              epsilon=0.2))
        for env in (PRESETS["env2"], PRESETS["env4"], WALLED)
        for alg in ALGORITHMS
        for run, (shaping, c, tau) in enumerate(settings)
    ]  # fmt: skip
    result = train_sessions(specs, record=True, engine=engine)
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


def test_auto_takes_the_compiled_loop_for_policy_shaping():
    spec = SessionSpec(PRESETS["env1"], make_observer("Q-OBS-L"), seed=0, run=0, episodes=30, params=POLICY)
    if compiled_available():
        assert compiled_layout(Batch([spec])) is not None
    auto, numpy_engine = train_sessions([spec]), train_sessions([spec], engine="numpy")
    assert np.array_equal(auto.q[0], numpy_engine.q[0])
    assert auto.delta is not None and numpy_engine.delta is not None
    assert np.array_equal(auto.delta[0], numpy_engine.delta[0]) and auto.delta[0].any()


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


@pytest.mark.parametrize("bad", [0.0, -0.1])
def test_the_temperature_must_be_positive(bad):
    with pytest.raises(ValueError, match="temperature: invalid value"):
        LearningParameters(shaping="policy", temperature=bad)


def test_simulate_runs_policy_shaping_and_names_the_form(cli, tmp_path):
    args = ["simulate", "--env", "env1", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "6", "--episodes", "30",
            "--json"]  # fmt: skip
    results = json.loads(cli(*args, "--shaping", "paper", "policy", "--consistency", "0.7",
                             "--figures", str(tmp_path / "fig")).stdout)["results"]  # fmt: skip
    assert [(r["shaping"], r["algorithm"], r["consistency"]) for r in results] == [
        (s, a, 0.7) for s in ("paper", "policy") for a in ("Q-L", "Q-OBS-P")
    ]
    by_engine = {
        engine: json.loads(cli(*args, "--shaping", "policy", "--temperature", "0.1", "--engine", engine).stdout)
        for engine in (["numpy", "compiled"] if compiled_available() else ["numpy"])
    }
    for found in by_engine.values():
        assert [(r["shaping"], r["temperature"]) for r in found["results"]] == [("policy", 0.1)] * 2
        assert found["results"] == by_engine["numpy"]["results"]
    assert (tmp_path / "fig" / "consistency-0.7_shaping-policy" / "legibility.png").exists() or any(
        "policy" in p.name for p in (tmp_path / "fig").iterdir()
    )


def test_robustness_and_simulate_take_the_temperature_and_refuse_a_bad_one(cli):
    args = ["robustness", "--env", "env2", "--algorithm", "Q-L", "--sessions", "4", "--episodes", "30",
            "--shaping", "policy", "--json", "--temperature"]  # fmt: skip
    cold, hot = (json.loads(cli(*args, tau).stdout)["strategies"][0] for tau in ("0.05", "1.0"))
    assert cold["trajectories"] == 3 and hot["trajectories"] == 0  # tau = 1 over Q-values ~0.1 apart: a random walk
    for command in (args, ["simulate", "--env", "env1", "--shaping", "policy", "--sessions", "2", "--temperature"]):
        refused = cli(*command, "0", check=False)
        assert refused.returncode == 2 and "temperature: invalid value 0.0" in refused.stderr
