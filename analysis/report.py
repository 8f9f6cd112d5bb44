"""``legibility analyze``: a Markdown report with tables and figures (PNG and SVG) for every study."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import matplotlib

if "ipykernel" not in sys.modules:
    matplotlib.use("Agg")  # the CLI writes files; notebooks keep their inline backend
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.text import Text
from matplotlib.transforms import Bbox
from sqlalchemy import select
from sqlalchemy.exc import OperationalError, ProgrammingError
from tqdm import tqdm

from analysis.data import StoredStudy, StudyData, read_export, read_study, study_data
from analysis.figures import Progress, legibility_bar_figure, save_figure
from analysis.judgement import SpearmanResult, human_curves, spearman, stop_summary, trajectory_legibility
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
from analysis.plane import PlaneStudy, plane_answers, plane_report, plane_tables
from legibility.colours import condition_colour, condition_colours
from legibility.environment import N_ACTIONS
from legibility.observers import ObserverName
from server.db import Database, MissingDatabase, hide_password, require_database, shown_url
from server.models import Study
from server.studies.warnings import counted

__all__ = [
    "MissingDatabase", "Progress", "analyze", "analyze_study", "calibration_figure", "curves_figure",
    "learning_curves", "learning_curves_figure", "markdown_table", "model_summary", "residual_figure", "study_slugs",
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
    "A small p says the model does not describe these people, whatever its rank. Accuracy counts 1/k when k goals tie for the model's most probable. "
    "The table shows the main columns at 3 significant digits; the CSV beside it has every column named here."
)


#: The columns of a study's models table in report.md; ``<slug>-models.csv`` beside it has all of them.
MODEL_SUMMARY_COLUMNS = (
    "model", "n", "rank", "rationality (95 % CI)", "lapse", "delta_aic", "accuracy", "gof_p_bootstrap",
)  # fmt: skip
#: The columns of the learning outcomes table in report.md (``<slug>-outcomes.csv`` has all of them).
OUTCOME_SUMMARY_COLUMNS = ("condition", "shaping", "runs", "successes", "mean_legibility", "sem", "p_holm", "rank_biserial")
#: Significant digits of the numbers in report.md (the CSV files beside it keep full precision).
DIGITS = 3
#: A marker per observer beside its colour (legibility.colours), in the figures that compare them.
MARKERS: dict[str, str] = {
    ObserverName.Q_OBS_P: "s", ObserverName.Q_OBS_D: "^", ObserverName.Q_OBS_L: "D", ObserverName.HUMAN: "o",
}  # fmt: skip
#: Where a count label may go around its point (offset points, tried in order): the first
#: that overlaps no other label or point and stays inside the axes is taken, else none.
LABEL_OFFSETS = ((5, -11), (5, 4), (-5, 4), (-5, -11), (8, -4), (-8, -4), (0, 7), (0, -15))
#: How far apart (in prefix steps) the human-vs-model figure draws the models' points at one
#: prefix: two models with the same P(g*) would otherwise hide one another.
DODGE = 0.12
#: Marker area (points^2) of the residual-plot point that stands for the most guesses.
LARGEST_AREA = 220.0


def _number(value: Any, digits: int = DIGITS) -> str:
    if isinstance(value, float | np.floating):
        if value == np.inf:
            return "unbounded above"
        return "–" if not np.isfinite(value) else f"{value:.{digits}g}"
    return str(value)


def spearman_line(rho: SpearmanResult, legib: pd.DataFrame) -> str:
    """The report's sentence on Spearman's rho between people's and the model's lambda, or why
    there is none."""
    if np.isnan(rho.rho):
        constant = [side for side, column in (("people's", "human_legibility"), ("the model's", "model_legibility"))
                    if legib[column].nunique() <= 1]  # fmt: skip
        why = (f"{' and '.join(constant)} lambda is the same for every trajectory" if constant and rho.n >= 3
               else f"it needs at least 3 trajectories, and there {'is' if rho.n == 1 else 'are'} {rho.n}")
        return f"Spearman rho (human vs model lambda): undefined, because {why}."
    return (f"Spearman rho (human vs model lambda) = {_number(rho.rho)}, p = {_number(rho.p_value)}, "
            f"bootstrap 95 % CI [{_number(rho.ci[0])}, {_number(rho.ci[1])}], n = {rho.n}")


def markdown_table(frame: pd.DataFrame, *, digits: int = DIGITS) -> str:
    """A Markdown table; floats with ``digits`` significant digits."""
    lines = ["| " + " | ".join(map(str, frame.columns)) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(_number(v, digits) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def model_summary(models: pd.DataFrame) -> pd.DataFrame:
    """The models table of report.md (:func:`analysis.models.compare_models`, MODEL_SUMMARY_COLUMNS):
    the rationality and its profile interval in one cell."""
    interval = [
        f"{_number(r)} [{_number(low)}, {_number(high)}]"
        for r, low, high in zip(models["rationality"], models["rationality_low"], models["rationality_high"],
                                strict=True)
    ]  # fmt: skip
    return models.assign(**{"rationality (95 % CI)": interval})[list(MODEL_SUMMARY_COLUMNS)]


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


def _table(lines: list[str], frame: pd.DataFrame, *, out: Path, name: str, shown: pd.DataFrame | None = None) -> None:
    """``frame`` written whole as ``name``.csv, and ``shown`` (default: all of it) in the report at DIGITS."""
    frame.to_csv(out / f"{name}.csv", index=False)
    what = "every column" if shown is not None and len(shown.columns) < len(frame.columns) else "the table"
    lines += [markdown_table(frame if shown is None else shown), "",
              f"({what} at full precision: [{name}.csv]({name}.csv))", ""]  # fmt: skip


def _figure(
    lines: list[str], draw: Callable[[], Figure], *, out: Path, name: str, caption: str, steps: Progress
) -> None:
    steps.set_postfix_str(name)
    figure = draw()
    save_figure(figure, out / f"{name}.png")
    plt.close(figure)
    steps.update()
    lines += [f"![{caption}]({name}.png)", "", f"(vector: [{name}.svg]({name}.svg))", ""]


def _model_section(
    data: StudyData, out: Path, *, include_excluded: bool, steps: Progress
) -> tuple[list[str], dict[str, Any]]:
    steps.set_postfix_str("fitting the models")
    guesses = judged(data.guesses, include_excluded=include_excluded)
    models = compare_models(data.guesses, include_excluded=include_excluded)
    lines = ["### Human guesses against the model observers", "",
             MODEL_NOTE.format(cap=MAX_RATIONALITY, tol=FLAT_TOLERANCE, pool=MIN_GROUP, boot=BOOTSTRAP), ""]  # fmt: skip
    _table(lines, models, out=out, name=f"{data.slug}-models", shown=model_summary(models))
    lines += [f"- **{row.model}**: {row.note}" for row in models.itertuples(index=False) if row.note]
    lines.append("")
    res = residuals(guesses, models)
    _figure(lines, lambda: residual_figure(res, models), out=out, name=f"{data.slug}-residuals",
            caption="per-prefix residuals", steps=steps)  # fmt: skip
    cal = calibration(data.guesses, include_excluded=include_excluded)
    lines += ["### Calibration", "", "Per bin of each model observer's own P(g*) (softmax of its utilities, "
              "rationality 1, no lapse: Q-OBS-L's then stays near 1/G): the share of people naming g* with its "
              "95 % Clopper-Pearson interval (guesses taken as independent) and the bin's count n (a count "
              "that would overlap another is left out of the figure; all are in the table).", ""]  # fmt: skip
    _figure(lines, lambda: calibration_figure(cal), out=out, name=f"{data.slug}-calibration", caption="calibration",
            steps=steps)  # fmt: skip
    _table(lines, cal, out=out, name=f"{data.slug}-calibration")
    return lines, {"models": models, "residuals": res, "calibration": cal}


def analyze_study(
    data: StudyData, out: Path, *, include_excluded: bool = False, progress: Progress | None = None
) -> tuple[list[str], dict[str, Any]]:
    """The report section of one study and the numbers behind it; each figure drawn is
    reported to ``progress``."""
    steps: Progress = progress if progress is not None else tqdm(disable=True)
    lines = [f"## {data.slug} ({data.kind})", ""]
    numbers: dict[str, Any] = {}
    guesses = judged(data.guesses, include_excluded=include_excluded)
    excluded, excluded_people = excluded_count(data.guesses)
    numbers["excluded"] = excluded
    treatment = "included (--include-excluded)" if include_excluded else "left out"
    people = data.guesses["participant"].nunique()
    lines.append(f"{counted(len(data.guesses), 'answer')} from {counted(people, 'participant')}; "
                 f"{len(guesses)} about the goal analysed (practice and attention checks aside). "
                 f"{counted(excluded, 'answer')} about the goal from {counted(excluded_people, 'participant')} "
                 f"excluded by the attention checks {'is' if excluded == 1 else 'are'} {treatment}.")  # fmt: skip
    lines.append("")
    if len(guesses):
        section, found = _model_section(data, out, include_excluded=include_excluded, steps=steps)
        lines += section
        numbers |= found
    if data.kind == "judgement" and len(guesses):
        section, found = _judgement_section(data, out, steps=steps)
        lines += section
        numbers |= found
    if data.kind in ("learning", "simulation") and len(data.trajectories):
        section, found = _learning_section(data, out, steps=steps)
        lines += section
        numbers |= found
    return lines, numbers


def _judgement_section(data: StudyData, out: Path, *, steps: Progress) -> tuple[list[str], dict[str, Any]]:
    """Each trajectory's legibility as people read it, against the model's, and the stops."""
    lines: list[str] = []
    numbers: dict[str, Any] = {}
    legib = trajectory_legibility(data)
    numbers["trajectory_legibility"] = legib
    if len(legib):
        rho = spearman(legib["human_legibility"].to_numpy(), legib["model_legibility"].to_numpy())
        numbers["spearman"] = rho
        lines += ["### Human legibility of each trajectory", ""]
        _table(lines, legib, out=out, name=f"{data.slug}-trajectory-legibility")
        lines += [spearman_line(rho, legib), "",
                  "Per trajectory: the share of people naming g* at each prefix asked, with its 95 % Wilson "
                  "interval, and each model observer's own P(g*) (rationality 1, no lapse).", ""]  # fmt: skip
        curves = human_curves(data)
        _figure(lines, lambda: curves_figure(curves), out=out, name=f"{data.slug}-human-vs-model",
                caption="human vs model", steps=steps)  # fmt: skip
    stops = stop_summary(data)
    if len(stops):
        numbers["stop"] = stops
        lines += ["### Stop when you know", ""]
        _table(lines, stops, out=out, name=f"{data.slug}-stop")
    return lines, numbers


def _learning_section(data: StudyData, out: Path, *, steps: Progress) -> tuple[list[str], dict[str, Any]]:
    """The conditions' final trajectories against the baseline, and their learning curves (a
    grid's or a plane's lattice's: the lattice's trajectories are points, and its standing
    against its own frontier is `legibility frontier`'s, not the grid's by steps)."""
    grid = data.env.n_actions == N_ACTIONS
    outcomes = learning_outcomes(data.trajectories, env=data.env if grid else None)
    lines = ["### Learning outcomes", "", "Final greedy trajectories; legibility over the runs that reach "
             f"the target; two-sided Mann-Whitney U against {outcomes['baseline'].iloc[0]}, Holm-adjusted "
             "(the figure's marks are from `p_holm`).", ""]  # fmt: skip
    _table(lines, outcomes, out=out, name=f"{data.slug}-outcomes", shown=outcomes[list(OUTCOME_SUMMARY_COLUMNS)])
    bars = outcomes.rename(
        columns={"condition": "algorithm", "p_value": "p_value_vs_q_l", "p_holm": "p_holm_vs_q_l",
                 "runs": "sessions"}
    ).assign(env=data.slug)  # fmt: skip
    baseline = str(outcomes["baseline"].iloc[0])
    _figure(lines, lambda: legibility_bar_figure(bars, baseline=baseline), out=out, name=f"{data.slug}-legibility",
            caption="legibility", steps=steps)  # fmt: skip
    if len(data.episodes):
        _figure(lines, lambda: learning_curves_figure(data), out=out, name=f"{data.slug}-learning-curves",
                caption="learning curves", steps=steps)  # fmt: skip
    return lines, {"outcomes": outcomes}


def plane_section(
    slug: str, config: dict[str, Any], judgements: pd.DataFrame, *, out: Path, participants: pd.DataFrame | None = None
) -> tuple[list[str], dict[str, Any]]:
    """A plane judgement study's section (analysis.plane): people's accuracy against the fraction
    shown beside the model's P(target), the first correct choices and the fitted rationality (each
    answer over the goals its participant saw: ``participants``' shown_goals), and per set shown."""
    answers = plane_answers(judgements, participants)
    lines = [f"## {slug} (judgement on a plane)", "",
             f"{counted(len(answers), 'answer')} from {counted(answers['participant'].nunique(), 'participant')}.", ""]  # fmt: skip
    if not len(answers):
        return lines, {}
    study = PlaneStudy.from_config(config)
    tables = plane_tables(answers, study)
    files = plane_report(answers, study, out=out / f"{slug}-plane", tables=tables)
    fit = tables["plane_rationality"]
    lines += ["### The observer's rationality fitted to people's answers", "",
              "Maximum likelihood, 95 % profile-likelihood interval; log-likelihood against a uniform guesser "
              "(analysis.plane.fitted_rationality).", "", markdown_table(fit), "",
              "### Accuracy against the fraction of the path shown", "",
              markdown_table(tables["plane_accuracy"]), "",
              f"![people against the model]({files['plane_figure'].relative_to(out)})", ""]  # fmt: skip
    if "plane_shown_goals" in tables:
        lines += ["### Per set of goals shown", "", "Each participant saw one set (shown_goals); the model and "
                  "the fit read each answer over the goals its participant saw.", "",
                  markdown_table(tables["plane_shown_goals"]), ""]  # fmt: skip
    return lines, {"rationality": fit, "files": files}


