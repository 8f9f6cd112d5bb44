"""``legibility analyze``: a Markdown report with tables and figures (PNG and SVG) for every study."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import matplotlib

if "ipykernel" not in sys.modules:
    matplotlib.use("Agg")  # the CLI writes files; notebooks keep their inline backend
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from sqlalchemy import select
from sqlalchemy.exc import OperationalError, ProgrammingError

from analysis.data import StudyData, load_study
from analysis.figures import legibility_bar_figure, save_figure
from analysis.judgement import human_curves, spearman, stop_summary, trajectory_legibility
from analysis.models import (
    BOOTSTRAP,
    FLAT_TOLERANCE,
    MAX_RATIONALITY,
    MIN_GROUP,
    calibration,
    compare_models,
    excluded_count,
    judged,
    residuals,
)
from analysis.outcomes import learning_outcomes
from legibility.colours import condition_colour, condition_colours
from legibility.observers import ObserverName
from server.db import Database, MissingDatabase, hide_password, require_database, shown_url
from server.models import Study

__all__ = [
    "MissingDatabase", "analyze", "analyze_study", "calibration_figure", "curves_figure", "learning_curves",
    "learning_curves_figure", "markdown_table", "residual_figure", "study_slugs",
]  # fmt: skip

MODEL_NOTE = (
    "Boltzmann choice with a lapse per model, P(g) = (1 - lapse) softmax(rationality u_g) + lapse / G, "
    "fitted by maximum likelihood (`log_likelihood`; `log_likelihood_raw` is the model as the paper uses it, "
    "rationality 1 and no lapse); rationality searched on [0, {cap:g}] with a 95 % profile-likelihood "
    'interval ("unbounded above" when the profile stays above the threshold up to the cap; '
    "a note when it reaches 0). Ranked by AIC; models whose centred utilities are positive multiples "
    "of each other on these guesses are the same model (`tied_with`, one rank). `identified` is False "
    "when the log-likelihood is flat (within {tol:g}) over a wide range of rationalities: the estimate "
    "is then one of many. Absolute fit: `deviance` G^2 = 2 sum O log(O/E) against the saturated model "
    "(a free choice distribution per prefix shown), `gof_df` = groups x (G - 1) - 2, `gof_p` from "
    "chi^2(df), which needs expected counts that are not small; prefixes with fewer than {pool} guesses "
    "are pooled in order of the model's P(g*) (`gof_pooled` prefixes, `gof_groups` groups). "
    "`gof_p_bootstrap` is a parametric bootstrap p-value ({boot} data sets drawn from the fitted model "
    "at the same prefixes, not refitted: slightly conservative) that does not need large counts. Both "
    "assume guesses independent given the prefix (a participant's own consistency is not modelled). "
    "A small p says the model does not describe these people, whatever its rank. Accuracy counts 1/k when k goals tie for the model's most probable."
)


def markdown_table(frame: pd.DataFrame) -> str:
    """A Markdown table; numbers with 6 significant digits (what the tests read back)."""

    def fmt(value: Any) -> str:
        if isinstance(value, float | np.floating):
            if value == np.inf:
                return "unbounded above"
            return "–" if not np.isfinite(value) else f"{value:.6g}"
        return str(value)

    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def study_slugs(url: str) -> list[str]:
    require_database(url)
    db = Database(url)
    try:
        with db.read() as session:
            return list(session.scalars(select(Study.slug).order_by(Study.id)))
    except (OperationalError, ProgrammingError) as exc:  # e.g. no studies table
        raise MissingDatabase(
            f"{shown_url(url)} is not a study database ({hide_password(str(exc.orig), url)})"
        ) from None
    finally:
        db.dispose()


def _figure(lines: list[str], figure: Figure, *, out: Path, name: str, caption: str) -> None:
    save_figure(figure, out / f"{name}.png")
    plt.close(figure)
    lines += [f"![{caption}]({name}.png)", "", f"(vector: [{name}.svg]({name}.svg))", ""]


def _model_section(data: StudyData, out: Path, *, include_excluded: bool) -> tuple[list[str], dict[str, Any]]:
    guesses = judged(data.guesses, include_excluded=include_excluded)
    models = compare_models(data.guesses, include_excluded=include_excluded)
    lines = ["### Human guesses against the model observers", "",
             MODEL_NOTE.format(cap=MAX_RATIONALITY, tol=FLAT_TOLERANCE, pool=MIN_GROUP, boot=BOOTSTRAP), "",
             markdown_table(models), ""]  # fmt: skip
    res = residuals(guesses, models)
    _figure(lines, residual_figure(res, models), out=out, name=f"{data.slug}-residuals", caption="per-prefix residuals")
    cal = calibration(data.guesses, include_excluded=include_excluded)
    lines += ["### Calibration", "", "Per bin of the model's P(g*): the share of people naming g* with its "
              "95 % Clopper-Pearson interval (guesses taken as independent) and the bin's count n.", ""]  # fmt: skip
    _figure(lines, calibration_figure(cal), out=out, name=f"{data.slug}-calibration", caption="calibration")
    lines += [markdown_table(cal), ""]
    return lines, {"models": models, "residuals": res, "calibration": cal}


def analyze_study(
    data: StudyData, out: Path, *, include_excluded: bool = False
) -> tuple[list[str], dict[str, Any]]:
    """The report section of one study and the numbers behind it."""
    lines = [f"## {data.slug} ({data.kind})", ""]
    numbers: dict[str, Any] = {}
    guesses = judged(data.guesses, include_excluded=include_excluded)
    excluded, excluded_people = excluded_count(data.guesses)
    numbers["excluded"] = excluded
    treatment = "included (--include-excluded)" if include_excluded else "left out"
    lines.append(f"{len(data.guesses)} answers from {data.guesses['participant'].nunique()} participants; "
                 f"{len(guesses)} about the goal analysed (practice and attention checks aside). "
                 f"{excluded} answers about the goal from {excluded_people} participants excluded by the "
                 f"attention checks are {treatment}.")  # fmt: skip
    lines.append("")
    if len(guesses):
        section, found = _model_section(data, out, include_excluded=include_excluded)
        lines += section
        numbers |= found
    if data.kind == "judgement" and len(guesses):
        section, found = _judgement_section(data, out)
        lines += section
        numbers |= found
    if data.kind in ("learning", "simulation") and len(data.trajectories):
        section, found = _learning_section(data, out)
        lines += section
        numbers |= found
    return lines, numbers


def _judgement_section(data: StudyData, out: Path) -> tuple[list[str], dict[str, Any]]:
    """Each trajectory's legibility as people read it, against the model's, and the stops."""
    lines: list[str] = []
    numbers: dict[str, Any] = {}
    legib = trajectory_legibility(data)
    numbers["trajectory_legibility"] = legib
    if len(legib):
        rho = spearman(legib["human_legibility"].to_numpy(), legib["model_legibility"].to_numpy())
        numbers["spearman"] = rho
        lines += ["### Human legibility of each trajectory", "", markdown_table(legib), "",
                  f"Spearman rho (human vs model lambda) = {rho.rho:.6g}, p = {rho.p_value:.6g}, "
                  f"bootstrap 95 % CI [{rho.ci[0]:.6g}, {rho.ci[1]:.6g}], n = {rho.n}", ""]  # fmt: skip
        _figure(lines, curves_figure(human_curves(data)), out=out, name=f"{data.slug}-human-vs-model",
                caption="human vs model")  # fmt: skip
    stops = stop_summary(data)
    if len(stops):
        numbers["stop"] = stops
        lines += ["### Stop when you know", "", markdown_table(stops), ""]
    return lines, numbers


def _learning_section(data: StudyData, out: Path) -> tuple[list[str], dict[str, Any]]:
    """The conditions' final trajectories against the baseline, and their learning curves."""
    outcomes = learning_outcomes(data.trajectories, env=data.env)
    lines = ["### Learning outcomes", "", "Final greedy trajectories; legibility over the runs that reach "
             f"the target; two-sided Mann-Whitney U against {outcomes['baseline'].iloc[0]}, Holm-adjusted "
             "(the figure's marks are from `p_holm`).", "", markdown_table(outcomes), ""]  # fmt: skip
    bars = outcomes.rename(
        columns={"condition": "algorithm", "p_value": "p_value_vs_q_l", "p_holm": "p_holm_vs_q_l",
                 "runs": "sessions"}
    ).assign(env=data.slug)  # fmt: skip
    baseline = str(outcomes["baseline"].iloc[0])
    _figure(lines, legibility_bar_figure(bars, baseline=baseline), out=out, name=f"{data.slug}-legibility",
            caption="legibility")  # fmt: skip
    if len(data.episodes):
        _figure(lines, learning_curves_figure(data), out=out, name=f"{data.slug}-learning-curves",
                caption="learning curves")  # fmt: skip
    return lines, {"outcomes": outcomes}


