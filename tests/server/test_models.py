"""The model comparison on small cases computed by hand or by scipy: ties, exclusions,
unbounded and flat likelihoods, reparametrised models, the absolute fit, calibration."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from analysis.models import (
    MAX_RATIONALITY,
    MIN_GROUP,
    accuracy,
    calibration,
    compare_models,
    fit_model,
    goodness_of_fit,
    judged,
    reparametrisations,
    residuals,
)
from legibility.environment import PRESETS
from legibility.inference import softmax
from legibility.observers import goal_utilities


def guesses(utilities: list[list[float]], chosen: list[int], **columns: object) -> pd.DataFrame:
    """A guesses frame as ``analysis.data.load_study`` makes it, for one model's utilities."""
    u = [np.asarray(x, dtype=float) for x in utilities]
    frame = pd.DataFrame(
        {
            "participant": [f"p{i % 7}" for i in range(len(u))],
            "chosen_goal": chosen,
            "target_goal": 0,
            "practice": False,
            "attention": False,
            "excluded": False,
            "prefix": [repr(x.tolist()) for x in u],
            "features_M": u,
        }
    )
    frame["correct"] = frame["chosen_goal"] == 0
    frame["p_target_M"] = [softmax(x)[0] for x in u]
    for name, value in columns.items():
        frame[name] = value
    return frame


def test_accuracy_splits_ties_evenly():
    # the example: two goals tie everywhere; goal 0 used to win every tie
    assert accuracy(guesses([[1.0, 1.0]] * 100, [0] * 100), "M") == 0.5
    assert accuracy(guesses([[1.0, 1.0]] * 100, [1] * 100), "M") == 0.5
    # by hand: a 3-way tie named (1/3), a clear hit (1), a clear miss (0), a 2-way tie named (1/2)
    frame = guesses([[0, 0, 0], [2, 1, 0], [2, 1, 0], [1, 1, 0]], [2, 0, 1, 1])
    assert accuracy(frame, "M") == pytest.approx((1 / 3 + 1 + 0 + 1 / 2) / 4)


def test_excluded_participants_are_left_out_unless_asked():
    frame = guesses([[1, 0]] * 6, [0, 0, 1, 0, 1, 1])
    frame["excluded"] = [False, False, False, False, True, True]
    frame.loc[0, "attention"] = True
    assert list(judged(frame).index) == [1, 2, 3]
    assert list(judged(frame, include_excluded=True).index) == [1, 2, 3, 4, 5]
    assert compare_models(frame, ["M"])["n"].item() == 3
    assert compare_models(frame, ["M"], include_excluded=True)["n"].item() == 5


def test_an_interval_running_into_the_cap_is_unbounded_and_a_flat_likelihood_not_identified():
    # every guess names the most probable goal: the likelihood rises towards rationality -> inf
    # and is flat to many digits long before the cap (e.g. at 18 and 24, as in the issue)
    frame = guesses([[3, 0]] * 40 + [[2, 0]] * 40, [0] * 80)
    fit = fit_model(frame, "M")
    assert fit.rationality_ci[1] == np.inf and fit.high_unbounded
    assert fit.flat is not None and fit.flat[1] >= MAX_RATIONALITY * 0.99 and fit.flat[0] < 18
    row = compare_models(frame, ["M"]).iloc[0]
    assert not row["identified"]
    assert "not identified" in row["note"] and "interval unbounded above" in row["note"]


def test_a_rationality_traded_against_the_lapse_is_not_identified():
    # one informative utility gap only: (1 - lapse) sigma(2 beta) + lapse / 2 fixes one number,
    # so rationality and lapse trade off along a ridge of equal likelihood
    frame = guesses([[1, -1]] * 60 + [[0, 0]] * 20, [0] * 45 + [1] * 15 + [0, 1] * 10)
    fit = fit_model(frame, "M")
    assert fit.flat is not None and fit.flat[1] / fit.flat[0] > 1.2
    assert "not identified" in fit.note


def test_an_interval_reaching_zero_says_so():
    # choices that ignore the utilities: rationality 0 is as good as any small value
    frame = guesses([[1, 0], [0, 1]] * 10, [0, 0] * 10)
    fit = fit_model(frame, "M")
    assert fit.low_at_bound and fit.rationality_ci[0] == 0.0
    assert "reaches 0" in fit.note
    # a clearly informative sample is neither
    rng = np.random.default_rng(0)
    u = rng.normal(size=(400, 3)) * 2
    chosen = [int(rng.choice(3, p=p)) for p in softmax(u, 1.5)]
    fit = fit_model(guesses(u.tolist(), chosen), "M")
    assert fit.note == "" and fit.flat is None and np.isfinite(fit.rationality_ci[1])
    assert fit.rationality_ci[0] < 1.5 < fit.rationality_ci[1]


