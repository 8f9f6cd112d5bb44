"""Human guesses against the model observers: fitted rationality, likelihood,
accuracy, Brier score, calibration, and which model explains people best.

Each model is a Boltzmann choice over the goals shown, with a lapse:

    P(g) = (1 - lapse) softmax(rationality * u_g) + lapse / G

where u_g are the model's utilities (``analysis.data.goal_utilities``), so
rationality 1 and lapse 0 is the observer of the paper itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize, stats

from analysis.data import MODELS

#: Columns of :func:`compare_models`.
COMPARISON_COLUMNS = (
    "model", "n", "rationality", "rationality_low", "rationality_high", "lapse", "log_likelihood",
    "log_likelihood_raw", "aic", "delta_aic", "akaike_weight", "accuracy", "brier", "rank",
)  # fmt: skip
#: Columns of :func:`calibration`.
CALIBRATION_COLUMNS = ("model", "bin_low", "bin_high", "mean_model_p", "human_share", "n")
MAX_RATIONALITY = 50.0


@dataclass(frozen=True)
class ModelFit:
    model: str
    n: int
    rationality: float
    rationality_ci: tuple[float, float]
    """Profile-likelihood interval at the requested level (95 % by default)."""
    lapse: float
    log_likelihood: float
    log_likelihood_raw: float
    """Log-likelihood of the model itself (rationality 1, no lapse)."""
    aic: float


def _arrays(guesses: pd.DataFrame, model: str) -> tuple[np.ndarray, np.ndarray]:
    utilities = np.stack(guesses[f"features_{model}"].to_numpy()) if len(guesses) else np.zeros((0, 1))
    return utilities, guesses["chosen_goal"].to_numpy(dtype=int)


def _distinct(utilities: np.ndarray, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Identical (prefix, choice) pairs collapsed into counts: many people judge the
    same snippets, so the likelihood has far fewer distinct terms than guesses."""
    rows, counts = np.unique(np.column_stack([utilities, chosen]), axis=0, return_counts=True)
    return rows[:, :-1], rows[:, -1].astype(int), counts.astype(float)


def chosen_probability(utilities: np.ndarray, chosen: np.ndarray, rationality: float) -> np.ndarray:
    """softmax(rationality * u) of the chosen goal, per guess."""
    z = rationality * utilities
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e[np.arange(len(chosen)), chosen] / e.sum(axis=1)


def log_likelihood(
    utilities: np.ndarray,
    chosen: np.ndarray,
    rationality: float,
    lapse: float = 0.0,
    counts: np.ndarray | None = None,
) -> float:
    p = chosen_probability(utilities, chosen, rationality)
    terms = np.log((1 - lapse) * p + lapse / utilities.shape[1])
    return float(terms.sum() if counts is None else np.dot(counts, terms))


def _best_lapse(
    utilities: np.ndarray, chosen: np.ndarray, rationality: float, counts: np.ndarray
) -> tuple[float, float]:
    """The lapse that maximises the likelihood at this rationality, and that likelihood."""
    p = chosen_probability(utilities, chosen, rationality)
    uniform = 1.0 / utilities.shape[1]

    def ll(lapse: float) -> float:
        return float(np.dot(counts, np.log((1 - lapse) * p + lapse * uniform)))

    res = optimize.minimize_scalar(
        lambda e: -ll(e), bounds=(0.0, 0.5), method="bounded", options={"xatol": 1e-6}
    )
    at_zero = ll(0.0)  # the boundary itself can be the optimum (no lapses at all)
    return (0.0, at_zero) if at_zero >= -res.fun else (float(res.x), float(-res.fun))


def fit_model(guesses: pd.DataFrame, model: str, *, level: float = 0.95) -> ModelFit:
    """Maximum-likelihood rationality and lapse of ``model`` for these guesses,
    with the profile-likelihood interval of the rationality at ``level``."""
    all_utilities, all_chosen = _arrays(guesses, model)
    if len(all_chosen) == 0:
        nan = float("nan")
        return ModelFit(model, 0, nan, (nan, nan), nan, nan, nan, nan)
    utilities, chosen, counts = _distinct(all_utilities, all_chosen)

    def profile(beta: float) -> float:
        return _best_lapse(utilities, chosen, beta, counts)[1]

    grid = np.concatenate([[0.0], np.geomspace(0.02, MAX_RATIONALITY, 40)])
    values = [profile(b) for b in grid]
    i = int(np.argmax(values))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = optimize.minimize_scalar(
        lambda b: -profile(b), bounds=(lo, hi), method="bounded", options={"xatol": 1e-5}
    )
    beta = float(res.x) if -res.fun >= values[i] else float(grid[i])
    lapse, best = _best_lapse(utilities, chosen, beta, counts)
    # profile interval: 2 (LL_max - LL(beta)) <= chi2_1(level), 3.841 at 95 %
    threshold = best - stats.chi2.ppf(level, 1) / 2

    def crossing(a: float, b: float) -> float:
        if profile(a) >= threshold:
            return a
        return float(optimize.brentq(lambda x: profile(x) - threshold, a, b, xtol=1e-5))

    low = crossing(0.0, beta) if beta > 0 else 0.0
    high = MAX_RATIONALITY if profile(MAX_RATIONALITY) >= threshold else float(
        optimize.brentq(lambda x: profile(x) - threshold, beta, MAX_RATIONALITY, xtol=1e-5)
    )  # fmt: skip
    return ModelFit(
        model=model,
        n=len(all_chosen),
        rationality=beta,
        rationality_ci=(low, high),
        lapse=lapse,
        log_likelihood=best,
        log_likelihood_raw=log_likelihood(utilities, chosen, 1.0, 0.0, counts),
        aic=2 * 2 - 2 * best,
    )


