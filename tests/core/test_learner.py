import json
import os
import subprocess
import sys

import numpy as np
import pytest

from legibility.engines import SessionSpec, compiled_available, train_sessions
from legibility.environment import PRESETS, Environment
from legibility.learner import StepLearner, cell_tables
from legibility.observers import ALGORITHMS, Observer, Prefixes, make_observer
from legibility.parameters import SHAPINGS, LearningParameters
from tests.factories import WALLED_GRID

WALLED = Environment.from_dict(WALLED_GRID)


def step_learner_run(spec: SessionSpec) -> tuple[StepLearner, list[list[int]]]:
    learner = StepLearner(spec.env, seed=spec.seed, run=spec.run, episodes=spec.episodes, params=spec.params)
    trajectories: list[list[int]] = []
    while not learner.done:
        episode = learner.episode
        current = list(learner.trajectory)
        snippet = learner.propose()
        assert snippet is not None and snippet.episode == episode
        here = learner.state_feedback(spec.observer) if spec.params.shaping == "potential" else None
        # policy shaping: the observer's label of the step (its label_feedback rising or falling)
        label = learner.model_label(spec.observer) if spec.params.shaping == "policy" else None
        learner.feedback(learner.model_feedback(spec.observer), o_hat_here=here, label=label)
        current.append(spec.env.index(snippet.cells[-1]))
        if learner.episode != episode:
            trajectories.append(current)
    return learner, trajectories


ENGINES = [
    "numpy",
    pytest.param("compiled", marks=pytest.mark.skipif(not compiled_available(), reason="not built")),
]


def test_the_compiled_step_loop_is_built():
    """``make test`` builds it (gcc is on every machine here); elsewhere it is optional."""
    if not compiled_available() and not os.environ.get("CI"):
        pytest.skip("legibility.engines._kernel was not built (no C compiler?); the numpy engine is used")
    assert compiled_available()


#: Every algorithm with every shaped reward it takes (Q-OBS-L's O-hat is not a function of the cell).
ALGORITHM_SHAPINGS = [
    (algorithm, shaping)
    for shaping in SHAPINGS
    for algorithm in ALGORITHMS
    if not (shaping == "potential" and algorithm == "Q-OBS-L")
]


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize(("algorithm", "shaping"), ALGORITHM_SHAPINGS)
def test_batched_and_step_learners_agree_bit_for_bit(algorithm, shaping, engine):
    """The compiled loop (_kernel.c) cannot call Python: this holds it, and the numpy engine, to
    legibility.rule (step_reward, shaped_reward, q_update, first_argmax; under policy shaping
    boltzmann_policy, advise_policy, draw_action, policy_label), observers.running_sums and
    inference.prefix_legibility, through the step learner that calls them on a batch of one."""
    specs = [
        SessionSpec(PRESETS["env2"], make_observer(algorithm), seed=7, run=run, episodes=15,
                    params=LearningParameters(shaping=shaping))
        for run in range(3)
    ] + [
        # a custom grid with walls and a prior, short episodes so truncation happens
        SessionSpec(WALLED, make_observer(algorithm), seed=11, run=run, episodes=12,
                    params=LearningParameters(max_steps=25, shaping=shaping))
        for run in range(3)
    ]  # fmt: skip
    result = train_sessions(specs, record=True, engine=engine)
    assert result.trajectories is not None
    truncated = 0
    for i, spec in enumerate(specs):
        learner, trajectories = step_learner_run(spec)
        assert np.array_equal(learner.q, result.q[i]), f"Q-tables differ for session {i}"
        assert len(trajectories) == spec.episodes
        for a, b in zip(trajectories, result.trajectories[i], strict=True):
            assert a == b.tolist()
        assert [len(t) - 1 for t in trajectories] == result.episode_lengths[i].tolist()
        assert learner.steps_trained == result.steps_trained[i]
        rollout = learner.greedy()
        assert [spec.env.index(c) for c in rollout.cells] == result.greedy[i].tolist()
        assert rollout.reached == result.reached[i]
        if shaping == "policy":  # Advise's Delta-tables too (the compiled loop keeps its own)
            assert result.delta is not None
            assert np.array_equal(np.array(learner.to_state()["delta"]).reshape(-1, 4), result.delta[i])
            assert result.delta[i].any() == (algorithm != "Q-L")
        truncated += sum(len(t) - 1 == spec.params.max_steps for t in trajectories)
    assert truncated > 0, "the test should exercise truncation"


