"""Plane judgement studies: people's answers against the plane observer (docs/plane.md).

The answers are a tidy DataFrame, one row per answer, with ANSWER_COLUMNS: who answered
(``participant``), which trajectory (``trajectory``, its label), how much of it was shown
(``fraction_shown``, of its duration, 0 to 1), the goal named (``guess``) and the right one
(``target``, goal indices of the workspace), the confidence (1-7, empty when not asked) and the
response time; and, in a study with ``shown_goals``, the goals the participant saw (``shown_goals``,
from the export's participants table: :func:`plane_answers`). Each answer is read by the observer
who knows the goals its participant saw (P renormalised over them). From them, with fixed columns each:

- :func:`accuracy_by_fraction`: per trajectory and fraction-shown bin, the share right with its
  Wilson interval and the mean confidence, beside the model's P(target) at the same points;
- :func:`model_curve`: the model's P(target) along each trajectory (for the figure);
- :func:`first_correct`: per participant and trajectory, when they first named the target;
- :func:`fitted_rationality`: the observer rationality fitted to the answers
  (``legibility.plane_fit``), with its interval and the likelihood against a uniform guesser;
- :func:`by_shown_goals`: per set of goals shown, the share right and the fitted rationality;
- :func:`plane_figure`, and :func:`plane_report`, which writes all of them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from scipy import stats

from analysis.figures import GOAL_COLOUR, PATH_STYLES, WALL_COLOUR, save_figure
from legibility.colours import condition_colour
from legibility.inference import softmax
from legibility.observers import ObserverName
from legibility.plane import Plane, PlanePath
from legibility.plane_fit import Answers, RationalityFit, fit_rationality

#: The columns of people's answers (the plane judgement export).
ANSWER_COLUMNS = (
    "participant",
    "trajectory",
    "fraction_shown",
    "guess",
    "target",
    "confidence",
    "response_time_ms",
)
#: Columns of :func:`accuracy_by_fraction`.
ACCURACY_COLUMNS = (
    "trajectory", "bin_low", "bin_high", "n", "mean_fraction", "accuracy", "accuracy_low", "accuracy_high",
    "n_confidence", "mean_confidence", "confidence_sem", "model_p_target",
)  # fmt: skip
#: Columns of :func:`model_curve`.
CURVE_COLUMNS = ("trajectory", "rationality", "fraction", "p_target")
#: Columns of :func:`first_correct`.
FIRST_CORRECT_COLUMNS = (
    "participant", "trajectory", "answers", "first_correct_fraction", "first_correct_time",
    "first_correct_response_time_ms", "correct_after", "model_first_fraction",
)  # fmt: skip
#: Columns of :func:`fitted_rationality`.
FIT_COLUMNS = (
    "scope", "n", "rationality", "rationality_low", "rationality_high", "at_cap", "log_likelihood",
    "uniform_log_likelihood", "lr_statistic", "p_value", "configured_rationality", "log_likelihood_configured",
)  # fmt: skip
#: Columns of :func:`by_shown_goals`.
SHOWN_COLUMNS = (
    "shown_goals", "participants", "n", "accuracy", "accuracy_low", "accuracy_high", "model_p_target",
    "rationality", "rationality_low", "rationality_high", "log_likelihood", "uniform_log_likelihood",
)  # fmt: skip
#: Columns of :func:`model_predictions`.
PREDICTION_COLUMNS = (
    "trajectory", "length", "legibility", "p_target_25", "p_target_50", "p_target_75", "time_p90", "fraction_p90",
    "model_first_fraction",
)  # fmt: skip
#: The model's P(target) a prediction names "sure" (:func:`model_predictions`' time_p90).
SURE = 0.9
#: Fraction-shown bins of equal width over [0, 1] (the last one closed).
BINS = 10
#: The level of the Wilson interval on the share right and of the fitted rationality's interval.
LEVEL = 0.95
#: Points of the model's curve along each trajectory (fractions 0, 1/(n-1), ..., 1): also the
#: resolution of the model's first-correct fraction.
CURVE_POINTS = 1001


@dataclass(frozen=True)
class PlaneStudy:
    """A plane judgement study's workspace and its trajectories, by label."""

    plane: Plane
    paths: Mapping[str, PlanePath]

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> PlaneStudy:
        """From a study config: ``environment`` a plane object, ``trajectories`` a list of
        ``{"label", "path": [[x, y], ...]}`` (an unlabelled one is named by its index)."""
        plane = Plane.from_dict(config.get("environment"))
        paths: dict[str, PlanePath] = {}
        for i, item in enumerate(config.get("trajectories", [])):
            try:
                paths[str(item.get("label") or i)] = plane.read_path(item.get("path"))
            except ValueError as exc:
                raise ValueError(f"trajectories[{i}].path: {exc}") from None
        return cls(plane=plane, paths=paths)

    def label(self, trajectory: Any) -> str:
        """The label of a trajectory named by its label or by its index in the config (the
        export's ``trajectory`` column); an unknown one is returned as it is, to be refused."""
        text = str(trajectory)
        if text in self.paths:
            return text
        labels = list(self.paths)
        index = int(text) if text.isdigit() else -1
        return labels[index] if 0 <= index < len(labels) else text