def plane_learning_section(slug: str, stored: StoredStudy, *, out: Path) -> tuple[list[str], dict[str, Any]]:
    """A plane learning study's section: its lattice, per condition the runs with a final greedy
    rollout (``done``), those reaching the target and their mean lambda (the plane's, of the
    polyline through the lattice cells' centres), then the grid's learning outcomes (the
    Mann-Whitney tests) and learning curves per condition (``_learning_section``, the same
    function). People's guesses against the model observers are a grid's so far."""
    lattice = stored.config.env().describe()  # a plane's: a Lattice
    runs = stored.tables["runs"]
    # a finished run, or a learned one (it holds the result of its latest model version)
    done = runs[runs["final_reached"].notna()]
    outcomes = pd.DataFrame([
        {"condition": condition, "runs": int((runs["condition"] == condition).sum()), "done": len(group),
         "reaching": int(group["final_reached"].astype(bool).sum()),
         "mean_legibility": group["final_legibility"].mean()}
        for condition, group in done.groupby("condition", sort=False)
    ], columns=["condition", "runs", "done", "reaching", "mean_legibility"])  # fmt: skip
    lines = [f"## {slug} (learning on a plane)", "",
             f"The learners move on the plane's lattice of resolution {lattice['resolution']:g} "
             f"({lattice['rows']} x {lattice['cols']} cells); every observer reads them by the plane's model.", "",
             "Final greedy rollouts of the runs that have one (mean lambda over those reaching the target):", "",
             markdown_table(outcomes), ""]  # fmt: skip
    numbers: dict[str, Any] = {"lattice": lattice, "runs": outcomes}
    data = study_data(stored, guesses=False)
    if len(data.trajectories):
        section, found = _learning_section(data, out, steps=tqdm(disable=True))
        lines += section
        numbers |= found
    return lines, numbers