@pytest.mark.parametrize("engine", ENGINES)
def test_mixed_batch_equals_separate_batches(engine):
    specs = [
        SessionSpec(env, make_observer(alg), seed=3, run=run, episodes=10)
        for env in (PRESETS["env1"], WALLED)
        for alg in ALGORITHMS
        for run in range(2)
    ]
    together = train_sessions(specs, engine=engine)
    for i, spec in enumerate(specs):
        alone = train_sessions([spec], engine=engine)
        assert np.array_equal(alone.q[0], together.q[i])
        assert np.array_equal(alone.episode_lengths[0], together.episode_lengths[i])


@pytest.mark.skipif(not compiled_available(), reason="not built")
def test_engines_agree_on_a_large_batch_with_every_observer_and_progress_counts_every_step():
    """Many chunks on several threads, four environments, other parameters: the same bits."""
    specs = [
        SessionSpec(env, make_observer(alg, sigma=0.5), seed=9, run=run, episodes=20,
                    params=LearningParameters(epsilon=0.2, gamma=0.8, beta2=3.0, sigma=0.5, max_steps=400,
                                              shaping=SHAPINGS[run % 3] if alg != "Q-OBS-L" else SHAPINGS[run % 2]))
        for env in (PRESETS["env1"], PRESETS["env3"], PRESETS["env5"], WALLED)
        for alg in ALGORITHMS
        for run in range(10)
    ]  # fmt: skip
    steps: list[int] = []
    compiled = train_sessions(specs, engine="compiled", progress=steps.append)
    portable = train_sessions(specs, engine="numpy")
    for i in range(len(specs)):
        assert np.array_equal(compiled.q[i], portable.q[i]), f"session {i}"
        assert np.array_equal(compiled.episode_lengths[i], portable.episode_lengths[i])
        assert np.array_equal(compiled.greedy[i], portable.greedy[i])
    assert np.array_equal(compiled.legibility, portable.legibility, equal_nan=True)
    assert sum(steps) == compiled.steps_trained.sum() == portable.steps_trained.sum()
    assert len(steps) > 1, "progress should arrive chunk by chunk"


@pytest.mark.parametrize("engine", ENGINES)
def test_an_empty_batch_gives_an_empty_result(engine):
    result = train_sessions([], record=True, engine=engine)
    assert result.q == [] and result.trajectories == [] and len(result.legibility) == 0


class ShortTableObserver(Observer):
    """A custom per-cell observer whose table is of the wrong size."""

    def cell_table(self, tables):
        return np.zeros(3)


@pytest.mark.skipif(not compiled_available(), reason="not built")
def test_a_custom_cell_table_of_the_wrong_size_is_refused_by_name():
    spec = SessionSpec(PRESETS["env1"], ShortTableObserver(), seed=0, run=0, episodes=1)
    with pytest.raises(
        ValueError, match=r"ShortTableObserver\(\)\.cell_table: shape \(3,\), expected \(81,\)"
    ):
        train_sessions([spec])


class HalfwayObserver(Observer):
    """A custom observer that depends on the number of steps: not one the compiled loop knows."""

    name = "halfway"

    def feedback(self, prefixes: Prefixes) -> np.ndarray:
        return np.where(prefixes.steps < 5, 1.0, 0.0)


def test_a_custom_observer_trains_on_the_numpy_engine_like_the_step_learner():
    spec = SessionSpec(PRESETS["env1"], HalfwayObserver(), seed=2, run=0, episodes=6)
    result = train_sessions([spec])  # auto: falls back to numpy
    learner, _ = step_learner_run(spec)
    assert np.array_equal(learner.q, result.q[0])
    if compiled_available():
        with pytest.raises(ValueError, match="engine: an observer"):
            train_sessions([spec], engine="compiled")


def test_restore_mid_episode_in_a_fresh_process_continues_identically(tmp_path):
    observer = make_observer("Q-OBS-L")
    reference = StepLearner(PRESETS["env1"], seed=5, run=2, episodes=8)
    reference.train(observer)

    learner = StepLearner(PRESETS["env1"], seed=5, run=2, episodes=8)
    for _ in range(137):
        learner.feedback(learner.model_feedback(observer))
    assert learner.step > 0, "the checkpoint should fall mid-episode"
    learner.propose()  # a snippet is pending at the checkpoint
    state_file = tmp_path / "state.json"
    state_file.write_text(learner.to_json())
    script = (
        "import json, sys, hashlib\n"
        "from legibility.learner import StepLearner\n"
        "from legibility.observers import make_observer\n"
        "l = StepLearner.from_json(open(sys.argv[1]).read())\n"
        "l.train(make_observer('Q-OBS-L'))\n"
        "out = {'q': l.q.tobytes().hex(), 'steps': l.steps_trained, 'greedy': l.greedy().cells}\n"
        "print(json.dumps(out))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, str(state_file)], capture_output=True, text=True, check=True
    )
    restored = json.loads(proc.stdout)
    assert restored["q"] == reference.q.tobytes().hex()
    assert restored["steps"] == reference.steps_trained
    assert [tuple(c) for c in restored["greedy"]] == reference.greedy().cells


