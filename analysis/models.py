"""Human guesses against the model observers: fitted rationality, likelihood,
accuracy, Brier score, calibration, absolute fit, and which model explains people best.

Each model is a Boltzmann choice over the goals shown, with a lapse:

    P(g) = (1 - lapse) softmax(rationality * u_g) + lapse / G

where u_g are the model's utilities (``legibility.observers.goal_utilities``), so
rationality 1 and lapse 0 is the observer of the paper itself.

Every number says what it can bear: a profile interval that runs into the
search bound is "unbounded", a likelihood that is flat over a range of
rationalities is "not identified", two models that are reparametrisations of
each other on the data at hand are "tied", and every model gets an absolute
goodness of fit (deviance against the saturated per-prefix model).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize, stats

from analysis.data import MODELS
from legibility.inference import softmax

#: Columns of :func:`compare_models`.
COMPARISON_COLUMNS = (
    "model", "n", "rationality", "rationality_low", "rationality_high", "lapse", "log_likelihood",
    "log_likelihood_raw", "aic", "delta_aic", "akaike_weight", "accuracy", "brier", "rank", "tied_with",
    "identified", "deviance", "gof_df", "gof_p", "gof_p_bootstrap", "gof_groups", "gof_pooled", "note",
)  # fmt: skip
#: Columns of :func:`calibration`.
CALIBRATION_COLUMNS = (
    "model", "bin_low", "bin_high", "mean_model_p", "human_share", "human_low", "human_high", "n",
)  # fmt: skip
#: Columns of :func:`residuals`.
RESIDUAL_COLUMNS = ("model", "group", "n", "observed_share", "predicted_share", "residual")
#: The rationality is searched on [0, MAX_RATIONALITY].
MAX_RATIONALITY = 50.0
#: Log-likelihoods closer than this are the same (a likelihood ratio of 1.000001).
FLAT_TOLERANCE = 1e-6
#: The goodness-of-fit test pools prefixes with fewer guesses than this.
MIN_GROUP = 5
#: Data sets drawn for the parametric bootstrap p-value of the deviance.
BOOTSTRAP = 999


@dataclass(frozen=True)
class ModelFit:
    model: str
    n: int
    rationality: float
    rationality_ci: tuple[float, float]
    """Profile-likelihood interval at the requested level (95 % by default); the upper
    end is ``inf`` when the profile stays above the threshold up to MAX_RATIONALITY."""
    lapse: float
    log_likelihood: float
    log_likelihood_raw: float
    """Log-likelihood of the model itself (rationality 1, no lapse)."""
    aic: float
    low_at_bound: bool = False
    """The interval reaches rationality 0, the lower end of the search."""
    flat: tuple[float, float] | None = None
    """The rationalities whose profile log-likelihood is within FLAT_TOLERANCE of the
    maximum, when that range is wide: the estimate is not unique (not identified)."""

    @property
    def high_unbounded(self) -> bool:
        return bool(np.isinf(self.rationality_ci[1]))

    @property
    def note(self) -> str:
        notes = []
        if self.flat is not None:
            notes.append(
                f"not identified: the log-likelihood is flat (within {FLAT_TOLERANCE:g}) for rationality "
                f"{self.flat[0]:.4g} to {self.flat[1]:.4g}"
                + (" and beyond" if self.flat[1] >= MAX_RATIONALITY * (1 - 1e-9) else "")
            )
        if self.rationality >= MAX_RATIONALITY * (1 - 1e-6):
            notes.append(f"rationality at the search cap {MAX_RATIONALITY:g}")
        if self.high_unbounded:
            notes.append("interval unbounded above")
        if self.low_at_bound:
            notes.append("interval reaches 0 (the lower search bound)")
        return "; ".join(notes)


def _arrays(guesses: pd.DataFrame, model: str) -> tuple[np.ndarray, np.ndarray]:
    utilities = np.stack(guesses[f"features_{model}"].to_numpy()) if len(guesses) else np.zeros((0, 1))
    return utilities, guesses["chosen_goal"].to_numpy(dtype=int)


def _distinct(utilities: np.ndarray, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Identical (prefix, choice) pairs collapsed into counts: many people judge the
    same snippets, so the likelihood has far fewer distinct terms than guesses."""
    rows, counts = np.unique(np.column_stack([utilities, chosen]), axis=0, return_counts=True)
    return rows[:, :-1], rows[:, -1].astype(int), counts.astype(float)