def analyze(
    url: str, out: str | Path, slugs: list[str] | None = None, *, include_excluded: bool = False
) -> dict[str, dict[str, Any]]:
    """Write ``report.md`` and the figures for the given studies (default: all) into ``out``."""
    known = study_slugs(url)  # refuses a missing database before anything is written
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Legibility study report", ""]
    numbers = {}
    for slug in slugs or known:
        section, numbers[slug] = analyze_study(
            load_study(url, slug), folder, include_excluded=include_excluded
        )
        lines += section
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    return numbers


def _model_colour(model: str) -> str:
    return condition_colour(model)


def residual_figure(res: pd.DataFrame, models: pd.DataFrame) -> Figure:
    """Per model: each prefix's (or pool's) Pearson residual of the target count against
    the fitted P(g*); within +-2 is what a fitting model shows about 95 % of the time."""
    names = list(models["model"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.2), squeeze=False, sharey=True)
    for ax, row in zip(axes[0], models.itertuples(index=False), strict=True):
        part = res[res["model"] == row.model]
        ax.axhspan(-2, 2, color="#eeeeee", zorder=0)
        ax.axhline(0, color="#888888", linewidth=0.8)
        ax.scatter(part["predicted_share"], part["residual"], s=8 + 2 * np.sqrt(part["n"]),
                   color=_model_colour(row.model), alpha=0.8, edgecolor="none")  # fmt: skip
        ax.set_xlim(0, 1)
        ax.set_xlabel("fitted P(g*) of the prefix", fontsize=8)
        title = f"{row.model}: G² = {row.deviance:.1f}, df = {row.gof_df},\n"
        title += f"p = {row.gof_p:.2g} (χ²), {row.gof_p_bootstrap:.2g} (bootstrap)"
        ax.set_title(title, fontsize=8)
    axes[0, 0].set_ylabel("Pearson residual of the g* count")
    fig.text(0.5, 0.0, "One point per prefix (or pool of sparse prefixes), area by its number of guesses; "
             "grey band: ±2.", ha="center", va="bottom", fontsize=7)  # fmt: skip
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    return fig