def test_reparametrised_models_are_tied_and_share_a_rank():
    # env1: the start is equidistant from both goals, so Q-OBS-P's utilities d0 - d(q, g)
    # are Q-OBS-D's -0.3 d(q, g) divided by 0.3 plus a constant per prefix
    env = PRESETS["env1"]
    prefixes = [[(8, 4), (8, 5)], [(8, 4), (8, 5), (8, 6)], [(8, 4), (8, 5), (8, 6), (8, 7)], [(8, 4), (8, 3)],
                [(8, 4), (7, 4), (6, 4)], [(8, 4), (7, 4), (7, 3), (7, 2)]]  # fmt: skip
    rng = np.random.default_rng(1)
    rows = [prefixes[i % len(prefixes)] for i in range(300)]
    p_utilities = [goal_utilities(env, p, "Q-OBS-P") for p in rows]
    d_utilities = [goal_utilities(env, p, "Q-OBS-D", sigma=0.3) for p in rows]
    chosen = [int(rng.choice(2, p=softmax(u, 1.2))) for u in p_utilities]
    frame = guesses(p_utilities, chosen).rename(columns={"features_M": "features_Q-OBS-P"})
    frame["features_Q-OBS-D"] = d_utilities
    frame["features_X"] = [u + rng.normal(scale=0.5, size=2) for u in p_utilities]  # not the same model
    assert reparametrisations(frame, ["Q-OBS-P", "Q-OBS-D", "X"]) == {"Q-OBS-P": ["Q-OBS-D"], "Q-OBS-D": ["Q-OBS-P"], "X": []}
    table = compare_models(frame, ["Q-OBS-P", "Q-OBS-D", "X"]).set_index("model")
    assert table.loc["Q-OBS-P", "rank"] == table.loc["Q-OBS-D", "rank"] == 1
    assert table.loc["X", "rank"] == 3
    assert table.loc["Q-OBS-P", "tied_with"] == "Q-OBS-D" and table["identified"].all()
    assert table.loc["Q-OBS-P", "log_likelihood"] == pytest.approx(table.loc["Q-OBS-D", "log_likelihood"], abs=1e-6)
    assert table.loc["Q-OBS-D", "rationality"] == pytest.approx(table.loc["Q-OBS-P", "rationality"] / 0.3, rel=1e-3)
    # env2's third goal breaks the symmetry: the models differ
    env2 = PRESETS["env2"]
    frame2 = frame.assign(**{
        "features_Q-OBS-P": [goal_utilities(env2, p, "Q-OBS-P") for p in rows],
        "features_Q-OBS-D": [goal_utilities(env2, p, "Q-OBS-D") for p in rows],
    })  # fmt: skip
    assert reparametrisations(frame2, ["Q-OBS-P", "Q-OBS-D"]) == {"Q-OBS-P": [], "Q-OBS-D": []}


def test_deviance_against_the_saturated_model_by_hand():
    # three prefixes with 10 guesses each; at rationality 1, no lapse:
    # [0, 0] -> P = (1/2, 1/2), observed (6, 4); [ln 3, 0] -> (3/4, 1/4), observed (9, 1);
    # [0, ln 4] -> (1/5, 4/5), observed (1, 9)
    u = [[0, 0]] * 10 + [[np.log(3), 0]] * 10 + [[0, np.log(4)]] * 10
    chosen = [0] * 6 + [1] * 4 + [0] * 9 + [1] + [0] + [1] * 9
    frame = guesses(u, chosen)
    gof = goodness_of_fit(frame, "M", 1.0, 0.0)
    o = np.array([6, 4, 9, 1, 1, 9], dtype=float)
    e = np.array([5, 5, 7.5, 2.5, 2, 8])
    assert gof.deviance == pytest.approx(2 * np.sum(o * np.log(o / e)), rel=1e-12)
    assert gof.df == 3 * (2 - 1) - 2 and gof.groups == 3 and gof.pooled_prefixes == 0
    assert gof.p_value == pytest.approx(stats.chi2.sf(gof.deviance, 1), rel=1e-12)
    # with a lapse of 0.2 the expected shares are 0.8 P + 0.1
    lapsed = goodness_of_fit(frame, "M", 1.0, 0.2)
    e2 = 10 * (0.8 * e / 10 + 0.1)
    assert lapsed.deviance == pytest.approx(2 * np.sum(o * np.log(o / e2)), rel=1e-12)
    res = residuals(frame, pd.DataFrame({"model": ["M"], "n": [30], "rationality": [1.0], "lapse": [0.0]}))
    assert res["residual"].to_numpy() == pytest.approx((o[::2] - e[::2]) / np.sqrt(e[::2] * (1 - e[::2] / 10)))


