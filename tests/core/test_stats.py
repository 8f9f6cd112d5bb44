"""Mann-Whitney U is scipy's own, on the sizes where a hand-written rule for the
exact test used to differ from scipy's (smaller sample <= 8, larger one >= 8)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from legibility.stats import compare_to_baseline, mann_whitney


def test_the_issue_case_is_exact():
    # every x above all 10 y: U = 30 of 3 x 10; exact two-sided p = 2 / C(13, 3) = 2 / 286
    result = mann_whitney(np.array([0.90, 0.91, 0.92]), np.linspace(0.0, 0.8, 10))
    assert result.u_statistic == 30
    assert result.p_value == pytest.approx(2 / 286, rel=1e-12)
    assert result.rank_biserial == 1.0


@pytest.mark.parametrize("sizes", [(3, 10), (8, 8), (8, 20), (2, 30), (10, 4), (9, 9), (6, 12)])
def test_small_samples_without_ties_agree_with_scipy(sizes):
    rng = np.random.default_rng(sum(sizes))
    x, y = rng.normal(0.5, 1, sizes[0]), rng.normal(0, 1, sizes[1])
    ref = stats.mannwhitneyu(x, y, alternative="two-sided")
    ours = mann_whitney(x, y)
    assert ours.u_statistic == ref.statistic
    assert ours.p_value == pytest.approx(ref.pvalue, rel=1e-12)
    # and scipy's choice there is the exact distribution whenever the smaller sample is <= 8
    if min(sizes) <= 8:
        exact = stats.mannwhitneyu(x, y, alternative="two-sided", method="exact").pvalue
        assert ours.p_value == pytest.approx(exact, rel=1e-12)


def test_holm_is_applied_to_scipy_p_values():
    rng = np.random.default_rng(3)
    samples = {"Q-L": rng.normal(0, 1, 9), "a": rng.normal(1, 1, 4), "b": rng.normal(0.5, 1, 6)}
    frame = compare_to_baseline(samples)
    p = [stats.mannwhitneyu(samples[k], samples["Q-L"]).pvalue for k in ("a", "b")]
    order = np.argsort(p)
    expected = np.empty(2)
    expected[order[0]] = min(1.0, 2 * p[order[0]])
    expected[order[1]] = min(1.0, max(2 * p[order[0]], p[order[1]]))
    np.testing.assert_allclose(frame["p_holm"].to_numpy(), expected, rtol=1e-12)
