"""Human legibility of fixed trajectories (judgement studies) beside the model's.

For each trajectory, the share of people naming the target at each shown
prefix length is a human P(g* | prefix); the method's lambda formula applied
to that curve (P at t = 0 is the prior, the other points where people were
asked) gives a human legibility, set beside the model's lambda over the same
points and over the whole trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from analysis.data import MODELS, StudyData
from analysis.models import judged, predicted
from legibility.inference import goal_probabilities, legibility, sampled_legibility

#: Columns of :func:`human_curves`: people's share naming g* with its Wilson interval, and
#: each model observer's own P(g*) (softmax of its utilities, rationality 1, no lapse).
CURVE_COLUMNS = (
    "label", "trajectory_length", "prefix_length", "n", "human_p_target", "human_low", "human_high",
    *(f"p_target_{model}" for model in MODELS),
)  # fmt: skip
#: The level of the interval on people's share in :func:`human_curves`.
CURVE_LEVEL = 0.95
#: Columns of :func:`trajectory_legibility`.
LEGIBILITY_COLUMNS = (
    "label",
    "trajectory_length",
    "points",
    "n",
    "human_legibility",
    "model_legibility_same_points",
    "model_legibility",
)
#: Columns of :func:`stop_summary`.
STOP_COLUMNS = ("label", "trajectory_length", "n", "mean_stop_fraction", "accuracy", "dragan_score")


def human_curves(data: StudyData) -> pd.DataFrame:
    """Per trajectory and prefix length: the share of people naming g* with its Wilson
    interval at CURVE_LEVEL (guesses taken as independent), and every model's P(g*)."""
    guesses = judged(data.guesses)
    guesses = guesses[(guesses["kind"] == "judgement") & (guesses["mode"] == "prefix")]
    rows = []
    for (label, length), part in guesses.groupby(["label", "prefix_length"]):
        k, n = int(part["correct"].sum()), len(part)
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=CURVE_LEVEL, method="wilson")
        target = part["target_goal"].to_numpy(dtype=int)
        models = [float(predicted(part, m)[np.arange(n), target].mean()) for m in MODELS]
        rows.append((label, len(data.paths[label]) - 1, int(length), n, k / n, ci.low, ci.high, *models))
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def trajectory_legibility(data: StudyData) -> pd.DataFrame:
    """Human lambda (from the human curve) and model lambda per trajectory."""
    curves = human_curves(data)
    rows = []
    prior = float(data.env.prior_weights[data.env.target])
    for label, part in curves.groupby("label"):
        path = [(row, col) for row, col in data.paths[label]]
        big_t = len(path) - 1
        t = np.concatenate([[0], part["prefix_length"].to_numpy()])
        human = np.concatenate([[prior], part["human_p_target"].to_numpy()])
        model_points = goal_probabilities(data.env, path)[t, data.env.target]
        rows.append(
            (label, big_t, len(t), int(part["n"].sum()), sampled_legibility(human, t, length=big_t),
             sampled_legibility(model_points, t, length=big_t), legibility(data.env, path))
        )  # fmt: skip
    return pd.DataFrame(rows, columns=list(LEGIBILITY_COLUMNS))


@dataclass(frozen=True)
class SpearmanResult:
    rho: float
    p_value: float
    ci: tuple[float, float]
    """Percentile bootstrap interval (resampling trajectories)."""
    n: int


def spearman(x: np.ndarray, y: np.ndarray, *, boot: int = 2000, seed: int = 0) -> SpearmanResult:
    """Spearman's rho (scipy) with a bootstrap 95 % interval; NaN throughout with fewer than 3
    pairs or where either side is constant (no ranking to correlate; scipy would warn)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return SpearmanResult(float("nan"), float("nan"), (float("nan"), float("nan")), len(x))
    res = stats.spearmanr(x, y)
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(boot):
        i = rng.integers(0, len(x), len(x))
        if np.ptp(x[i]) > 0 and np.ptp(y[i]) > 0:
            draws.append(stats.spearmanr(x[i], y[i]).statistic)
    low, high = np.percentile(draws, [2.5, 97.5]) if draws else (float("nan"), float("nan"))
    return SpearmanResult(float(res.statistic), float(res.pvalue), (float(low), float(high)), len(x))


def stop_summary(data: StudyData) -> pd.DataFrame:
    """Stop-when-you-know: where people stopped, whether they were right, and a
    Dragan-style score (right answers count more the earlier they came: 1 - stop/T)."""
    guesses = judged(data.guesses)
    guesses = guesses[(guesses["kind"] == "judgement") & (guesses["mode"] == "stop")]
    rows = []
    for label, part in guesses.groupby("label"):
        total = part["trajectory_length"].to_numpy(dtype=float)
        fraction = part["prefix_length"].to_numpy(dtype=float) / np.maximum(total, 1)
        correct = part["correct"].to_numpy(dtype=float)
        rows.append((label, int(total[0]), len(part), float(fraction.mean()), float(correct.mean()),
                     float((correct * (1 - fraction)).mean())))  # fmt: skip
    return pd.DataFrame(rows, columns=list(STOP_COLUMNS))