@pytest.mark.parametrize("shaping", ["cost", "potential"])
def test_a_restored_learner_keeps_its_shaping_and_continues_identically(shaping):
    observer, params = make_observer("Q-OBS-D"), LearningParameters(shaping=shaping)
    reference = StepLearner(WALLED, seed=4, run=1, episodes=6, params=params)
    reference.train(observer)
    learner = StepLearner(WALLED, seed=4, run=1, episodes=6, params=params)
    for _ in range(57):
        learner.feedback(learner.model_feedback(observer), o_hat_here=learner.state_feedback(observer))
    restored = StepLearner.from_json(learner.to_json())
    assert restored.params.shaping == shaping and restored.step > 0
    restored.train(observer)
    assert np.array_equal(restored.q, reference.q)
    assert not np.array_equal(reference.q, _trained(WALLED, observer, LearningParameters()).q)


def _trained(env, observer, params):
    learner = StepLearner(env, seed=4, run=1, episodes=6, params=params)
    learner.train(observer)
    return learner


def test_state_round_trip_keeps_every_field():
    learner = StepLearner(WALLED, seed=1, run=0, episodes=3, params=LearningParameters(alpha=0.5))
    for _ in range(10):
        learner.feedback(0.25)
    snippet = learner.propose()
    copy = StepLearner.from_json(learner.to_json())
    assert copy.propose() == snippet
    assert np.array_equal(copy.q, learner.q)
    assert (copy.episode, copy.step, copy.trajectory, copy.params) == (
        learner.episode, learner.step, learner.trajectory, learner.params,
    )  # fmt: skip
    assert copy.feedback(0.5) == learner.feedback(0.5)


def test_propose_is_idempotent_and_snippet_is_the_prefix():
    learner = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1)
    first = learner.propose()
    assert first == learner.propose()
    assert first.cells[0] == (8, 4) and first.steps == 1 and len(first.cells) == 2
    learner.feedback(0.0)
    second = learner.propose()
    assert second.cells[:2] == first.cells and second.steps == 2


def test_shaped_update_by_hand():
    params = LearningParameters()
    learner = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1, params=params)
    snippet = learner.propose()
    s, s_next = learner.position, PRESETS["env1"].index(snippet.cells[-1])
    q_before = learner.q.copy()
    outcome = learner.feedback(0.7)
    expected_reward = -0.2 if s_next == s else -0.1
    assert outcome.reward == expected_reward
    target = expected_reward + 0.2 * 0.7 + 0.9 * q_before[s_next].max()
    assert learner.q[s, snippet.action] == pytest.approx(
        q_before[s, snippet.action] + 0.9 * (target - q_before[s, snippet.action])
    )


@pytest.mark.parametrize("shaping", ["cost", "potential"])
def test_cost_and_potential_shaped_updates_by_hand(shaping):
    env = PRESETS["env1"]
    observer = make_observer("Q-OBS-P")
    p_target = cell_tables(env).p_target
    learner = StepLearner(env, seed=0, run=0, episodes=1, params=LearningParameters(shaping=shaping))
    for _ in range(3):  # a few steps in, so that the cell left is not the start
        learner.feedback(learner.model_feedback(observer), o_hat_here=learner.state_feedback(observer))
    s = learner.position
    snippet = learner.propose()
    s_next = env.index(snippet.cells[-1])
    q_before = learner.q.copy()
    o_hat = learner.model_feedback(observer)
    assert o_hat == p_target[s_next] and learner.state_feedback(observer) == p_target[s]
    outcome = learner.feedback(o_hat, o_hat_here=p_target[s])
    if shaping == "cost":
        shaped = outcome.reward - 0.2 * (1 - o_hat)
    else:  # r + gamma Phi(s') - Phi(s), Phi = 0.2 P(g* | cell)
        shaped = outcome.reward + 0.9 * 0.2 * p_target[s_next] - 0.2 * p_target[s]
    target = shaped + 0.9 * q_before[s_next].max()
    assert learner.q[s, snippet.action] == pytest.approx(
        q_before[s, snippet.action] + 0.9 * (target - q_before[s, snippet.action]), abs=1e-15
    )