def plane_answers(judgements: pd.DataFrame, participants: pd.DataFrame | None = None) -> pd.DataFrame:
    """The answers to analyse from an export's ``judgements`` table: pilots' left out and the
    answers that did not count (a ``pilot`` or ``counted`` column is used where there is one);
    with the export's ``participants`` table, each answer's ``shown_goals`` (a tuple of goals)."""
    keep = pd.Series(True, index=judgements.index)
    if "pilot" in judgements.columns:
        keep &= ~judgements["pilot"].astype(bool)
    if "counted" in judgements.columns:
        keep &= judgements["counted"].astype(bool)
    missing = [c for c in ANSWER_COLUMNS if c not in judgements.columns]
    if missing:
        raise ValueError(f"judgements: missing column {missing[0]!r} (expected {', '.join(ANSWER_COLUMNS)})")
    answers = judgements.loc[keep, list(ANSWER_COLUMNS)].reset_index(drop=True)
    if participants is not None and "shown_goals" in participants.columns:
        seen = dict(zip(participants["participant"], participants["shown_goals"].map(_goal_set), strict=True))
        unknown = sorted(set(answers["participant"]) - set(seen))
        if unknown:
            raise ValueError(f"participants: no row for participant {unknown[0]!r}, who answered")
        answers["shown_goals"] = [seen[p] for p in answers["participant"]]
    return answers


def _goal_set(value: Any) -> tuple[int, ...]:
    """A set of goals shown, as the export's JSON text ("[0, 2]") or a sequence, sorted."""
    goals = json.loads(value) if isinstance(value, str) else value
    return tuple(sorted(int(g) for g in goals))


def _shown_mask(frame: pd.DataFrame, *, n_goals: int) -> np.ndarray:
    """Per answer, the goals its participant saw (every goal without a ``shown_goals`` column), as
    a boolean (n, G) mask, or a ValueError naming the column: each set holds the guess and target."""
    mask = np.ones((len(frame), n_goals), dtype=bool)
    if "shown_goals" not in frame.columns:
        return mask
    mask[:] = False
    for i, goals in enumerate(frame["shown_goals"]):
        if not goals or not all(0 <= g < n_goals for g in goals):
            raise ValueError(f"shown_goals: expected goal indices 0..{n_goals - 1}, got {list(goals)}")
        mask[i, list(goals)] = True
    row = np.arange(len(frame))
    for column in ("guess", "target"):
        unseen = np.flatnonzero(~mask[row, frame[column].to_numpy()])
        if len(unseen):
            raise ValueError(f"shown_goals: answer {int(unseen[0])}'s {column} was not among the goals shown")
    return mask