def shown_goals(utilities: np.ndarray) -> np.ndarray:
    """G per row: the goals the participant was shown. A goal they were not shown (a judgement
    study's ``shown_goals``) has utility -inf: P = 0, and a lapse never names it."""
    counts: np.ndarray = np.isfinite(utilities).sum(axis=-1)
    return counts


def choice_probabilities(utilities: np.ndarray, rationality: float = 1.0, lapse: float = 0.0) -> np.ndarray:
    """(1 - lapse) softmax(rationality * u) + lapse / G over the shown goals, per row of utilities."""
    uniform = np.isfinite(utilities) * (lapse / shown_goals(utilities))[..., None]
    mixed: np.ndarray = (1 - lapse) * softmax(utilities, rationality) + uniform
    return mixed


def chosen_probability(utilities: np.ndarray, chosen: np.ndarray, rationality: float) -> np.ndarray:
    """softmax(rationality * u) of the chosen goal, per guess."""
    picked: np.ndarray = softmax(utilities, rationality)[np.arange(len(chosen)), chosen]
    return picked


def log_likelihood(
    utilities: np.ndarray,
    chosen: np.ndarray,
    rationality: float,
    lapse: float = 0.0,
    counts: np.ndarray | None = None,
) -> float:
    p = chosen_probability(utilities, chosen, rationality)
    terms = np.log((1 - lapse) * p + lapse / shown_goals(utilities))
    return float(terms.sum() if counts is None else np.dot(counts, terms))


def _best_lapse(
    utilities: np.ndarray, chosen: np.ndarray, rationality: float, counts: np.ndarray
) -> tuple[float, float]:
    """The lapse that maximises the likelihood at this rationality, and that likelihood."""
    p = chosen_probability(utilities, chosen, rationality)
    uniform = 1.0 / shown_goals(utilities)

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
    values = np.array([profile(b) for b in grid])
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
        return float(optimize.brentq(lambda x: profile(x) - threshold, a, b, xtol=1e-5))

    low_at_bound = beta <= 0 or profile(0.0) >= threshold
    low = 0.0 if low_at_bound else crossing(0.0, beta)
    high = np.inf if profile(MAX_RATIONALITY) >= threshold else crossing(beta, MAX_RATIONALITY)
    # Flat: rationalities 20 % and more away from the estimate (the grid's steps are 22 %)
    # as likely as it, to FLAT_TOLERANCE.
    near = np.array([beta / 1.2, min(beta * 1.2, MAX_RATIONALITY)])
    candidates = np.concatenate([grid, near])
    same = candidates[np.concatenate([values, [profile(b) for b in near]]) >= best - FLAT_TOLERANCE]
    span = (float(min(same.min(initial=beta), beta)), float(max(same.max(initial=beta), beta)))
    flat = span if span[1] >= 1.2 * span[0] * (1 - 1e-9) and span[1] > span[0] else None
    return ModelFit(
        model=model,
        n=len(all_chosen),
        rationality=beta,
        rationality_ci=(low, high),
        lapse=lapse,
        log_likelihood=best,
        log_likelihood_raw=log_likelihood(utilities, chosen, 1.0, 0.0, counts),
        aic=2 * 2 - 2 * best,
        low_at_bound=bool(low_at_bound),
        flat=flat,
    )


def predicted(guesses: pd.DataFrame, model: str, rationality: float = 1.0, lapse: float = 0.0) -> np.ndarray:
    """The model's P(g) for every guess (rows) and goal (columns)."""
    utilities, _ = _arrays(guesses, model)
    return choice_probabilities(utilities, rationality, lapse)


def accuracy(guesses: pd.DataFrame, model: str) -> float:
    """Share of guesses naming the model's most probable goal; when k goals tie for
    the most probable, a guess naming one of them counts 1/k."""
    if not len(guesses):
        return float("nan")
    utilities, chosen = _arrays(guesses, model)
    top = utilities.max(axis=1, keepdims=True)
    # exact ties in exact arithmetic can differ in the last bits (sums of floats)
    best = utilities >= top - 1e-12 * np.maximum(1.0, np.abs(top))
    credit = best[np.arange(len(chosen)), chosen] / best.sum(axis=1)
    return float(credit.mean())


def brier(guesses: pd.DataFrame, model: str, rationality: float = 1.0, lapse: float = 0.0) -> float:
    """Mean over guesses of sum_g (P(g) - [g chosen])^2."""
    if not len(guesses):
        return float("nan")
    p = predicted(guesses, model, rationality, lapse)
    onehot = np.zeros_like(p)
    onehot[np.arange(len(p)), guesses["chosen_goal"].to_numpy()] = 1.0
    return float(((p - onehot) ** 2).sum(axis=1).mean())


