"""The learned observer's models of people, query choice and the offline planner."""

from __future__ import annotations

import numpy as np
import pytest

from legibility.environment import Environment, get_preset
from legibility.human_model import (
    Guesses,
    ModelObserver,
    boltzmann_table,
    fit_boltzmann,
    fit_logit,
    goal_features,
    logit_table,
    select_model,
)
from legibility.inference import goal_probability_table
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from legibility.planning import (
    LearnedStrategy,
    Population,
    nearest_goal_table,
    path_legibility,
    plan_learned,
    rank_queries,
    readable_prefixes,
    train_condition,
    within_budget,
)

#: Where the method's goal inference and a nearest-goal reader disagree (the learned-observer issue).
DISAGREE = Environment.from_dict(
    {"name": "disagree", "rows": 9, "cols": 9, "start": [8, 4], "goals": [[1, 6], [2, 8], [1, 0]]}
)


def sample_guesses(env: Environment, table: np.ndarray, n: int, seed: int) -> Guesses:
    rng = np.random.default_rng(seed)
    free = [i for i in range(env.n_cells) if env.cell(i) not in env.goals]
    cells = rng.choice(free, n)
    return Guesses.of(cells, [rng.choice(env.n_goals, p=table[c]) for c in cells])


def test_boltzmann_table_at_rationality_one_is_design_inference():
    env = get_preset("env2")
    np.testing.assert_allclose(boltzmann_table(env, 1.0, 0.0), goal_probability_table(env), rtol=1e-12)
    lapsed = boltzmann_table(env, 1.0, 0.3)
    np.testing.assert_allclose(lapsed, 0.7 * goal_probability_table(env) + 0.1, rtol=1e-12)


@pytest.mark.parametrize(("rationality", "lapse"), [(1.5, 0.05), (0.7, 0.2)])
def test_boltzmann_fit_recovers_known_parameters(rationality, lapse):
    env = get_preset("env2")
    guesses = sample_guesses(env, boltzmann_table(env, rationality, lapse), 3000, seed=7)
    model = fit_boltzmann(env, guesses)
    low, high = model.intervals["rationality"]
    assert low < rationality < high
    assert model.parameters["lapse"] == pytest.approx(lapse, abs=0.05)
    # the maximum is a maximum: nearby parameters fit worse
    best = model.log_likelihood
    for b, e in [(low, model.parameters["lapse"]), (high, model.parameters["lapse"])]:
        table = boltzmann_table(env, b, e)
        assert np.log(table[guesses.cell, guesses.chosen]).sum() < best


def test_logit_gradient_and_recovery():
    weights = np.array([0.8, 1.2, -0.3, 0.5])
    env = get_preset("env2")  # every goal at its own straight-line distance: all four identified
    guesses = sample_guesses(env, logit_table(env, weights), 4000, seed=3)
    model = fit_logit(env, guesses, penalty=1e-6)
    for name, true in zip(("progress", "proximity", "straight_progress", "heading"), weights, strict=True):
        low, high = model.intervals[name]
        assert low < true < high, name
    # env1: straight-line progress is proximity plus a constant, so only their sum is identified
    # and the fit reports it under proximity
    env = get_preset("env1")
    guesses = sample_guesses(env, logit_table(env, weights), 4000, seed=3)
    model = fit_logit(env, guesses, penalty=1e-6)
    assert "straight_progress" not in model.parameters
    for name, true in (("progress", 0.8), ("proximity", 1.2 - 0.3), ("heading", 0.5)):
        low, high = model.intervals[name]
        assert low < true < high, name


def test_features_of_the_start_cell():
    env = get_preset("env1")
    f = goal_features(env)[env.start_index]
    np.testing.assert_array_equal(f[:, 0], 0.0)  # no progress yet
    np.testing.assert_array_equal(f[:, 3], 0.0)  # no heading yet
    np.testing.assert_allclose(f[:, 1], -np.linalg.norm(np.array(env.goals) - np.array(env.start), axis=1))


def test_held_out_selection_tells_the_populations_apart():
    env = DISAGREE
    design = sample_guesses(env, boltzmann_table(env, 1.5, 0.05), 600, seed=1)
    nearest = sample_guesses(env, nearest_goal_table(env), 600, seed=1)
    assert select_model(env, design).model.family == "boltzmann"
    chosen = select_model(env, nearest)
    assert chosen.model.family == "logit"
    assert chosen.held_out["logit"] > chosen.held_out["boltzmann"]


def test_readable_prefixes_follow_the_snippet_rules():
    env = get_preset("env1")
    i = env.index
    start = env.start_index
    stay_then_up = np.array([start, start, i((7, 4)), i((6, 4)), i((5, 4))])
    long_path = np.array([start, *[i((7, 4))] * 30, i((6, 4))])  # reaches (6, 4) only at cell 32
    to_goal = np.array([start, *[i((r, 4)) for r in range(7, 1, -1)], i((2, 5)), i((2, 6)), i((2, 7))])
    got = readable_prefixes(env, [stay_then_up, long_path, to_goal], max_snippet_cells=6)
    assert start not in got  # the agent has not moved
    assert i((2, 7)) not in got  # never ends on a goal
    assert got[i((6, 4))] == (start, i((7, 4)), i((6, 4)))  # the shortest that ends there
    assert readable_prefixes(env, [stay_then_up], max_snippet_cells=6)[i((6, 4))] == (
        start,
        start,
        i((7, 4)),
        i((6, 4)),
    )
    assert got[i((7, 4))] == (start, i((7, 4)))
    assert all(len(p) <= 6 for p in got.values())
    assert i((2, 5)) not in got  # only reachable past 6 cells