def test_potential_shaping_takes_phi_of_the_terminal_target_as_zero():
    env = Environment.from_dict(
        {"name": "line", "rows": 1, "cols": 3, "start": [0, 0], "goals": [[0, 1], [0, 2]]}
    )
    observer = make_observer("Q-OBS-P")
    learner = StepLearner(env, seed=0, run=0, episodes=1, params=LearningParameters(shaping="potential"))
    while True:  # stay-in-place steps until the step into the target
        snippet = learner.propose()
        s, q_before = learner.position, learner.q.copy()
        here = learner.state_feedback(observer)
        outcome = learner.feedback(learner.model_feedback(observer), o_hat_here=here)
        if outcome.terminated:
            break
    assert snippet.cells[-1] == (0, 1)
    # Phi(target) = 0: r_g + 0 - Phi(s), no bootstrap
    expected = q_before[s, snippet.action] + 0.9 * ((0.0 - 0.2 * here) - q_before[s, snippet.action])
    assert here > 0 and learner.q[s, snippet.action] == pytest.approx(expected, abs=1e-15)


def test_potential_shaping_is_refused_for_the_prefix_legibility_observer():
    learner = StepLearner(
        PRESETS["env1"], seed=0, run=0, episodes=1, params=LearningParameters(shaping="potential")
    )
    with pytest.raises(ValueError, match="Q-OBS-L's depends on the whole prefix"):
        learner.train(make_observer("Q-OBS-L"))
    with pytest.raises(ValueError, match="o_hat_here"):
        learner.feedback(0.5)
    spec = SessionSpec(PRESETS["env1"], make_observer("Q-OBS-L"), seed=0, run=0, episodes=1,
                       params=LearningParameters(shaping="potential"))  # fmt: skip
    for engine in [e if isinstance(e, str) else e.values[0] for e in ENGINES]:
        with pytest.raises(ValueError, match="shaping: 'potential' needs an observer"):
            train_sessions([spec], engine=engine)
    with pytest.raises(
        ValueError, match="shaping: invalid value 'bonus'; choose from paper, cost, potential, policy"
    ):
        LearningParameters(shaping="bonus")


def test_finished_learner_refuses_feedback():
    learner = StepLearner(PRESETS["env1"], seed=0, run=0, episodes=1)
    learner.train(make_observer("Q-L"))
    assert learner.done and learner.propose() is None
    with pytest.raises(RuntimeError):
        learner.feedback(0.0)


@pytest.mark.parametrize("bad", [{"alpha": 0}, {"epsilon": 2}, {"max_steps": 0}, {"q_init_high": -1}])
def test_invalid_parameters_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        LearningParameters(**bad)