def judged(guesses: pd.DataFrame, *, include_excluded: bool = False) -> pd.DataFrame:
    """The guesses that are about the agent's goal (not practice, not attention checks),
    without those of participants the attention checks excluded unless asked."""
    keep = ~guesses["practice"] & ~guesses["attention"]
    if not include_excluded:
        keep &= ~guesses["excluded"]
    return guesses[keep]


def excluded_count(guesses: pd.DataFrame) -> tuple[int, int]:
    """Guesses about the goal from participants the attention checks excluded, and those participants."""
    part = guesses[~guesses["practice"] & ~guesses["attention"] & guesses["excluded"]]
    return len(part), int(part["participant"].nunique())


# ------------------------------------------------------------ absolute fit
@dataclass(frozen=True)
class GoodnessOfFit:
    """Deviance of a fitted model against the saturated model (one free choice
    distribution per prefix shown), G^2 = 2 sum O log(O / E).

    Asymptotically chi^2 with ``df`` = groups x (G - 1) - 2 (rationality and lapse)
    when the expected counts are not small. Prefixes with fewer than MIN_GROUP
    guesses are pooled, in order of the model's P(g*), into groups of at least
    MIN_GROUP (as Hosmer and Lemeshow do). With many small expected counts the
    chi^2 reference is rough (G^2 then tends to fall below df), so a parametric
    bootstrap p-value is given too. Guesses are treated as independent given the
    prefix: a participant's own consistency is not modelled.
    """

    deviance: float
    df: int
    p_value: float
    """From chi^2(df)."""
    p_bootstrap: float
    """Parametric bootstrap: the share of BOOTSTRAP data sets drawn from the fitted
    model (same prefixes, same numbers of guesses) whose deviance is at least this
    one, (1 + k) / (1 + BOOTSTRAP). It needs no large expected counts; not refitting
    each draw makes it slightly conservative."""
    groups: int
    pooled_prefixes: int
    """How many prefixes went into pooled groups."""
    table: pd.DataFrame
    """Per group: ``group``, ``n``, ``target`` (the target goal; one per study),
    observed counts ``o_<g>`` and expected counts ``e_<g>`` per goal."""


def _groups(guesses: pd.DataFrame, p_target: np.ndarray) -> np.ndarray:
    """A group label per guess: its prefix, or a pool of sparse prefixes."""
    sizes = guesses.groupby("prefix")["prefix"].transform("size").to_numpy()
    labels: np.ndarray = guesses["prefix"].to_numpy(dtype=object).copy()
    sparse = sizes < MIN_GROUP
    if sparse.any():
        prefixes = pd.DataFrame({"prefix": labels[sparse], "p": p_target[sparse]})
        order = prefixes.groupby("prefix")["p"].agg(["first", "size"]).sort_values("first", kind="stable")
        pool, filled, name = {}, 0, 0
        for prefix, size in zip(order.index, order["size"], strict=True):
            pool[prefix] = f"pool {name}"
            filled += size
            if filled >= MIN_GROUP:
                name, filled = name + 1, 0
        if filled and name > 0:  # a short last pool joins the one before it
            for prefix, label in pool.items():
                if label == f"pool {name}":
                    pool[prefix] = f"pool {name - 1}"
        labels[sparse] = [pool[p] for p in labels[sparse]]
    return labels


