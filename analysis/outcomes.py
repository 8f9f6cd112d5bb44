"""Learning outcomes: trajectories learned with human feedback against each
simulated observer and Q-L (Mann-Whitney U, rank-biserial, Holm)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from legibility.stats import compare_to_baseline

#: Columns of :func:`learning_outcomes`.
OUTCOME_COLUMNS = (
    "condition", "observer", "runs", "successes", "success_rate", "mean_legibility", "sem",
    "human_share", "fallback_share", "baseline", "u_statistic", "p_value", "p_holm", "rank_biserial",
)  # fmt: skip


def learning_outcomes(trajectories: pd.DataFrame, *, baseline: str | None = None) -> pd.DataFrame:
    """Per condition: success rate, legibility of successful runs, feedback share from
    people, and the Mann-Whitney test against ``baseline`` (default: the Q-L
    condition if there is one, else the first condition)."""
    if trajectories.empty:
        return pd.DataFrame(columns=list(OUTCOME_COLUMNS))
    conditions = list(dict.fromkeys(trajectories["condition"]))
    if baseline is None:
        q_l = trajectories.loc[trajectories["observer"] == "Q-L", "condition"]
        baseline = str(q_l.iloc[0]) if len(q_l) else conditions[0]
    samples = {
        c: trajectories.loc[
            (trajectories["condition"] == c) & trajectories["reached"], "legibility"
        ].to_numpy(dtype=float)
        for c in conditions
    }
    tests = compare_to_baseline(samples, baseline=baseline)
    rows = []
    for c in conditions:
        part = trajectories[trajectories["condition"] == c]
        x = samples[c]
        t = tests.loc[c] if c in tests.index else None
        rows.append(
            {
                "condition": c, "observer": part["observer"].iloc[0], "runs": len(part), "successes": len(x),
                "success_rate": len(x) / len(part), "mean_legibility": float(np.mean(x)) if len(x) else np.nan,
                "sem": float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else np.nan,
                "human_share": float(part["human_share"].mean()),
                # of a human condition's updates, the share a model gave instead of people
                "fallback_share": float(1 - part["human_share"].mean()) if part["observer"].iloc[0] == "human" else np.nan,
                "baseline": baseline,
                "u_statistic": t["u_statistic"] if t is not None else np.nan,
                "p_value": t["p_value"] if t is not None else np.nan,
                "p_holm": t["p_holm"] if t is not None else np.nan,
                "rank_biserial": t["rank_biserial"] if t is not None else np.nan,
            }
        )  # fmt: skip
    return pd.DataFrame(rows, columns=list(OUTCOME_COLUMNS))