@pytest.mark.skipif(not compiled_available(), reason="not built")
def test_the_compiled_loop_refuses_inconsistent_buffers_instead_of_overrunning_them():
    from legibility.engines import _kernel

    env = PRESETS["env1"]
    n_int, n_float = len(_kernel.INT_COLUMNS), len(_kernel.FLOAT_COLUMNS)
    ints = np.zeros((1, n_int), dtype=np.int64)
    column = {name: i for i, name in enumerate(_kernel.INT_COLUMNS)}
    ints[0, column["start"]], ints[0, column["target"]] = env.start_index, env.target_index
    ints[0, column["episodes"]], ints[0, column["max_steps"]] = 2, 50
    floats = np.full((1, n_float), 0.5)
    uints = np.zeros((1, len(_kernel.UINT_COLUMNS)), dtype=np.uint64)
    shared = (np.ascontiguousarray(env.transitions), np.full(env.n_cells, 0.5), np.zeros((1, env.n_cells)))
    q, lengths = np.zeros((1, env.n_cells, 4)), np.zeros((1, 2), dtype=np.int64)
    no_trajectory = no_delta = np.zeros(0, dtype=np.int64)
    assert _kernel.train(ints, floats, uints, *shared, q, no_delta, lengths, no_trajectory, env.n_cells, 2) > 0

    with pytest.raises(ValueError, match="q: "):
        _kernel.train(ints, floats, uints, *shared, q[:, :10], no_delta, lengths, no_trajectory, env.n_cells, 2)
    bad = ints.copy()
    bad[0, column["table"]] = 5  # there is one table
    with pytest.raises(ValueError, match="session 0: inconsistent layout"):
        _kernel.train(bad, floats, uints, *shared, q, no_delta, lengths, no_trajectory, env.n_cells, 2)
    # a policy-shaped session without a Delta-table (and 4, no shaping at all)
    for shaping, observer in ((4, _kernel.OBSERVER_CELL_TABLE), (-1, _kernel.OBSERVER_CELL_TABLE),
                              (_kernel.SHAPING_POTENTIAL, _kernel.OBSERVER_LEGIBILITY),
                              (_kernel.SHAPING_POLICY, _kernel.OBSERVER_CELL_TABLE)):  # fmt: skip
        bad = ints.copy()
        bad[0, column["shaping"]], bad[0, column["observer"]] = shaping, observer
        with pytest.raises(ValueError, match="session 0: inconsistent layout"):
            _kernel.train(bad, floats, uints, *shared, q, no_delta, lengths, no_trajectory, env.n_cells, 2)
    policy = ints.copy()
    policy[0, column["shaping"]] = _kernel.SHAPING_POLICY
    with pytest.raises(ValueError, match="delta: "):  # a Delta-table of the wrong size
        _kernel.train(policy, floats, uints, *shared, q, np.zeros(8, dtype=np.int64), lengths, no_trajectory,
                      env.n_cells, 2)  # fmt: skip
    delta = np.zeros((1, env.n_cells, 4), dtype=np.int64)
    assert _kernel.train(policy, floats, uints, *shared, q, delta, lengths, no_trajectory, env.n_cells, 2) > 0
    # A trajectory slice of 3 points cannot hold two episodes: refused, nothing written past it.
    short = ints.copy()
    short[0, column["trajectory"]], short[0, column["trajectory_end"]] = 0, 3
    buffer = np.full(8, -1, dtype=np.int64)
    with pytest.raises(ValueError, match="trajectory slice too short"):
        _kernel.train(short, floats, uints, *shared, q, no_delta, lengths, buffer[:3], env.n_cells, 2)
    assert (buffer[3:] == -1).all()


@pytest.mark.skipif(not compiled_available(), reason="not built")
@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"p_target": np.zeros(0)}, "p_target: no cells"),
        ({"tables": np.zeros(7)}, r"tables: 56 bytes, not a positive multiple of n_cells \(81\)"),
        ({"tables": np.zeros(0)}, "tables: 0 bytes"),
        ({"width": 0}, "width: 0"),
        ({"max_episodes": -1}, "max_episodes: -1"),
        ({"transitions": np.zeros((80, 4), dtype=np.int64)}, "transitions: "),
    ],
)
def test_the_compiled_loop_names_every_inconsistent_table_with_a_value_error(change, message):
    """Never NULL without an exception (a SystemError): a ValueError naming the argument."""
    from legibility.engines import _kernel

    env = PRESETS["env1"]
    assert env.n_cells == 81
    column = {name: i for i, name in enumerate(_kernel.INT_COLUMNS)}
    ints = np.zeros((1, len(_kernel.INT_COLUMNS)), dtype=np.int64)
    ints[0, column["start"]], ints[0, column["target"]] = env.start_index, env.target_index
    ints[0, column["episodes"]], ints[0, column["max_steps"]] = 1, 50
    args = {
        "transitions": np.ascontiguousarray(env.transitions), "p_target": np.full(env.n_cells, 0.5),
        "tables": np.zeros((1, env.n_cells)), "width": env.n_cells, "max_episodes": 1,
    }  # fmt: skip
    args.update(change)
    q, lengths = np.zeros((1, env.n_cells, 4)), np.zeros((1, 1), dtype=np.int64)
    before = q.copy()
    with pytest.raises(ValueError, match=message):
        _kernel.train(
            ints, np.full((1, len(_kernel.FLOAT_COLUMNS)), 0.5), np.zeros((1, len(_kernel.UINT_COLUMNS)), np.uint64),
            args["transitions"], args["p_target"], args["tables"], q, np.zeros(0, dtype=np.int64), lengths,
            np.zeros(0, dtype=np.int64), args["width"], args["max_episodes"],
        )  # fmt: skip
    assert (q == before).all() and (lengths == 0).all()


@pytest.mark.skipif(not compiled_available(), reason="not built")
def test_the_compiled_loop_numbers_the_shaping_forms_as_legibility_parameters_does():
    from legibility.engines import _kernel

    codes = [_kernel.SHAPING_PAPER, _kernel.SHAPING_COST, _kernel.SHAPING_POTENTIAL]
    assert codes == [SHAPINGS.index(name) for name in ("paper", "cost", "potential")]