def predicted(guesses: pd.DataFrame, model: str, rationality: float = 1.0, lapse: float = 0.0) -> np.ndarray:
    """The model's P(g) for every guess (rows) and goal (columns)."""
    utilities, _ = _arrays(guesses, model)
    z = rationality * utilities
    p = np.exp(z - z.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    return (1 - lapse) * p + lapse / utilities.shape[1]


def accuracy(guesses: pd.DataFrame, model: str) -> float:
    """Share of guesses naming the model's most probable goal."""
    if not len(guesses):
        return float("nan")
    return float((predicted(guesses, model).argmax(axis=1) == guesses["chosen_goal"].to_numpy()).mean())


def brier(guesses: pd.DataFrame, model: str, rationality: float = 1.0, lapse: float = 0.0) -> float:
    """Mean over guesses of sum_g (P(g) - [g chosen])^2."""
    if not len(guesses):
        return float("nan")
    p = predicted(guesses, model, rationality, lapse)
    onehot = np.zeros_like(p)
    onehot[np.arange(len(p)), guesses["chosen_goal"].to_numpy()] = 1.0
    return float(((p - onehot) ** 2).sum(axis=1).mean())


def judged(guesses: pd.DataFrame) -> pd.DataFrame:
    """The guesses that are about the agent's goal (not practice, not attention checks)."""
    return guesses[~guesses["practice"] & ~guesses["attention"]]


def compare_models(
    guesses: pd.DataFrame, models: Sequence[str] = MODELS, *, level: float = 0.95
) -> pd.DataFrame:
    """One row per model, ranked by AIC (all models have the same two parameters)."""
    data = judged(guesses)
    fits = [fit_model(data, m, level=level) for m in models]
    frame = pd.DataFrame(
        {
            "model": [f.model for f in fits],
            "n": [f.n for f in fits],
            "rationality": [f.rationality for f in fits],
            "rationality_low": [f.rationality_ci[0] for f in fits],
            "rationality_high": [f.rationality_ci[1] for f in fits],
            "lapse": [f.lapse for f in fits],
            "log_likelihood": [f.log_likelihood for f in fits],
            "log_likelihood_raw": [f.log_likelihood_raw for f in fits],
            "aic": [f.aic for f in fits],
            "accuracy": [accuracy(data, m) for m in models],
            "brier": [brier(data, f.model, f.rationality, f.lapse) for f in fits],
        }
    )
    frame["delta_aic"] = frame["aic"] - frame["aic"].min()
    weights = np.exp(-frame["delta_aic"] / 2)
    frame["akaike_weight"] = weights / weights.sum()
    frame["rank"] = frame["aic"].rank(method="min").astype(int)
    return frame.sort_values("rank", kind="stable")[list(COMPARISON_COLUMNS)].reset_index(drop=True)


def calibration(
    guesses: pd.DataFrame, models: Sequence[str] = ("Q-OBS-P", "Q-OBS-D"), bins: int = 10
) -> pd.DataFrame:
    """The model's P(g*) (the observer itself) against the share of people choosing g*."""
    data = judged(guesses)
    edges = np.linspace(0, 1, bins + 1)
    rows = []
    for model in models:
        p = data[f"p_target_{model}"].to_numpy(dtype=float)
        correct = data["correct"].to_numpy(dtype=float)
        index = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
        for b in range(bins):
            mask = index == b
            if mask.any():
                rows.append(
                    (
                        model,
                        edges[b],
                        edges[b + 1],
                        float(p[mask].mean()),
                        float(correct[mask].mean()),
                        int(mask.sum()),
                    )
                )
    return pd.DataFrame(rows, columns=list(CALIBRATION_COLUMNS))