def _checked(answers: pd.DataFrame, study: PlaneStudy) -> pd.DataFrame:
    """The answers with the point each was given at (x, y) and the model's P(target) there, or
    a ValueError naming the column and the problem."""
    missing = [c for c in ANSWER_COLUMNS if c not in answers.columns]
    if missing:
        raise ValueError(f"answers: missing column {missing[0]!r} (expected {', '.join(ANSWER_COLUMNS)})")
    frame = answers.reset_index(drop=True).copy()
    frame["trajectory"] = [study.label(t) for t in frame["trajectory"]]
    unknown = sorted(set(frame["trajectory"]) - set(study.paths))
    if unknown:
        raise ValueError(
            f"trajectory: {unknown[0]!r} is not a trajectory of the study ({', '.join(study.paths)})"
        )
    fraction = pd.to_numeric(frame["fraction_shown"], errors="coerce").to_numpy(dtype=float)
    if not np.all((fraction >= 0) & (fraction <= 1)):
        raise ValueError("fraction_shown: expected numbers from 0 to 1")
    for column in ("guess", "target"):
        values = pd.to_numeric(frame[column], errors="coerce").to_numpy(dtype=float)
        if not np.all(np.isin(values, np.arange(study.plane.n_goals))):
            raise ValueError(f"{column}: expected goal indices 0..{study.plane.n_goals - 1}")
        frame[column] = values.astype(np.int64)
    frame["fraction_shown"] = fraction
    points = np.zeros((len(frame), 2))
    for label, rows in frame.groupby("trajectory").groups.items():
        points[rows] = study.paths[str(label)].points_at(fraction[rows])
    frame["x"], frame["y"] = points[:, 0], points[:, 1]
    if "shown_goals" in frame.columns:
        frame["shown_goals"] = frame["shown_goals"].map(_goal_set)
    shown = _shown_mask(frame, n_goals=study.plane.n_goals)
    # P(target) of the observer who knows the goals the participant saw
    read = Answers.at_points(study.plane, points, guesses=frame["target"].to_numpy(), shown=shown)
    frame["model_p_target"] = np.exp(read.log_likelihoods(study.plane.rationality))
    frame["correct"] = frame["guess"] == frame["target"]
    return frame


def _wilson(k: int, n: int) -> tuple[float, float]:
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=LEVEL, method="wilson")
    return float(ci.low), float(ci.high)


def accuracy_by_fraction(answers: pd.DataFrame, study: PlaneStudy, *, bins: int = BINS) -> pd.DataFrame:
    """Per trajectory and fraction-shown bin (``bins`` of equal width; empty ones left out): the
    share naming the target with its Wilson interval, the mean confidence (of the answers that
    have one) with its standard error, and the model's mean P(target) at the same points."""
    frame = _checked(answers, study)
    frame["bin"] = np.minimum((frame["fraction_shown"] * bins).astype(int), bins - 1)
    rows = []
    for (label, b), part in frame.groupby(["trajectory", "bin"], sort=True):
        k, n = int(part["correct"].sum()), len(part)
        confidence = pd.to_numeric(part["confidence"], errors="coerce").dropna()
        sem = float(confidence.std(ddof=1) / np.sqrt(len(confidence))) if len(confidence) > 1 else np.nan
        rows.append(
            (label, b / bins, (b + 1) / bins, n, float(part["fraction_shown"].mean()), k / n, *_wilson(k, n),
             len(confidence), float(confidence.mean()) if len(confidence) else np.nan, sem,
             float(part["model_p_target"].mean()))
        )  # fmt: skip
    return pd.DataFrame(rows, columns=list(ACCURACY_COLUMNS))


def model_curve(
    study: PlaneStudy, *, rationalities: tuple[float, ...] | None = None, points: int = CURVE_POINTS
) -> pd.DataFrame:
    """The model's P(target | S -> xi(f T)) at ``points`` fractions f of each trajectory, at each
    rationality (default: the workspace's own)."""
    plane = study.plane
    frames = []
    for a in rationalities or (plane.rationality,):
        for label, path in study.paths.items():
            f = np.linspace(0.0, 1.0, points)
            logits = plane.goal_logits(plane.goal_values(path.points_at(f)), rationality=a)
            p_target = softmax(logits)[:, plane.target]
            frames.append(
                pd.DataFrame(
                    {"trajectory": label, "rationality": float(a), "fraction": f, "p_target": p_target}
                )
            )
    return pd.concat(frames, ignore_index=True)[list(CURVE_COLUMNS)]


