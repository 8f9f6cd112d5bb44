"""``legibility analyze``: a Markdown report with tables and PNG figures for every study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from sqlalchemy import select

from analysis.data import StudyData, load_study
from analysis.judgement import human_curves, spearman, stop_summary, trajectory_legibility
from analysis.models import calibration, compare_models, judged
from analysis.outcomes import learning_outcomes
from legibility.plots import legibility_bar_figure
from server.db import Database
from server.models import Study


def markdown_table(frame: pd.DataFrame) -> str:
    """A Markdown table; numbers with 6 significant digits (what the tests read back)."""

    def fmt(value: Any) -> str:
        if isinstance(value, float | np.floating):
            return "–" if not np.isfinite(value) else f"{value:.6g}"
        return str(value)

    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def study_slugs(url: str) -> list[str]:
    db = Database(url)
    try:
        with db.transaction() as session:
            return list(session.scalars(select(Study.slug).order_by(Study.id)))
    finally:
        db.dispose()


def analyze_study(data: StudyData, out: Path) -> tuple[list[str], dict[str, Any]]:
    """The report section of one study and the numbers behind it."""
    lines = [f"## {data.slug} ({data.kind})", ""]
    numbers: dict[str, Any] = {}
    guesses = judged(data.guesses)
    lines.append(f"{len(data.guesses)} answers from {data.guesses['participant'].nunique()} participants "
                 f"({len(guesses)} about the goal; practice and attention checks aside).")  # fmt: skip
    lines.append("")
    if len(guesses):
        models = compare_models(data.guesses)
        numbers["models"] = models
        lines += ["### Human guesses against the model observers", "",
                  "Boltzmann choice with a lapse per model, fitted by maximum likelihood (95 % profile "
                  "interval of the rationality); ranked by AIC.", "", markdown_table(models), ""]  # fmt: skip
        cal = calibration(data.guesses)
        numbers["calibration"] = cal
        figure = _calibration_figure(cal)
        figure.savefig(out / f"{data.slug}-calibration.png", dpi=110)
        plt.close(figure)
        lines += [
            "### Calibration",
            "",
            f"![calibration]({data.slug}-calibration.png)",
            "",
            markdown_table(cal),
            "",
        ]
    if data.kind == "judgement" and len(guesses):
        legib = trajectory_legibility(data)
        numbers["trajectory_legibility"] = legib
        if len(legib):
            rho = spearman(legib["human_legibility"].to_numpy(), legib["model_legibility"].to_numpy())
            numbers["spearman"] = rho
            lines += ["### Human legibility of each trajectory", "", markdown_table(legib), "",
                      f"Spearman rho (human vs model lambda) = {rho.rho:.6g}, p = {rho.p_value:.6g}, "
                      f"bootstrap 95 % CI [{rho.ci[0]:.6g}, {rho.ci[1]:.6g}], n = {rho.n}", ""]  # fmt: skip
            curves = human_curves(data)
            figure = _curves_figure(curves)
            figure.savefig(out / f"{data.slug}-human-vs-model.png", dpi=110)
            plt.close(figure)
            lines += [f"![human vs model]({data.slug}-human-vs-model.png)", ""]
        stops = stop_summary(data)
        if len(stops):
            numbers["stop"] = stops
            lines += ["### Stop when you know", "", markdown_table(stops), ""]
    if data.kind in ("learning", "simulation") and len(data.trajectories):
        outcomes = learning_outcomes(data.trajectories)
        numbers["outcomes"] = outcomes
        lines += ["### Learning outcomes", "", "Final greedy trajectories; Mann-Whitney U against "
                  f"{outcomes['baseline'].iloc[0]}, Holm-adjusted.", "", markdown_table(outcomes), ""]  # fmt: skip
        bars = outcomes.rename(columns={"condition": "algorithm", "p_value": "p_value_vs_q_l"}).assign(
            env=data.slug
        )
        figure = legibility_bar_figure(bars)
        figure.savefig(out / f"{data.slug}-legibility.png", dpi=110)
        plt.close(figure)
        lines += [f"![legibility]({data.slug}-legibility.png)", ""]
        if len(data.episodes):
            figure = _learning_curves(data)
            figure.savefig(out / f"{data.slug}-learning-curves.png", dpi=110)
            plt.close(figure)
            lines += [f"![learning curves]({data.slug}-learning-curves.png)", ""]
    return lines, numbers


def analyze(url: str, out: str | Path, slugs: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Write ``report.md`` and the figures for the given studies (default: all) into ``out``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Legibility study report", ""]
    numbers = {}
    for slug in slugs or study_slugs(url):
        section, numbers[slug] = analyze_study(load_study(url, slug), folder)
        lines += section
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    return numbers


def _calibration_figure(cal: pd.DataFrame) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(4.2, 4))
    ax.plot([0, 1], [0, 1], color="#999999", linestyle="--", linewidth=1)
    for model, part in cal.groupby("model"):
        ax.plot(part["mean_model_p"], part["human_share"], marker="o", label=model)
    ax.set_xlabel("model P(g* | prefix)")
    ax.set_ylabel("share of people choosing g*")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _curves_figure(curves: pd.DataFrame) -> plt.Figure:
    labels = list(dict.fromkeys(curves["label"]))
    cols = min(4, len(labels))
    rows = int(np.ceil(len(labels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.6 * rows), squeeze=False)
    for ax, label in zip(axes.flat, labels, strict=False):
        part = curves[curves["label"] == label].sort_values("prefix_length")
        ax.plot(part["prefix_length"], part["human_p_target"], marker="o", label="people")
        ax.plot(part["prefix_length"], part["model_p_target"], marker="s", label="Q-OBS-P model")
        ax.set_ylim(0, 1)
        ax.set_title(str(label)[:40], fontsize=8)
        ax.set_xlabel("prefix steps", fontsize=8)
    for ax in list(axes.flat)[len(labels) :]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _learning_curves(data: StudyData) -> plt.Figure:
    episodes = data.episodes
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for condition, part in episodes.groupby("condition", sort=False):
        curve = part.groupby("episode")["greedy_legibility"].mean()
        ax.plot(curve.index, curve.to_numpy(), label=str(condition))
    ax.set_xlabel("episode")
    ax.set_ylabel("greedy legibility (reaching runs)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
