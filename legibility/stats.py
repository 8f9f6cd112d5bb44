"""Statistics of the paper: Mann-Whitney U against Q-L, rank-biserial, Holm."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from legibility.observers import ObserverName

#: Columns of :func:`compare_to_baseline`.
COMPARISON_COLUMNS = ("n", "n_baseline", "u_statistic", "p_value", "rank_biserial", "p_holm")


@dataclass(frozen=True)
class MannWhitneyResult:
    u_statistic: float
    """U of the first sample (scipy's convention)."""
    p_value: float
    """Two-sided p-value."""
    rank_biserial: float
    """2 U / (n1 n2) - 1: +1 when every x exceeds every y, -1 the reverse."""


def mann_whitney(x: np.ndarray, y: np.ndarray) -> MannWhitneyResult:
    """Two-sided Mann-Whitney U test of ``x`` against ``y`` (``scipy.stats.mannwhitneyu``
    with its default method: exact for small samples without ties, else the normal
    approximation with tie and continuity corrections); NaN when a sample is empty."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    n1, n2 = len(x), len(y)
    if n1 == 0 or n2 == 0:
        return MannWhitneyResult(float("nan"), float("nan"), float("nan"))
    # Imported here: a small simulation that never tests does not import scipy.stats.
    from scipy.stats import mannwhitneyu

    res = mannwhitneyu(x, y, alternative="two-sided")
    u = float(res.statistic)
    return MannWhitneyResult(u, float(res.pvalue), 2.0 * u / (n1 * n2) - 1.0)


def holm(p_values: np.ndarray) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (NaNs are kept and not counted)."""
    p = np.asarray(p_values, dtype=float)
    out = np.full_like(p, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = len(ok)
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    adjusted = np.maximum.accumulate((m - np.arange(m)) * p[order])
    out[order] = np.minimum(adjusted, 1.0)
    return out


def compare_to_baseline(samples: Mapping[str, np.ndarray], *, baseline: str = ObserverName.Q_L) -> pd.DataFrame:
    """Each sample against ``samples[baseline]``; Holm across the comparisons.

    Returns one row per compared algorithm (index) with :data:`COMPARISON_COLUMNS`;
    empty when the baseline is missing.
    """
    if baseline not in samples:
        return pd.DataFrame(columns=list(COMPARISON_COLUMNS))
    base = np.asarray(samples[baseline], dtype=float)
    names = [name for name in samples if name != baseline]
    results = [mann_whitney(samples[name], base) for name in names]
    frame = pd.DataFrame(
        {
            "n": [len(samples[name]) for name in names],
            "n_baseline": len(base),
            "u_statistic": [r.u_statistic for r in results],
            "p_value": [r.p_value for r in results],
            "rank_biserial": [r.rank_biserial for r in results],
        },
        index=pd.Index(names, name="algorithm"),
    )
    frame["p_holm"] = holm(frame["p_value"].to_numpy())
    return frame