def test_sparse_prefixes_are_pooled_in_order_of_the_model_probability():
    # five prefixes of 2 guesses each (fewer than MIN_GROUP = 5): pooled into groups of >= 5
    assert MIN_GROUP == 5
    u = [[float(k), 0.0] for k in range(5) for _ in range(2)]
    chosen = [0, 1] * 5
    gof = goodness_of_fit(guesses(u, chosen), "M", 1.0, 0.0)
    assert gof.pooled_prefixes == 5 and gof.groups == 1  # 2+2+2 = 6 >= 5, the last 4 join it
    table = gof.table
    assert table["n"].tolist() == [10]
    assert table["o_0"].item() == 5 and table["e_0"].item() == pytest.approx(sum(2 * softmax([k, 0])[0] for k in range(5)))


def test_calibration_bins_have_counts_and_clopper_pearson_intervals():
    frame = guesses([[0, 0]] * 8 + [[np.log(9), 0]] * 10, [0, 1, 1, 1, 1, 1, 0, 1] + [0] * 9 + [1])
    cal = calibration(frame, ["M"], bins=10)
    assert cal["n"].tolist() == [8, 10]
    assert cal["human_share"].tolist() == [2 / 8, 9 / 10]
    ci = stats.binomtest(2, 8).proportion_ci(confidence_level=0.95, method="exact")
    assert cal.loc[0, "human_low"] == pytest.approx(ci.low) and cal.loc[0, "human_high"] == pytest.approx(ci.high)
    assert cal["mean_model_p"].tolist() == pytest.approx([0.5, 0.9])


def test_analysis_and_bots_use_the_core_model_with_the_studys_sigma(app_client, database_url):
    from analysis.data import load_study
    from cli.bots import goal_beliefs
    from tests.factories import Participant, create, learning_config

    create(app_client, learning_config(parameters={"sigma": 0.5}, conditions=[{"observer": "human", "runs": 1}]))
    p = Participant(app_client, "study")
    task = p.task()
    assert p.answer(task, goal=0).status_code == 200
    data = load_study(database_url, "study")
    assert data.sigma == 0.5
    row = data.guesses.iloc[0]
    env, cells = data.env, task["task"]["cells"]
    d = env.goal_distances[env.index(tuple(cells[-1]))].astype(float)
    np.testing.assert_array_equal(row["features_Q-OBS-D"], -0.5 * d)  # not the method's default 0.3
    np.testing.assert_array_equal(row["features_Q-OBS-P"], goal_utilities(env, cells, "Q-OBS-P"))
    assert row["p_target_Q-OBS-D"] == pytest.approx(np.exp(-0.5 * d[0]) / np.exp(-0.5 * d).sum(), rel=1e-12)
    # the bots' belief is the same softmax of the same utilities, over the goals as displayed
    shown = [env.goals.index(tuple(g["cell"])) for g in task["task"]["goals"]]
    belief = goal_beliefs(task["task"], model="Q-OBS-D", rationality=2.0, sigma=0.5)
    np.testing.assert_allclose(belief, softmax(-0.5 * d[shown], 2.0), rtol=1e-12)
    # nearest: the goal nearest as the crow flies takes all the belief (ties split)
    here = np.array(cells[-1], dtype=float)
    crow = [np.hypot(*(np.array(g["cell"]) - here)) for g in task["task"]["goals"]]
    nearest = goal_beliefs(task["task"], model="nearest", rationality=1.0)
    assert nearest[int(np.argmin(crow))] == pytest.approx(1.0 / sum(np.isclose(crow, min(crow))))


def test_the_bootstrap_p_matches_the_exact_distribution_of_the_deviance():
    # one prefix, P = (1/2, 1/2), 10 guesses, 8 name goal 0: G^2 = 2 [8 ln(8/5) + 2 ln(2/5)];
    # exactly, P(G^2 >= that) = P(X <= 2 or X >= 8) for X ~ Bin(10, 1/2) = 2 (1 + 10 + 45) / 1024
    frame = guesses([[0.0, 0.0]] * 10, [0] * 8 + [1] * 2)
    gof = goodness_of_fit(frame, "M", 1.0, 0.0)
    assert gof.deviance == pytest.approx(2 * (8 * np.log(8 / 5) + 2 * np.log(2 / 5)))
    assert gof.df < 1 and np.isnan(gof.p_value)  # no chi^2 reference with one prefix and two parameters
    assert gof.p_bootstrap == pytest.approx(2 * 56 / 1024, abs=0.03)
