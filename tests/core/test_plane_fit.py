"""The observer rationality fitted to people's guesses on a plane (legibility/plane_fit.py), the
points a trajectory reaches at a fraction of its duration, and a grid's layout as a plane."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from legibility.environment import PRESETS, Environment, InvalidEnvironment
from legibility.plane import Plane, PlanePath
from legibility.plane_fit import Answers, draw_guesses, fit_rationality
from tests.core.test_plane import SQUARE, WORKED  # docs/plane.md's worked example


def worked(**changes: object) -> Plane:
    return Plane.from_dict({**WORKED, **changes})


def test_log_likelihood_of_a_tiny_case_by_hand():
    # two answers, no obstacles, uniform prior: at Q = (3, 4.5) the target (3, 8) is 3.5 away and
    # the other goal (7, 8) is sqrt(4^2 + 3.5^2); both were sqrt(2^2 + 7.5^2) away from the start
    plane = worked()
    a = 0.7
    v_start = math.hypot(2, 7.5)
    v0, v1 = 3.5, math.hypot(4, 3.5)
    p0 = math.exp(-a * (v0 - v_start)) / (math.exp(-a * (v0 - v_start)) + math.exp(-a * (v1 - v_start)))
    # at the start itself every goal has its prior, 1/2
    answers = Answers.at_points(plane, np.array([[3, 4.5], [3, 4.5], [5, 0.5]]), guesses=np.array([0, 1, 1]))
    expected = math.log(p0) + math.log(1 - p0) + math.log(0.5)
    assert answers.log_likelihood(a) == pytest.approx(expected, abs=1e-12)
    assert answers.uniform_log_likelihood() == pytest.approx(3 * math.log(0.5))
    # at a = 0 the observer is its prior: uniform here, so it is the uniform guesser
    assert answers.log_likelihood(0.0) == pytest.approx(answers.uniform_log_likelihood())


def test_an_answer_over_the_goals_shown_has_p_renormalised_over_them_by_hand():
    # a third goal (5, 9.5); the first two answers' participant saw goals 0 and 2 only, the third every goal
    plane = worked(goals=[[3, 8], [7, 8], [5, 9.5]])
    a = 0.7
    e0 = math.exp(-a * (3.5 - math.hypot(2, 7.5)))
    e1 = math.exp(-a * (math.hypot(4, 3.5) - math.hypot(2, 7.5)))
    e2 = math.exp(-a * (math.hypot(2, 5) - 9.0))
    shown = np.array([[True, False, True], [True, False, True], [True, True, True]])
    q = np.array([[3, 4.5]] * 3)
    answers = Answers.at_points(plane, q, guesses=np.array([0, 2, 1]), shown=shown)
    expected = math.log(e0 / (e0 + e2)) + math.log(e2 / (e0 + e2)) + math.log(e1 / (e0 + e1 + e2))
    assert answers.log_likelihood(a) == pytest.approx(expected, abs=1e-12)
    # the observer who knows goals 0 and 2 (Plane.known) says the same; an unseen goal has P = 0
    p = np.exp(answers.log_probabilities(a))
    known = Plane.from_dict({**WORKED, "goals": [[3, 8], [7, 8], [5, 9.5]], "rationality": a}).known([0, 2])
    assert p[0, [0, 2]] == pytest.approx(known.probabilities_at(q[:1])[0], abs=1e-12) and p[0, 1] == 0.0
    # the uniform guesser names one of the goals shown: 1/2, 1/2, 1/3
    assert answers.uniform_log_likelihood() == pytest.approx(2 * math.log(0.5) + math.log(1 / 3))
    assert answers.log_likelihood(0.0) == pytest.approx(answers.uniform_log_likelihood())
    # an answer naming a goal its participant was not shown is refused, by its row
    with pytest.raises(ValueError, match=r"shown\[1\]: the guess, goal 1, was not shown"):
        Answers.at_points(plane, q, guesses=np.array([0, 1, 1]), shown=shown)
    # guesses drawn over the goals shown name only those
    drawn = draw_guesses(plane, np.repeat(q[:1], 200, axis=0), rationality=a, rng=np.random.default_rng(1),
                         shown=np.repeat(shown[:1], 200, axis=0))  # fmt: skip
    assert set(drawn.tolist()) == {0, 2}


def test_the_prior_enters_the_likelihood_unscaled_by_rationality():
    plane = worked(prior=[0.8, 0.2])
    answers = Answers.at_points(plane, np.array([[5, 0.5], [5, 0.5]]), guesses=np.array([0, 1]))
    for a in (0.0, 3.0):  # at the start the posterior is the prior whatever a is
        assert answers.log_likelihood(a) == pytest.approx(math.log(0.8) + math.log(0.2))


@pytest.mark.parametrize(("true_a", "seed"), [(0.4, 1), (1.0, 2), (2.5, 3)])
def test_the_mle_recovers_a_known_rationality_and_its_interval_covers_it(true_a: float, seed: int):
    plane = worked(obstacles=[SQUARE])
    rng = np.random.default_rng(seed)
    paths = [PlanePath(((5, 0.5), (3.5, 3), (3, 8))), PlanePath(((5, 0.5), (6.5, 3), (6.5, 6), (3, 8)))]
    points = np.vstack([paths[i % 2].points_at(rng.uniform(0.05, 0.9, 1)) for i in range(600)])
    guesses = draw_guesses(plane, points, rationality=true_a, rng=rng)
    fit = fit_rationality(Answers.at_points(plane, points, guesses=guesses))
    assert fit.n == 600 and not fit.at_cap
    assert fit.low < true_a < fit.high
    assert fit.rationality == pytest.approx(true_a, rel=0.25)
    # the interval's ends are where the likelihood ratio reaches chi2_1(0.95)
    answers = Answers.at_points(plane, points, guesses=guesses)
    for end in (fit.low, fit.high):
        assert 2 * (fit.log_likelihood - answers.log_likelihood(end)) == pytest.approx(
            stats.chi2.ppf(0.95, 1), abs=1e-4
        )
    assert fit.log_likelihood >= answers.log_likelihood(true_a)
    assert fit.lr_statistic == pytest.approx(2 * (fit.log_likelihood - 600 * math.log(0.5)))
    assert fit.p_value < 1e-6  # a model population is far from a uniform guesser


def test_the_interval_covers_the_true_rationality_about_95_percent_of_the_time():
    plane = worked()
    path = PlanePath(((5, 0.5), (3, 8)))
    rng = np.random.default_rng(7)
    covered = 0
    for _ in range(200):
        points = path.points_at(rng.uniform(0.0, 0.6, 60))
        fit = fit_rationality(
            Answers.at_points(plane, points, guesses=draw_guesses(plane, points, rationality=1.0, rng=rng))
        )
        covered += fit.low <= 1.0 <= fit.high
    # 95 % of 200 is 190; the binomial's 99.9 % range is about 178 to 198
    assert 178 <= covered <= 199


def test_random_guessers_fit_near_zero_and_do_not_beat_the_uniform_guesser():
    plane = worked()
    rng = np.random.default_rng(0)
    points = PlanePath(((5, 0.5), (3, 8))).points_at(rng.uniform(0, 0.8, 400))
    fit = fit_rationality(Answers.at_points(plane, points, guesses=rng.integers(0, 2, 400)))
    assert fit.low == 0.0 and fit.rationality < fit.high < 1.0
    assert fit.p_value > 0.001 and fit.lr_statistic < 12


def test_always_right_answers_leave_the_interval_open_above():
    plane = worked()
    points = PlanePath(((5, 0.5), (3, 8))).points_at(np.linspace(0.3, 0.9, 30))
    fit = fit_rationality(
        Answers.at_points(plane, points, guesses=np.zeros(30, dtype=int)), max_rationality=20.0
    )
    assert fit.at_cap and fit.rationality == 20.0 and math.isinf(fit.high) and fit.low > 0


def test_the_prior_makes_the_uniform_guesser_not_nested():
    plane = worked(prior=[0.6, 0.4])
    points = PlanePath(((5, 0.5), (3, 8))).points_at(np.linspace(0.1, 0.9, 20))
    fit = fit_rationality(Answers.at_points(plane, points, guesses=np.zeros(20, dtype=int)))
    assert math.isnan(fit.p_value) and fit.lr_statistic > 0


def test_bad_answers_are_refused_by_name():
    plane = worked()
    with pytest.raises(ValueError, match=r"guesses: expected goal indices 0\.\.1"):
        Answers.at_points(plane, np.array([[5, 1]]), guesses=np.array([2]))
    with pytest.raises(ValueError, match="guesses: expected 2 goal indices"):
        Answers.at_points(plane, np.array([[5, 1], [5, 2]]), guesses=np.array([0]))
    with pytest.raises(ValueError, match="answers: no answers"):
        fit_rationality(Answers.at_points(plane, np.zeros((0, 2)), guesses=np.zeros(0, dtype=int)))
    with pytest.raises(ValueError, match="rationality"):
        Answers.at_points(plane, np.array([[5, 1]]), guesses=np.array([0])).log_likelihood(-1.0)


def test_points_at_a_fraction_of_the_duration():
    path = PlanePath(((0, 0), (3, 0), (3, 1)))  # length 4 at constant speed
    assert path.points_at(np.array([0, 0.5, 0.75, 1])).tolist() == [[0, 0], [2, 0], [3, 0], [3, 1]]
    timed = PlanePath(((0, 0), (3, 0), (3, 1)), times=(0.0, 1.0, 3.0))  # the second leg is slow
    assert timed.points_at(np.array([1 / 3, 2 / 3])).tolist() == [[3, 0], [3, 0.5]]
    assert PlanePath(((1, 1),)).points_at(np.array([0.5])).tolist() == [[1, 1]]
    with pytest.raises(ValueError, match="fraction"):
        path.points_at(np.array([1.5]))


def test_a_grid_as_a_plane():
    plane = Plane.from_grid(PRESETS["env5"])
    assert plane.to_dict() == {
        "kind": "plane", "name": "env5", "width": 9.0, "height": 9.0, "start": [4.5, 0.5],
        "goals": [[4.5, 7.5], [1.5, 4.5], [7.5, 4.5]], "target": 0, "obstacles": [], "rationality": 1.0,
    }  # fmt: skip
    # a wall of three cells in a row is one obstacle: no way through between its cells
    env = Environment(
        name="w",
        rows=5,
        cols=5,
        start=(4, 2),
        goals=((0, 2), (0, 0)),
        walls=frozenset({(2, 1), (2, 2), (2, 3)}),
    )
    walled = Plane.from_grid(env)
    assert len(walled.obstacles) == 1
    assert walled.blocked(np.array([[2.0, 0.5]]), np.array([[2.0, 4.5]])).tolist() == [0]
    assert walled.goal_values(np.array([walled.start]))[0, 0] > 4.0  # round the wall, not through it
    ring = Environment(name="ring", rows=5, cols=5, start=(4, 0), goals=((0, 0),),
                       walls=frozenset({(1, 1), (1, 2), (1, 3), (2, 1), (2, 3), (3, 1), (3, 2), (3, 3)}))  # fmt: skip
    with pytest.raises(InvalidEnvironment, match="walls"):
        Plane.from_grid(ring)


def test_answers_the_uniform_guesser_explains_as_well_have_p_one():
    plane = worked()
    # at the start the model is its (uniform) prior whatever a is: LL(a) = LL_uniform everywhere
    fit = fit_rationality(Answers.at_points(plane, np.array([[5, 0.5]] * 4), guesses=np.array([0, 1, 0, 1])))
    assert fit.lr_statistic == 0.0 and fit.p_value == 1.0 and fit.low == 0.0 and math.isinf(fit.high)