def calibration_figure(cal: pd.DataFrame) -> Figure:
    fig, ax = plt.subplots(figsize=(4.6, 4.4))
    ax.plot([0, 1], [0, 1], color="#999999", linestyle="--", linewidth=1, label="perfect calibration")
    for model, part in cal.groupby("model", sort=False):
        colour = _model_colour(str(model))
        y = part["human_share"].to_numpy()
        err = np.vstack([y - part["human_low"].to_numpy(), part["human_high"].to_numpy() - y])
        ax.errorbar(part["mean_model_p"], y, yerr=err, marker="o", markersize=4, capsize=2, color=colour,
                    label=f"{model} (95 % CI)")  # fmt: skip
        for x, yy, n in zip(part["mean_model_p"], y, part["n"], strict=True):
            ax.annotate(f"{n}", (x, yy), textcoords="offset points", xytext=(4, -9), fontsize=6, color=colour)
    ax.set_xlabel("model P(g* | prefix), bin mean")
    ax.set_ylabel("share of people choosing g*")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, loc="upper left", title="numbers: guesses per bin", title_fontsize=7)
    fig.tight_layout()
    return fig


def curves_figure(curves: pd.DataFrame) -> Figure:
    """Per trajectory: the share of people naming g* and the Q-OBS-P model's P(g*) at
    each prefix length asked."""
    labels = list(dict.fromkeys(curves["label"]))
    cols = min(4, len(labels))
    rows = int(np.ceil(len(labels) / cols))
    height = 2.4 * rows + 0.7
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, height), squeeze=False)
    for ax, label in zip(axes.flat, labels, strict=False):
        part = curves[curves["label"] == label].sort_values("prefix_length")
        ax.plot(part["prefix_length"], part["human_p_target"], marker="o", color=condition_colour(ObserverName.HUMAN),
                label="people (share naming g*)")  # fmt: skip
        ax.plot(part["prefix_length"], part["model_p_target"], marker="s", color=condition_colour("Q-OBS-P"),
                label="Q-OBS-P model P(g*)")  # fmt: skip
        ax.set_ylim(0, 1)
        ax.set_title(str(label)[:40], fontsize=8)
        ax.set_xlabel("prefix steps", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("P(g* | prefix)", fontsize=8)
    for ax in list(axes.flat)[len(labels) :]:
        ax.axis("off")
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=2, fontsize=8, frameon=False)
    # fixed margins: tight or constrained layout costs seconds per panel on large studies
    fig.subplots_adjust(left=0.08, right=0.98, top=1 - 0.35 / height, bottom=0.75 / height, hspace=0.55,
                        wspace=0.3)  # fmt: skip
    return fig


