import numpy as np
import pytest
from scipy import stats

from legibility.experiment import (
    SESSION_COLUMNS,
    SUMMARY_COLUMNS,
    ExperimentConfig,
    paper_protocol,
    run_experiments,
    summarize,
)
from legibility.stats import compare_to_baseline, holm, mann_whitney


def test_holm_by_hand():
    np.testing.assert_allclose(holm(np.array([0.01, 0.04, 0.03])), [0.03, 0.06, 0.06])
    np.testing.assert_allclose(holm(np.array([0.5, np.nan, 0.01])), [0.5, np.nan, 0.02])
    assert holm(np.array([0.6, 0.7])).max() <= 1.0


def test_mann_whitney_agrees_with_scipy_and_rank_biserial():
    rng = np.random.default_rng(1)
    x, y = rng.normal(1, 1, 30), rng.normal(0, 1, 40)
    ours = mann_whitney(x, y)
    ref = stats.mannwhitneyu(x, y, alternative="two-sided")
    assert ours.u_statistic == ref.statistic and ours.p_value == ref.pvalue
    assert ours.rank_biserial == pytest.approx(2 * ref.statistic / (30 * 40) - 1)
    assert mann_whitney(np.arange(5) + 10, np.arange(5)).rank_biserial == 1.0
    frame = compare_to_baseline({"Q-L": y, "A": x, "B": y + 0.1})
    assert list(frame.index) == ["A", "B"]
    np.testing.assert_allclose(frame["p_holm"], holm(frame["p_value"].to_numpy()))


def test_results_are_tidy_and_reproducible_from_the_config():
    config = ExperimentConfig(env="env1", algorithm="Q-OBS-D", sessions=6, episodes=30, seed=4)
    a = run_experiments([config])
    b = run_experiments([config])
    assert list(a.columns) == list(SESSION_COLUMNS)
    assert len(a) == 6 and (a["algorithm"] == "Q-OBS-D").all()
    assert a.drop(columns="trajectory").equals(b.drop(columns="trajectory"))
    assert a["trajectory"].tolist() == b["trajectory"].tolist()
    c = run_experiments([ExperimentConfig(env="env1", algorithm="Q-OBS-D", sessions=6, episodes=30, seed=5)])
    assert not a["steps_trained"].equals(c["steps_trained"])
    reached = a[a["reached"]]
    for path in reached["trajectory"]:
        assert path[0] == [8, 4] and path[-1] == [2, 7]


def test_config_validation():
    with pytest.raises(ValueError, match="algorithm"):
        ExperimentConfig(algorithm="nope")
    with pytest.raises(ValueError, match="sessions"):
        ExperimentConfig(sessions=0)
    with pytest.raises(ValueError, match="alpha"):
        ExperimentConfig(alpha=1.5)


def test_observer_algorithms_beat_q_learning_in_env1():
    """The paper's central result (Fig. 4), at the paper's 100 sessions x 120 episodes."""
    sessions = run_experiments(paper_protocol(["env1"], sessions=100, episodes=120, seed=2026))
    summary = summarize(sessions).set_index("algorithm")
    assert list(summary.columns) == [c for c in SUMMARY_COLUMNS if c != "algorithm"]
    for alg in ("Q-OBS-D", "Q-OBS-P", "Q-OBS-L"):
        assert summary.loc[alg, "p_value_vs_q_l"] < 0.05
        assert summary.loc[alg, "mean_legibility"] > summary.loc["Q-L", "mean_legibility"]
        assert summary.loc[alg, "rank_biserial"] > 0
    ok = sessions[sessions["reached"] & (sessions["algorithm"] == "Q-L")]["legibility"]
    assert summary.loc["Q-L", "mean_legibility"] == pytest.approx(ok.mean())
    assert summary.loc["Q-L", "successes"] == len(ok)


@pytest.mark.parametrize("case", range(6))
def test_mann_whitney_matches_scipy_with_ties_and_small_samples(case):
    rng = np.random.default_rng(case)
    sizes = [(30, 40), (100, 100), (5, 6), (9, 3), (50, 20), (7, 7)][case]
    x = rng.normal(0.3, 1, sizes[0])
    y = rng.normal(0, 1, sizes[1])
    if case % 2:  # ties, as learned trajectories often share a legibility
        x, y = np.round(x, 1), np.round(y, 1)
    ours = mann_whitney(x, y)
    ref = stats.mannwhitneyu(x, y, alternative="two-sided")
    assert ours.u_statistic == ref.statistic
    assert ours.p_value == pytest.approx(ref.pvalue, rel=1e-10, abs=1e-14)


def test_study_outcomes_say_where_each_condition_stands_against_the_frontier():
    import pandas as pd

    from analysis.outcomes import learning_outcomes
    from legibility.environment import get_preset
    from legibility.frontier import best_path, shortest_length
    from legibility.inference import legibility as path_legibility

    env = get_preset("env1")
    best = best_path(env, shortest_length(env))
    detour = [[8, 4], [8, 5], [8, 4], *[list(c) for c in best.path[1:]]]  # two steps longer
    rows = [
        ("A", "Q-OBS-P", 0, best.path, True), ("A", "Q-OBS-P", 1, detour, True),
        ("B", "Q-L", 2, [[8, 4], [7, 4]], False),
    ]  # fmt: skip
    trajectories = pd.DataFrame(
        [
            {"condition": c, "observer": o, "run": r, "trajectory": [list(x) for x in p], "reached": ok,
             "legibility": path_legibility(env, [tuple(x) for x in p]) if ok else float("nan"),
             "steps_trained": 10, "human_share": 0.0}
            for c, o, r, p, ok in rows
        ]
    )  # fmt: skip
    out = learning_outcomes(trajectories, env=env).set_index("condition")
    gap_detour = best_path(env, len(detour) - 1).legibility - path_legibility(env, [tuple(x) for x in detour])
    assert out.loc["A", "mean_length"] == (2 * shortest_length(env) + 2) / 2
    assert out.loc["A", "shortest_share"] == 0.5
    assert out.loc["A", "mean_frontier_gap"] == pytest.approx(gap_detour / 2, abs=1e-12)
    assert np.isnan(out.loc["B", "mean_length"])  # nobody reached the target
    # without the environment the standing is unknown, not made up
    assert learning_outcomes(trajectories)["mean_frontier_gap"].isna().all()