def goodness_of_fit(
    guesses: pd.DataFrame, model: str, rationality: float, lapse: float, *, seed: int = 0
) -> GoodnessOfFit:
    """The absolute fit of ``model`` at (``rationality``, ``lapse``) to these guesses."""
    p = predicted(guesses, model, rationality, lapse)
    n_goals = p.shape[1]
    target = guesses["target_goal"].to_numpy(dtype=int)
    labels = _groups(guesses, p[np.arange(len(p)), target])
    observed = np.zeros_like(p)
    observed[np.arange(len(p)), guesses["chosen_goal"].to_numpy(dtype=int)] = 1.0
    columns = {f"o_{g}": observed[:, g] for g in range(n_goals)} | {f"e_{g}": p[:, g] for g in range(n_goals)}
    table = (
        pd.DataFrame({"group": labels, "n": 1, "target": target, **columns})
        .groupby("group", sort=False)
        .agg({"n": "sum", "target": "first", **{c: "sum" for c in columns}})
        .reset_index()
    )
    o = table[[f"o_{g}" for g in range(n_goals)]].to_numpy()
    e = table[[f"e_{g}" for g in range(n_goals)]].to_numpy()
    deviance = float(_deviance(o, e).item())
    df = len(table) * (n_goals - 1) - 2
    p_value = float(stats.chi2.sf(deviance, df)) if df > 0 else float("nan")
    # one row per prefix: its P(g) (the same for all its guesses), guesses and group
    first = ~guesses["prefix"].duplicated().to_numpy()
    sizes = guesses.groupby("prefix", sort=False)["prefix"].size().to_numpy()
    group_of = pd.Index(table["group"]).get_indexer(labels[first])
    simulated = _bootstrap_deviances(p[first], sizes, group_of, e, seed=seed)
    p_bootstrap = float((1 + np.sum(simulated >= deviance - 1e-9)) / (1 + len(simulated)))
    pooled = int(
        guesses.loc[pd.Series(labels, index=guesses.index).str.startswith("pool "), "prefix"].nunique()
    )
    return GoodnessOfFit(deviance, df, p_value, p_bootstrap, len(table), pooled, table)


def _deviance(o: np.ndarray, e: np.ndarray) -> np.ndarray:
    """2 sum O log(O / E) over the last two axes (0 log 0 = 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(o > 0, o * np.log(o / e), 0.0)
    statistic: np.ndarray = 2 * terms.sum(axis=(-2, -1))
    return statistic


def _bootstrap_deviances(
    p: np.ndarray, sizes: np.ndarray, group_of: np.ndarray, e: np.ndarray, *, seed: int
) -> np.ndarray:
    """Deviances of BOOTSTRAP data sets: each prefix's counts drawn from
    Multinomial(its guesses, its P(g)), then summed into the test's groups."""
    rng = np.random.default_rng(seed)
    indicator = np.zeros((len(e), len(p)))
    indicator[group_of, np.arange(len(p))] = 1.0
    out = np.empty(BOOTSTRAP)
    for start in range(0, BOOTSTRAP, 100):  # in chunks, to bound memory on large studies
        b = min(100, BOOTSTRAP - start)
        counts = rng.multinomial(sizes, p / p.sum(axis=1, keepdims=True), size=(b, len(p)))  # [b, P, G]
        out[start : start + b] = _deviance(np.einsum("kp,bpg->bkg", indicator, counts), e[None])
    return out


def residuals(guesses: pd.DataFrame, fits: pd.DataFrame) -> pd.DataFrame:
    """Per model (a row of :func:`compare_models`: ``model``, ``rationality``, ``lapse``)
    and goodness-of-fit group: the share of people naming the target, the fitted
    model's expected share, and the Pearson residual of that count."""
    frames = []
    for fit in fits.itertuples(index=False):
        if not fit.n:
            continue
        table = goodness_of_fit(guesses, fit.model, fit.rationality, fit.lapse).table
        rows, target = np.arange(len(table)), table["target"].to_numpy(dtype=int)
        o = table[[c for c in table if c.startswith("o_")]].to_numpy()[rows, target]
        e = table[[c for c in table if c.startswith("e_")]].to_numpy()[rows, target]
        n = table["n"].to_numpy(dtype=float)
        variance = e * (1 - e / n)
        with np.errstate(divide="ignore", invalid="ignore"):
            residual = np.where(variance > 0, (o - e) / np.sqrt(variance), 0.0)
        frames.append(pd.DataFrame({
            "model": fit.model, "group": table["group"], "n": table["n"], "observed_share": o / n,
            "predicted_share": e / n, "residual": residual,
        }))  # fmt: skip
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(RESIDUAL_COLUMNS))


# ------------------------------------------------------------ comparison
def reparametrisations(guesses: pd.DataFrame, models: Sequence[str]) -> dict[str, list[str]]:
    """Per model, the other models that are the same model on these guesses.

    Two models' choice probabilities depend on the utilities only through
    rationality * (u_g - mean_h u_h) per prefix; when those centred utilities of
    one model are a positive multiple c of the other's on every guess, the models
    give the same likelihood at rationalities beta and beta / c: they are tied.
    """
    centred = {}
    for m in models:
        u, _ = _arrays(guesses, m)
        centred[m] = u - u.mean(axis=1, keepdims=True)
    tied: dict[str, list[str]] = {m: [] for m in models}
    for i, a in enumerate(models):
        for b in models[i + 1 :]:
            x, y = centred[a].ravel(), centred[b].ravel()
            scale = max(np.abs(x).max(initial=0.0), np.abs(y).max(initial=0.0))
            if scale == 0:
                same = True  # both say nothing about the goals
            else:
                c = float(np.dot(x, y) / np.dot(y, y)) if np.dot(y, y) > 0 else 0.0
                same = c > 0 and np.abs(x - c * y).max() <= 1e-9 * scale
            if same:
                tied[a].append(b)
                tied[b].append(a)
    return tied