def model_first_fractions(study: PlaneStudy, *, points: int = CURVE_POINTS) -> dict[str, float]:
    """Per trajectory, the first fraction (on ``points`` equally spaced) at which the model's most
    probable goal is the target alone: its counterpart of a person's first correct answer."""
    plane, first = study.plane, {}
    for label, path in study.paths.items():
        p = plane.probabilities_at(path.points_at(np.linspace(0.0, 1.0, points)))
        others = np.delete(p, plane.target, axis=1)
        ahead = p[:, plane.target] > (others.max(axis=1) if others.size else -1.0)
        first[label] = float(np.argmax(ahead) / (points - 1)) if ahead.any() else np.nan
    return first


def _first_sure(plane: Plane, path: PlanePath) -> float:
    """The first fraction at which P(target) reaches SURE: the first of CURVE_POINTS samples that
    does, then bisected to 1e-9 against the one before (NaN if none does)."""
    f = np.linspace(0.0, 1.0, CURVE_POINTS)
    sure = plane.probabilities_at(path.points_at(f))[:, plane.target] >= SURE
    if not sure.any():
        return math.nan
    i = int(np.argmax(sure))
    if i == 0:
        return 0.0
    lo, hi = float(f[i - 1]), float(f[i])
    while hi - lo > 1e-9:
        mid = (lo + hi) / 2.0
        if plane.probabilities_at(path.points_at(np.array([mid])))[0, plane.target] >= SURE:
            hi = mid
        else:
            lo = mid
    return hi


def model_predictions(study: PlaneStudy) -> pd.DataFrame:
    """What the model says of each trajectory: its length and lambda, P(target) after a quarter,
    half and three quarters of it, the time (and fraction) at which P(target) first reaches SURE
    (:func:`_first_sure`), and :func:`model_first_fractions`."""
    plane, first, rows = study.plane, model_first_fractions(study), []
    for label, path in study.paths.items():
        quarters = plane.probabilities_at(path.points_at(np.array([0.25, 0.5, 0.75])))[:, plane.target]
        fraction = _first_sure(plane, path)
        duration = float(path.durations.sum())
        rows.append((label, path.length, plane.legibility(path), *map(float, quarters), fraction * duration,
                     fraction, first[label]))  # fmt: skip
    return pd.DataFrame(rows, columns=list(PREDICTION_COLUMNS))


def first_correct(answers: pd.DataFrame, study: PlaneStudy) -> pd.DataFrame:
    """Per participant and trajectory: the smallest fraction shown at which they named the target,
    the time of the trajectory it stands for (fraction x duration: its length at constant speed),
    that answer's response time, whether every answer after it was right too, and the model's first
    fraction (:func:`model_first_fractions`). NaN where they never named it."""
    frame = _checked(answers, study)
    model = model_first_fractions(study)
    rows = []
    for (participant, label), part in frame.groupby(["participant", "trajectory"], sort=True):
        part = part.sort_values("fraction_shown", kind="stable")
        correct = part["correct"].to_numpy()
        duration = float(study.paths[str(label)].durations.sum())
        if correct.any():
            i = int(np.argmax(correct))
            fraction = float(part["fraction_shown"].iloc[i])
            response = float(pd.to_numeric(part["response_time_ms"], errors="coerce").iloc[i])
            rows.append((participant, label, len(part), fraction, fraction * duration, response,
                         bool(correct[i:].all()), model[str(label)]))  # fmt: skip
        else:
            rows.append((participant, label, len(part), np.nan, np.nan, np.nan, False, model[str(label)]))
    return pd.DataFrame(rows, columns=list(FIRST_CORRECT_COLUMNS))


def _fit(part: pd.DataFrame, *, plane: Plane, level: float) -> tuple[Answers, RationalityFit]:
    """The rationality fitted to ``part`` (rows of :func:`_checked`), each answer over its goals shown."""
    shown = _shown_mask(part, n_goals=plane.n_goals) if "shown_goals" in part.columns else None
    answers = Answers.at_points(
        plane, part[["x", "y"]].to_numpy(), guesses=part["guess"].to_numpy(), shown=shown
    )
    return answers, fit_rationality(answers, level=level)


def _fit_row(scope: str, part: pd.DataFrame, *, plane: Plane, level: float) -> tuple[Any, ...]:
    answers, fit = _fit(part, plane=plane, level=level)
    return (scope, fit.n, fit.rationality, fit.low, fit.high, fit.at_cap, fit.log_likelihood,
            fit.uniform_log_likelihood, fit.lr_statistic, fit.p_value, plane.rationality,
            answers.log_likelihood(plane.rationality))  # fmt: skip