def test_queries_ranked_by_uncertainty_times_importance_within_budget():
    candidates = {1: (0, 1), 2: (0, 2), 3: (0, 3), 4: (0, 4)}
    uncertainty = np.array([0.0, 0.1, 0.4, 0.2, 0.3])
    importance = np.array([0.0, 10.0, 1.0, 5.0, 0.0])
    ranked = rank_queries(candidates=candidates, uncertainty=uncertainty, importance=importance, per_query=3)
    queries = within_budget(ranked, 7)
    assert [q.cell for q in queries] == [1, 3, 2]  # scores 1.0, 1.0 (tie: lower cell first), 0.4
    assert [q.guesses for q in queries] == [3, 3, 1]
    assert 4 not in [q.cell for q in queries]  # no importance, never asked


def test_model_observer_trains_like_the_observer_it_copies():
    env = get_preset("env1")
    params = LearningParameters()
    copy = ModelObserver(env, boltzmann_table(env, 1.0, 0.0)[:, env.target])
    a = train_condition(env, copy, runs=8, episodes=30, seed=2, params=params)
    b = train_condition(env, make_observer("Q-OBS-P"), runs=8, episodes=30, seed=2, params=params)
    # the same per-cell numbers up to rounding: the same greedy trajectories
    assert [g.tolist() for g in a.greedy] == [g.tolist() for g in b.greedy]


def test_learned_strategy_adapts_to_nearest_goal_readers_and_replays():
    population = Population(kind="nearest")
    strategy = LearnedStrategy(guess_budget=300, round_guesses=100)
    plan = plan_learned(DISAGREE, population, strategy, runs=20, episodes=120, seed=0)
    assert len(plan.guesses) == 300
    assert plan.rounds[-1].guesses_spent == 300
    truth = population.table(DISAGREE)
    base = train_condition(DISAGREE, make_observer("Q-OBS-P"), runs=20, episodes=120, seed=0,
                           params=LearningParameters())  # fmt: skip
    base_lam = [
        path_legibility(truth, DISAGREE.target, g)
        for g, r in zip(base.greedy, base.reached, strict=True)
        if r
    ]
    learned = plan.final_legibility[plan.final_reached]
    assert np.mean(learned) > np.mean(base_lam) + 0.2
    # replay from the last stored model version: the same runs, bit for bit
    last = plan.models[-1]
    again = train_condition(DISAGREE, ModelObserver(DISAGREE, last.target_table(DISAGREE)), runs=20,
                            episodes=120, seed=0, params=LearningParameters())  # fmt: skip
    lam = np.array([path_legibility(truth, DISAGREE.target, g) if r else np.nan
                    for g, r in zip(again.greedy, again.reached, strict=True)])  # fmt: skip
    np.testing.assert_array_equal(lam, plan.final_legibility)


def test_query_uncertainty_adds_the_model_and_the_data():
    from legibility.human_model import query_uncertainty

    env = get_preset("env1")
    none = query_uncertainty(env, Guesses.of([], []), None)
    np.testing.assert_allclose(none, np.sqrt(0.25 / 3))  # Beta(1, 1): variance 1/12
    c = env.index((7, 4))
    four = Guesses.of([c] * 4, [env.target] * 4)
    got = query_uncertainty(env, four, None)
    assert got[c] == pytest.approx(np.sqrt((5 / 6) * (1 / 6) / 7))  # Beta(5, 1)
    ensemble = np.zeros((3, env.n_cells))
    ensemble[:, c] = [0.2, 0.5, 0.8]
    with_model = query_uncertainty(env, four, ensemble)
    assert with_model[c] == pytest.approx(np.sqrt(np.var([0.2, 0.5, 0.8]) + (5 / 6) * (1 / 6) / 7))
    assert with_model[env.start_index] == pytest.approx(none[0])


def test_the_fallback_stays_until_enough_guesses_are_in():
    from legibility.planning import MIN_GUESSES_TO_FIT, fit_version

    env = get_preset("env1")
    guesses = sample_guesses(env, boltzmann_table(env, 1.5, 0.05), MIN_GUESSES_TO_FIT, seed=4)
    few = fit_version(env, guesses.take(np.arange(MIN_GUESSES_TO_FIT - 1)), fallback_observer="Q-OBS-P",
                      sigma=0.3, seed=0)  # fmt: skip
    assert few.model is None
    np.testing.assert_array_equal(few.target_table, goal_probability_table(env)[:, env.target])
    enough = fit_version(env, guesses, fallback_observer="Q-OBS-P", sigma=0.3, seed=0)
    assert enough.model is not None and enough.model.n == MIN_GUESSES_TO_FIT