def compare_models(
    guesses: pd.DataFrame,
    models: Sequence[str] = MODELS,
    *,
    level: float = 0.95,
    include_excluded: bool = False,
) -> pd.DataFrame:
    """One row per model, ranked by AIC (all models have the same two parameters);
    models that are reparametrisations of each other share a rank (``tied_with``)."""
    data = judged(guesses, include_excluded=include_excluded)
    fits = [fit_model(data, m, level=level) for m in models]
    fit_tests = [goodness_of_fit(data, f.model, f.rationality, f.lapse) if f.n else None for f in fits]
    tied = reparametrisations(data, list(models)) if len(data) else {m: [] for m in models}
    nan = float("nan")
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
            "tied_with": [", ".join(tied[m]) for m in models],
            "identified": [f.flat is None for f in fits],
            "deviance": [g.deviance if g else nan for g in fit_tests],
            "gof_df": [g.df if g else 0 for g in fit_tests],
            "gof_p": [g.p_value if g else nan for g in fit_tests],
            "gof_p_bootstrap": [g.p_bootstrap if g else nan for g in fit_tests],
            "gof_groups": [g.groups if g else 0 for g in fit_tests],
            "gof_pooled": [g.pooled_prefixes if g else 0 for g in fit_tests],
            "note": [f.note for f in fits],
        }
    )
    _rank_by_aic(frame, models=list(models), tied=tied)
    return frame.sort_values(["rank", "aic"], kind="stable")[list(COMPARISON_COLUMNS)].reset_index(drop=True)


#: A model's note says its absolute fit is rejected below this bootstrap p-value.
FIT_REJECTED_BELOW = 0.05


def _rank_by_aic(frame: pd.DataFrame, *, models: list[str], tied: dict[str, list[str]]) -> None:
    """Akaike weights and ranks (tied models rank as the best of their group); a model whose
    absolute fit is rejected says so in its note."""
    rejected = frame["gof_p_bootstrap"] < FIT_REJECTED_BELOW
    frame.loc[rejected, "note"] = [
        "; ".join(filter(None, [f"absolute fit rejected (bootstrap p < {FIT_REJECTED_BELOW}): the model does not "
                                "describe these guesses", n])) for n in frame.loc[rejected, "note"]
    ]  # fmt: skip
    frame["delta_aic"] = frame["aic"] - frame["aic"].min()
    weights = np.exp(-frame["delta_aic"] / 2)
    frame["akaike_weight"] = weights / weights.sum()
    # tied models are one model: each ranks as the best of its group
    group_aic = frame["aic"].copy()
    for i, m in enumerate(models):
        for other in tied[m]:
            group_aic[i] = min(group_aic[i], frame.loc[models.index(other), "aic"])
    frame["rank"] = group_aic.rank(method="min").astype(int)


def calibration(
    guesses: pd.DataFrame,
    models: Sequence[str] = MODELS,
    bins: int = 10,
    *,
    level: float = 0.95,
    include_excluded: bool = False,
) -> pd.DataFrame:
    """The model's P(g*) (the observer itself: softmax of its utilities, rationality 1,
    no lapse) against the share of people choosing g*, with the bin's count and a
    Clopper-Pearson interval of that share at ``level`` (guesses taken as independent).
    Every model observer by default (Q-OBS-P, Q-OBS-D, Q-OBS-L)."""
    data = judged(guesses, include_excluded=include_excluded)
    edges = np.linspace(0, 1, bins + 1)
    rows = []
    target = data["target_goal"].to_numpy(dtype=int)
    for model in models:
        p = predicted(data, model)[np.arange(len(data)), target] if len(data) else np.zeros(0)
        correct = data["correct"].to_numpy(dtype=float)
        index = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
        for b in range(bins):
            mask = index == b
            if mask.any():
                k, n = int(correct[mask].sum()), int(mask.sum())
                ci = stats.binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
                rows.append((model, edges[b], edges[b + 1], float(p[mask].mean()), k / n, ci.low, ci.high, n))
    return pd.DataFrame(rows, columns=list(CALIBRATION_COLUMNS))