def fitted_rationality(answers: pd.DataFrame, study: PlaneStudy, *, level: float = LEVEL) -> pd.DataFrame:
    """The maximum-likelihood observer rationality with its profile interval at ``level`` (95 %
    by default), over all answers (scope ``all``) and per trajectory, each with its
    log-likelihood against a uniform guesser and at the workspace's own rationality."""
    frame = _checked(answers, study)
    if frame.empty:
        raise ValueError("answers: no answers to fit a rationality to")
    rows = [_fit_row("all", frame, plane=study.plane, level=level)]
    rows += [
        _fit_row(str(label), part, plane=study.plane, level=level)
        for label, part in frame.groupby("trajectory", sort=True)
    ]
    return pd.DataFrame(rows, columns=list(FIT_COLUMNS))


def by_shown_goals(answers: pd.DataFrame, study: PlaneStudy, *, level: float = LEVEL) -> pd.DataFrame:
    """Per set of goals shown (a study's ``shown_goals``; one set, every goal, without the column):
    the participants and answers, the share naming the target (Wilson interval), the model's mean
    P(target) over the goals shown, and the rationality fitted to that set's answers alone."""
    frame = _checked(answers, study)
    if "shown_goals" not in frame.columns:
        frame["shown_goals"] = [tuple(range(study.plane.n_goals))] * len(frame)
    rows = []
    for goals, part in frame.groupby("shown_goals", sort=True):
        read, fit = _fit(part.reset_index(drop=True), plane=study.plane, level=level)
        k, n = int(part["correct"].sum()), len(part)
        rows.append((json.dumps(list(goals)), part["participant"].nunique(), n, k / n, *_wilson(k, n),
                     float(part["model_p_target"].mean()), fit.rationality, fit.low, fit.high,
                     fit.log_likelihood, read.uniform_log_likelihood()))  # fmt: skip
    return pd.DataFrame(rows, columns=list(SHOWN_COLUMNS))


def draw_plane(ax: Any, study: PlaneStudy) -> None:
    """The workspace: obstacles in grey, the start 'S', the target (star), the other goals
    (hollow squares), and the trajectories told apart by line style."""
    plane = study.plane
    for corners in plane.obstacles:
        ax.add_patch(Polygon(corners, closed=True, color=WALL_COLOUR))
    for label, style in zip(
        study.paths, PATH_STYLES * (len(study.paths) // len(PATH_STYLES) + 1), strict=False
    ):
        points = study.paths[label].array
        ax.plot(
            points[:, 0],
            points[:, 1],
            linestyle=style,
            linewidth=1.4,
            color=GOAL_COLOUR,
            label=str(label)[:30],
        )
    for i, (x, y) in enumerate(plane.goals):
        if i == plane.target:
            ax.plot([x], [y], marker="*", markersize=13, color=GOAL_COLOUR, linestyle="", zorder=3)
        else:
            ax.plot([x], [y], marker="s", markersize=8, markerfacecolor="white", markeredgecolor=GOAL_COLOUR,
                    markeredgewidth=1.5, linestyle="", zorder=3)  # fmt: skip
    ax.text(*plane.start, "S", ha="center", va="center", fontsize=10, weight="bold", zorder=4)
    ax.set_xlim(0, plane.width)
    ax.set_ylim(0, plane.height)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, -0.12), frameon=False)


