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