def analyze(
    url: str,
    out: str | Path,
    slugs: list[str] | None = None,
    *,
    include_excluded: bool = False,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:
    """Write ``report.md``, its tables as CSV and the figures for the given studies (default:
    all) into ``out``; ``progress``: bars on stderr over the studies and each study's figures."""
    known = study_slugs(url)  # refuses a missing database before anything is written
    chosen = slugs or known
    return write_report((read_study(url, slug) for slug in chosen), out, count=len(chosen),
                        include_excluded=include_excluded, progress=progress)  # fmt: skip


def analyze_exports(
    exports: list[Path], out: str | Path, *, include_excluded: bool = False, progress: bool = False
) -> dict[str, dict[str, Any]]:
    """``analyze`` of studies read from their exports (``analysis.data.read_export``): the same
    report as from the database that exported them. Every export is read before anything is written."""
    stored = [read_export(path) for path in exports]
    return write_report(stored, out, count=len(stored), include_excluded=include_excluded, progress=progress)


def write_report(
    studies: Iterable[StoredStudy], out: str | Path, *, count: int, include_excluded: bool = False,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The report of ``studies`` (``count`` of them, for the progress bar) into ``out``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Legibility study report", ""]
    numbers = {}
    bar = tqdm(studies, total=count, desc="studies", unit=" study", file=sys.stderr, disable=not progress)
    for stored in bar:
        slug = stored.slug
        if stored.on_a_plane and stored.kind == "learning":
            section, numbers[slug] = plane_learning_section(slug, stored, out=folder)
            lines += section
            continue
        if stored.on_a_plane:
            section, numbers[slug] = plane_section(slug, stored.raw_config, stored.tables["judgements"], out=folder,
                                                   participants=stored.tables["participants"])  # fmt: skip
            lines += section
            continue
        with tqdm(desc=slug, unit=" figure", file=sys.stderr, disable=not progress, leave=False) as figures:
            figures.set_postfix_str("loading")
            section, numbers[slug] = analyze_study(
                study_data(stored), folder, include_excluded=include_excluded, progress=figures
            )
        lines += section
    bar.close()
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    return numbers


def _place_counts(ax: Axes, labels: list[tuple[float, float, str, str]]) -> list[Text]:
    """Count labels (x, y, text, colour) beside their points, each at the first of LABEL_OFFSETS
    where it overlaps no placed label, no point and no drawn line and lies inside the axes; a
    label with no such place is left out. Draws the figure once to know where things are."""
    fig = ax.figure
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    inside = ax.get_window_extent(renderer)
    lines = [line.get_transform().transform_path(line.get_path()) for line in ax.get_lines()
             if line.get_visible() and np.size(line.get_xydata()) > 2]  # fmt: skip
    half = 3.5 * fig.dpi / 72  # a marker's half width in pixels
    taken = [Bbox.from_extents(px - half, py - half, px + half, py + half)
             for px, py in ax.transData.transform([(x, y) for x, y, _, _ in labels])]  # fmt: skip
    placed: list[Text] = []
    for x, y, label, colour in labels:
        for dx, dy in LABEL_OFFSETS:
            ha = "left" if dx > 0 else "right" if dx < 0 else "center"
            text = ax.annotate(label, (x, y), textcoords="offset points", xytext=(dx, dy), fontsize=6.5,
                               color=colour, ha=ha)  # fmt: skip
            box = text.get_window_extent(renderer)
            fits = inside.x0 <= box.x0 and box.x1 <= inside.x1 and inside.y0 <= box.y0 and box.y1 <= inside.y1
            if fits and not any(box.overlaps(other) for other in taken) and not any(
                    path.intersects_bbox(box, filled=False) for path in lines):
                taken.append(box)
                placed.append(text)
                break
            text.remove()
    return placed


def residual_figure(res: pd.DataFrame, models: pd.DataFrame) -> Figure:
    """Per model: each prefix's (or pool's) Pearson residual of the target count against
    the fitted P(g*); within +-2 is what a fitting model shows about 95 % of the time. A
    point's area is proportional to its number of guesses (the key gives the scale; circles
    everywhere, as other markers of the same size have other areas)."""
    names = list(models["model"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.6), squeeze=False, sharey=True,
                             layout="constrained")  # fmt: skip
    most = float(res["n"].max()) if len(res) else 1.0
    for ax, row in zip(axes[0], models.itertuples(index=False), strict=True):
        part = res[res["model"] == row.model]
        ax.axhspan(-2, 2, color="#eeeeee", zorder=0)
        ax.axhline(0, color="#888888", linewidth=0.8)
        ax.scatter(part["predicted_share"], part["residual"], s=LARGEST_AREA * part["n"].to_numpy(dtype=float) / most,
                   color=condition_colour(row.model), alpha=0.6,
                   edgecolor="white", linewidth=0.4, label=row.model)  # fmt: skip
        ax.set_xlim(-0.02, 1.02)
        ax.set_xlabel("fitted P(g*) of the prefix", fontsize=8)
        title = f"{row.model}: G² = {row.deviance:.1f}, df = {row.gof_df},\n"
        title += f"p = {row.gof_p:.2g} (χ²), {row.gof_p_bootstrap:.2g} (bootstrap)"
        ax.set_title(title, fontsize=8)
    axes[0, 0].set_ylabel("Pearson residual of the g* count")
    keys = [Line2D([], [], marker="o", linestyle="", color="#777777", alpha=0.6, label=f"{n:g} guesses",
                   markersize=float(np.sqrt(LARGEST_AREA * n / most))) for n in _size_keys(res["n"])]  # fmt: skip
    fig.legend(handles=keys, loc="outside lower center", ncol=max(len(keys), 1), fontsize=7, frameon=False,
               title="One point per prefix (or pool of sparse prefixes), area by its number of guesses; "
               "grey band: ±2", title_fontsize=7)  # fmt: skip
    return fig


def _size_keys(n: pd.Series) -> list[float]:
    """The guesses the residual plot's size key shows: the fewest, the most, and a round
    number between them."""
    if not len(n):
        return []
    low, high = float(n.min()), float(n.max())
    middle = float(f"{(low + high) / 2:.1g}")
    return sorted({low, high} | ({middle} if low < middle < high else set()))


def calibration_figure(cal: pd.DataFrame) -> Figure:
    """Per model: its P(g*) bins against the share of people naming g* with the bin's
    interval, and the bin's count beside the point where it fits."""
    fig, ax = plt.subplots(figsize=(4.8, 5.2), layout="constrained")
    ax.plot([0, 1], [0, 1], color="#999999", linestyle="--", linewidth=1, label="perfect calibration")
    labels = []
    for model, part in cal.groupby("model", sort=False):
        colour = condition_colour(str(model))
        y = part["human_share"].to_numpy()
        err = np.vstack([y - part["human_low"].to_numpy(), part["human_high"].to_numpy() - y])
        ax.errorbar(part["mean_model_p"], y, yerr=err, marker=MARKERS.get(str(model), "o"), markersize=4,
                    capsize=2, color=colour, linewidth=1.2, label=f"{model} (95 % CI)")  # fmt: skip
        labels += [(float(x), float(yy), str(n), colour) for x, yy, n in zip(part["mean_model_p"], y, part["n"], strict=True)]
    ax.set_xlabel("model P(g* | prefix), bin mean")
    ax.set_ylabel("share of people choosing g*")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.03, 1.03)
    fig.legend(loc="outside lower center", ncol=2, fontsize=7, frameon=False,
               title="numbers beside the points: guesses per bin", title_fontsize=7)  # fmt: skip
    _place_counts(ax, labels)
    return fig


def curves_figure(curves: pd.DataFrame) -> Figure:
    """Per trajectory: the share of people naming g* at each prefix length asked, with
    its interval (``human_low``, ``human_high``), and each model's P(g*) (the
    ``p_target_<model>`` columns of :func:`analysis.judgement.human_curves`), each model
    moved sideways by DODGE steps from the next so that equal values stay visible."""
    models = [c.removeprefix("p_target_") for c in curves.columns if c.startswith("p_target_")]
    labels = list(dict.fromkeys(curves["label"]))
    cols = min(4, len(labels))
    rows = int(np.ceil(len(labels) / cols))
    key_rows = 1 if cols >= 3 else int(np.ceil((len(models) + 1) / 2))
    height = 2.4 * rows + 0.5 + 0.2 * key_rows
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.0 * cols, 6.0), height), squeeze=False)
    human = condition_colour(ObserverName.HUMAN)
    for ax, label in zip(axes.flat, labels, strict=False):
        part = curves[curves["label"] == label].sort_values("prefix_length")
        x, y = part["prefix_length"].to_numpy(), part["human_p_target"].to_numpy()
        err = np.vstack([y - part["human_low"].to_numpy(), part["human_high"].to_numpy() - y])
        ax.errorbar(x, y, yerr=err, marker=MARKERS[ObserverName.HUMAN], markersize=4, capsize=2, color=human,
                    linewidth=1.4, label="people: share naming g* (95 % Wilson CI)", zorder=3)  # fmt: skip
        for k, model in enumerate(models):
            ax.plot(x + DODGE * (k - (len(models) - 1) / 2), part[f"p_target_{model}"], marker=MARKERS.get(model, "s"),
                    markersize=3.5, linestyle="--", linewidth=1.1, color=condition_colour(model),
                    label=f"{model}: P(g*)")  # fmt: skip
        ax.set_ylim(-0.03, 1.03)
        ax.set_xticks(x)  # the prefixes asked: the models' sideways offsets are not data
        ax.set_xlim(x.min() - 0.6, x.max() + 0.6)
        ax.set_title(str(label)[:40], fontsize=8)
        ax.set_xlabel("prefix steps", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("P(g* | prefix)", fontsize=8)
    for ax in list(axes.flat)[len(labels) :]:
        ax.axis("off")
    handles, names = axes[0, 0].get_legend_handles_labels()  # people's errorbar comes last: put it first
    handles, names = handles[-1:] + handles[:-1], names[-1:] + names[:-1]
    fig.legend(handles, names, loc="lower center", ncol=len(names) if cols >= 3 else 2, fontsize=8, frameon=False)
    # fixed margins: tight or constrained layout costs seconds per panel on large studies
    fig.subplots_adjust(left=0.08 * 4 / max(cols, 2), right=0.98, top=1 - 0.35 / height,
                        bottom=(0.6 + 0.2 * key_rows) / height, hspace=0.55, wspace=0.3)  # fmt: skip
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