def plane_figure(accuracy: pd.DataFrame, curve: pd.DataFrame, *, study: PlaneStudy) -> Figure:
    """The workspace with its trajectories, then per trajectory: people's share naming the target
    by fraction shown (95 % Wilson interval) beside the model's P(target) at each rationality of
    ``curve`` (:func:`model_curve`), and under it people's mean confidence (+- SEM)."""
    labels = list(study.paths)
    fig, axes = plt.subplots(2, len(labels) + 1, figsize=(2.9 * (len(labels) + 1), 5.4), squeeze=False)
    draw_plane(axes[0, 0], study)
    axes[1, 0].axis("off")
    human, model = condition_colour(ObserverName.HUMAN), condition_colour(ObserverName.Q_OBS_P)
    rationalities = list(dict.fromkeys(curve["rationality"]))
    for column, label in enumerate(labels, start=1):
        top, bottom = axes[0, column], axes[1, column]
        for a, style in zip(rationalities, ("-", "--", ":", "-."), strict=False):
            part = curve[(curve["trajectory"] == label) & (curve["rationality"] == a)]
            whose = "the workspace's" if a == study.plane.rationality else "fitted"
            top.plot(part["fraction"], part["p_target"], linestyle=style, color=model, linewidth=1.2,
                     label=f"model P(target), a = {a:.3g} ({whose})")  # fmt: skip
        rows = accuracy[accuracy["trajectory"] == label]
        x, y = rows["mean_fraction"].to_numpy(), rows["accuracy"].to_numpy()
        err = np.vstack([y - rows["accuracy_low"].to_numpy(), rows["accuracy_high"].to_numpy() - y])
        top.errorbar(x, y, yerr=err, marker="o", markersize=4, capsize=2, color=human, linewidth=1.2,
                     label="people: share right (95 % Wilson)", zorder=3)  # fmt: skip
        bottom.errorbar(x, rows["mean_confidence"], yerr=rows["confidence_sem"].fillna(0.0), marker="o",
                        markerfacecolor="white", markersize=4, capsize=2, color=human, linewidth=1.2)  # fmt: skip
        top.set_title(str(label)[:36], fontsize=8)
        top.set_ylim(-0.03, 1.03)
        bottom.set_ylim(0.8, 7.2)
        for ax in (top, bottom):
            ax.set_xlim(-0.02, 1.02)
            ax.tick_params(labelsize=7)
        bottom.set_xlabel("fraction of the trajectory shown", fontsize=8)
    axes[0, 1].set_ylabel("P(target)  /  share right", fontsize=8)
    axes[1, 1].set_ylabel("mean confidence (1-7, +- SEM)", fontsize=8)
    handles, names = axes[0, 1].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower left", fontsize=7, frameon=False, bbox_to_anchor=(0.01, 0.02))
    fig.subplots_adjust(left=0.05, right=0.99, top=0.93, bottom=0.1, hspace=0.35, wspace=0.3)
    return fig


def plane_tables(answers: pd.DataFrame, study: PlaneStudy) -> dict[str, pd.DataFrame]:
    """Every table above by name, the model's curve at the workspace's rationality and at the
    rationality fitted to these answers, and (some participants saw only some goals) :func:`by_shown_goals`."""
    fit = fitted_rationality(answers, study)
    fitted = float(fit["rationality"].iloc[0])
    return {"plane_accuracy": accuracy_by_fraction(answers, study),
            "plane_model_curve": model_curve(study, rationalities=(study.plane.rationality, fitted)),
            "plane_first_correct": first_correct(answers, study), "plane_rationality": fit,
            **({"plane_shown_goals": by_shown_goals(answers, study)} if _shows_some_goals(answers, study) else {})}  # fmt: skip


def _shows_some_goals(answers: pd.DataFrame, study: PlaneStudy) -> bool:
    """Some participant saw only some of the goals (a study's ``shown_goals``)."""
    every = tuple(range(study.plane.n_goals))
    return "shown_goals" in answers.columns and any(_goal_set(g) != every for g in answers["shown_goals"])


def plane_report(
    answers: pd.DataFrame, study: PlaneStudy, *, out: Path, tables: dict[str, pd.DataFrame] | None = None
) -> dict[str, Path]:
    """``plane_tables`` (computed here unless given) as CSV in ``out`` and the figure (PNG and
    SVG); returns the files by name. `legibility analyze` calls it for a plane judgement study."""
    out.mkdir(parents=True, exist_ok=True)
    tables = plane_tables(answers, study) if tables is None else tables
    files = {}
    for name, table in tables.items():
        files[name] = out / f"{name}.csv"
        table.to_csv(files[name], index=False)
    fig = plane_figure(tables["plane_accuracy"], tables["plane_model_curve"], study=study)
    try:
        files["plane_figure"] = save_figure(fig, out / "plane_accuracy")[0]
    finally:
        plt.close(fig)
    return files