def learning_curves(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per condition and episode: runs, runs whose greedy rollout reaches the target,
    and the mean and SEM of those runs' greedy legibility."""
    frame = episodes.assign(reached=episodes["greedy_reached"].fillna(False).astype(bool))
    legib = frame["greedy_legibility"].astype(float).where(frame["reached"])
    grouped = frame.assign(legibility=legib).groupby(["condition", "episode"], sort=False)
    out = grouped.agg(runs=("run", "size"), reaching=("reached", "sum"), mean_legibility=("legibility", "mean"),
                      sd=("legibility", "std")).reset_index()  # fmt: skip
    out["sem"] = out["sd"] / np.sqrt(out["reaching"].where(out["reaching"] > 1))
    return out.drop(columns="sd")


def learning_curves_figure(data: StudyData) -> Figure:
    curves = learning_curves(data.episodes)
    observers = data.trajectories.groupby("condition", sort=False)["observer"].first()
    colours = condition_colours([(str(c), str(o)) for c, o in observers.items()])
    fig, axes = plt.subplots(
        3, 1, figsize=(6.4, 7.2), sharex=True, gridspec_kw={"height_ratios": [2, 1.2, 1]}
    )
    others: list[str] = []
    for condition, part in curves.groupby("condition", sort=False):
        colour = colours.get(str(condition)) or condition_colour(str(condition), others=others)
        x = part["episode"].to_numpy()
        mean, sem = part["mean_legibility"].to_numpy(), part["sem"].to_numpy()
        axes[0].plot(x, mean, color=colour, label=str(condition), marker="." if len(x) < 30 else None)
        axes[0].fill_between(x, mean - np.nan_to_num(sem), mean + np.nan_to_num(sem), color=colour, alpha=0.2)
        axes[1].plot(x, part["reaching"] / part["runs"], color=colour)
        axes[2].step(x, part["reaching"], where="mid", color=colour)
        axes[2].step(x, part["runs"], where="mid", color=colour, linestyle=":", linewidth=0.8)
    axes[0].set_ylabel("greedy legibility λ\n(runs reaching g*, ± SEM)")
    axes[0].set_ylim(0, 1)
    axes[0].legend(fontsize=8, ncol=3, loc="lower right")
    axes[1].set_ylabel("share of runs\nreaching g*")
    axes[1].set_ylim(0, 1.05)
    axes[2].set_ylabel("n runs\n(reaching: solid,\nall: dotted)", fontsize=8)
    axes[2].set_xlabel("episode")
    fig.tight_layout()
    return fig
