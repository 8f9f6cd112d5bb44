"""Statistics of the paper: Mann-Whitney U against Q-L, rank-biserial, Holm."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.special import ndtr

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
    """Two-sided Mann-Whitney U test of ``x`` against ``y``; NaN when a sample is empty."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    n1, n2 = len(x), len(y)
    if n1 == 0 or n2 == 0:
        return MannWhitneyResult(float("nan"), float("nan"), float("nan"))
    values = np.concatenate([x, y])
    ranks, ties = _average_ranks(values)
    u = float(ranks[:n1].sum() - n1 * (n1 + 1) / 2)
    if max(n1, n2) < 8 and not ties.any():
        # scipy's "auto" method is exact here; import it only for this rare case,
        # since importing scipy.stats costs more than a whole simulation.
        from scipy.stats import mannwhitneyu

        p = float(mannwhitneyu(x, y, alternative="two-sided", method="exact").pvalue)
    else:
        # The normal approximation with tie and continuity corrections, as scipy.
        n = n1 + n2
        mu = n1 * n2 / 2
        tie_term = float((ties**3 - ties).sum()) / (n * (n - 1))
        sigma = np.sqrt(n1 * n2 / 12 * ((n + 1) - tie_term))
        z = (max(u, n1 * n2 - u) - mu - 0.5) / sigma if sigma > 0 else 0.0
        p = float(min(1.0, 2.0 * ndtr(-z))) if sigma > 0 else 1.0
    return MannWhitneyResult(u, p, 2.0 * u / (n1 * n2) - 1.0)


def _average_ranks(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """1-based ranks with ties averaged, and the sizes of the tie groups (> 1)."""
    order = np.argsort(values, kind="mergesort")
    sorted_values = values[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_values[1:] != sorted_values[:-1]]))
    counts = np.diff(np.concatenate([starts, [len(values)]]))
    mean_rank = starts + (counts + 1) / 2
    ranks = np.empty(len(values))
    ranks[order] = np.repeat(mean_rank, counts)
    return ranks, counts[counts > 1]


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


def compare_to_baseline(samples: Mapping[str, np.ndarray], *, baseline: str = "Q-L") -> pd.DataFrame:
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
