"""The paper's figures: learned trajectories on the grid (Figs. 3, 7) and
mean legibility per algorithm with SEM and significance marks (Figs. 4, 6).

Every figure is written as PNG and as SVG (:func:`save_figure`); conditions
take their colour from :mod:`legibility.colours`, the same in every figure.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import matplotlib

if "ipykernel" not in sys.modules:
    matplotlib.use("Agg")  # scripts write files and never open a window; notebooks keep their inline backend
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from legibility.colours import condition_colour
from legibility.environment import Cell, Environment
from legibility.observers import ObserverName
from legibility.planning import Strategy, StudyPlan

#: Goals and walls are drawn in greys so that no condition's colour means a goal.
GOAL_COLOUR = "#222222"
WALL_COLOUR = "#9a9a9a"
#: The formats every figure is written in: a raster and a vector file.
FIGURE_FORMATS = ("png", "svg")
#: Line styles that tell the paths of one panel apart (they share the condition's colour).
PATH_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1)), (0, (1, 1)), (0, (3, 1, 1, 1, 1, 1)))
SIGNIFICANCE_NOTE = (
    "* p < 0.05, ** p < 0.01, *** p < 0.001, n.s. not significant: two-sided Mann-Whitney U "
    "against {baseline}, Holm-adjusted within each panel. n = successful sessions / sessions."
)


class Progress(Protocol):
    """What figure writing reports to, a tqdm bar (``set_postfix_str`` names the figure
    being drawn, ``update`` counts it done)."""

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None: ...

    def update(self, n: float = 1) -> bool | None: ...


def significance_mark(p: float) -> str:
    """The mark of an (already adjusted) p-value."""
    if not np.isfinite(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else "n.s."


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 150) -> list[Path]:
    """Write ``fig`` as ``path`` with each suffix of FIGURE_FORMATS; returns the files."""
    base = Path(path).with_suffix("")
    base.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for fmt in FIGURE_FORMATS:
        written.append(base.with_suffix(f".{fmt}"))
        fig.savefig(written[-1], dpi=dpi)  # layouts are fixed by each figure: no costly "tight" bbox
    return written


def goal_key(*, walls: bool = True) -> list[Line2D]:
    """Legend handles for what the grid shows: target, alternative goals, start (and walls)."""
    handles = [
        Line2D([], [], marker="*", color=GOAL_COLOUR, linestyle="", markersize=11, label="target goal"),
        Line2D(
            [],
            [],
            marker="s",
            markerfacecolor="white",
            markeredgecolor=GOAL_COLOUR,
            linestyle="",
            markersize=8,
            label="alternative goal",
        ),
        Line2D([], [], marker="$S$", color=GOAL_COLOUR, linestyle="", markersize=8, label="start"),
        Line2D([], [], marker="s", color=WALL_COLOUR, linestyle="", markersize=8, label="wall"),
    ]
    return handles if walls else handles[:-1]


def draw_grid(ax: Axes, env: Environment) -> None:
    """The grid, walls, the start 'S', the target (star) and alternatives (hollow squares)."""
    ax.set_xlim(-0.5, env.cols - 0.5)
    ax.set_ylim(env.rows - 0.5, -0.5)
    ax.set_xticks(np.arange(-0.5, env.cols, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, env.rows, 1), minor=True)
    ax.grid(which="minor", color="#dddddd", linewidth=0.6)
    ax.tick_params(which="both", bottom=False, left=False, labelbottom=False, labelleft=False)
    ax.set_aspect("equal")
    for r, c in env.walls:
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, color=WALL_COLOUR))
    for i, (r, c) in enumerate(env.goals):
        if i == env.target:
            ax.plot([c], [r], marker="*", markersize=15, color=GOAL_COLOUR, zorder=3)
        else:
            ax.add_patch(Rectangle((c - 0.32, r - 0.32), 0.64, 0.64, facecolor="white",
                                       edgecolor=GOAL_COLOUR, linewidth=1.6, zorder=3))  # fmt: skip
    ax.text(env.start[1], env.start[0], "S", ha="center", va="center", fontsize=11, weight="bold", zorder=4)


def draw_trajectories(
    ax: Axes,
    env: Environment,
    paths: Sequence[Sequence[Cell]],
    labels: Sequence[str],
    *,
    colour: str = "#000000",
) -> None:
    """Paths in one colour (the condition's), told apart by line style and labelled."""
    draw_grid(ax, env)
    for i, (path, label) in enumerate(zip(paths, labels, strict=True)):
        shift = (i - (len(paths) - 1) / 2) * 0.08  # keep overlapping paths apart
        rows = [r + shift for r, _ in path]
        cols = [c + shift for _, c in path]
        style = PATH_STYLES[i % len(PATH_STYLES)]
        ax.plot(cols, rows, color=colour, linestyle=style, linewidth=1.6, label=label, zorder=2)
    if paths:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, frameon=False,
                  handlelength=2.2, columnspacing=1.0)  # fmt: skip


def trajectory_figure(env: Environment, sessions: pd.DataFrame, *, count: int = 5) -> Figure:
    """Five best and five worst learned trajectories per algorithm (successful sessions)."""
    algorithms = list(dict.fromkeys(sessions["algorithm"]))
    fig, axes = plt.subplots(
        2, len(algorithms), figsize=(2.8 * len(algorithms), 7.8), squeeze=False, layout="constrained"
    )
    others: list[str] = []
    for j, alg in enumerate(algorithms):
        ok = sessions[(sessions["algorithm"] == alg) & sessions["reached"]]
        ranked = ok.sort_values("legibility", ascending=False, kind="stable")
        for i, (title, part) in enumerate(
            (("most legible", ranked.head(count)), ("least legible", ranked.tail(count)[::-1]))
        ):
            ax = axes[i, j]
            draw_trajectories(
                ax,
                env,
                [[tuple(c) for c in path] for path in part["trajectory"]],
                [f"λ = {v:.3f}" for v in part["legibility"]],
                colour=condition_colour(str(alg), others=others),
            )
            ax.set_title(f"{alg}: {title} {len(part)}", fontsize=9)
    fig.suptitle(f"{env.name}: learned greedy trajectories (successful sessions)", fontsize=11)
    fig.legend(handles=goal_key(walls=bool(env.walls)), loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    return fig


def _luminance(colour: str) -> float:
    """Relative luminance (sRGB weights): whether white or black text reads on it."""
    r, g, b = to_rgb(colour)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def legibility_bar_figure(summary: pd.DataFrame, *, baseline: str = ObserverName.Q_L) -> Figure:
    """Mean legibility per algorithm and environment, SEM error bars, n per bar, and
    marks from the Holm-adjusted Mann-Whitney p-values against ``baseline``.

    ``summary`` has ``env``, ``algorithm``, ``mean_legibility``, ``sem``,
    ``p_holm_vs_q_l``, ``successes`` and ``sessions`` (and optionally ``observer``,
    which picks the colour).
    """
    envs = list(dict.fromkeys(summary["env"]))
    fig, axes = plt.subplots(1, len(envs), figsize=(3.3 * len(envs), 3.8), squeeze=False)
    others: list[str] = []
    for ax, env_name in zip(axes[0], envs, strict=True):
        part = summary[summary["env"] == env_name]
        x = np.arange(len(part))
        means = part["mean_legibility"].to_numpy(dtype=float)
        sems = np.nan_to_num(part["sem"].to_numpy(dtype=float))
        names = part["observer"] if "observer" in part else part["algorithm"]
        colours = [condition_colour(str(n), others=others) for n in names]
        ax.bar(
            x, np.nan_to_num(means), yerr=sems, capsize=3, color=colours, edgecolor="#333333", linewidth=0.6
        )
        for xi, m, s, p, k, n in zip(
            x, means, sems, part["p_holm_vs_q_l"], part["successes"], part["sessions"], strict=True
        ):
            mark = significance_mark(float(p))
            if mark and np.isfinite(m):
                ax.text(xi, m + s + 0.015, mark, ha="center", va="bottom", fontsize=8)
            dark = np.isfinite(m) and m > 0.25 and _luminance(colours[xi]) < 0.45
            ax.text(xi, 0.015, f"n={k}/{n}", ha="center", va="bottom", fontsize=6.5, rotation=90,
                    color="white" if dark else "#222222")  # fmt: skip
        ax.set_xticks(x, part["algorithm"], rotation=30, fontsize=8)
        ax.set_ylim(0, 1.1)
        ax.set_title(str(env_name), fontsize=10)
    axes[0, 0].set_ylabel("mean legibility λ (± SEM)")
    fig.text(0.5, 0.0, SIGNIFICANCE_NOTE.format(baseline=baseline), ha="center", va="bottom", fontsize=7,
             wrap=True)  # fmt: skip
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


def write_paper_figures(
    directory: str | Path,
    envs: Sequence[Environment],
    sessions: pd.DataFrame,
    summary: pd.DataFrame,
    *,
    progress: Progress | None = None,
) -> list[Path]:
    """Write every figure as PNG and SVG into ``directory``; returns the written paths.
    Each figure (one per environment, then the bars) is reported to ``progress``."""
    out = Path(directory)
    written = _write_per_environment(out, envs, sessions, trajectory_figure, "trajectories", progress=progress)
    if progress is not None:
        progress.set_postfix_str("legibility")
    fig = legibility_bar_figure(summary)
    written += save_figure(fig, out / "legibility")
    plt.close(fig)
    if progress is not None:
        progress.update()
    return written


def plan_figure(plan: StudyPlan) -> Figure:
    """Legibility (read by the simulated population) and success rate against guesses spent,
    per strategy, with the fallback observer alone as a reference line."""
    fig, (ax_lam, ax_ok) = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for curve in plan.strategies:
        guesses = [max(p.guesses, 1) for p in curve.curve]
        colour = condition_colour(Strategy.LEARNED if curve.strategy == Strategy.LEARNED else ObserverName.HUMAN)
        style = dict(color=colour, marker="o", markersize=3.5, label=curve.strategy)
        ax_lam.plot(guesses, [p.mean_legibility for p in curve.curve], **style)
        ax_ok.plot(guesses, [100 * p.success_rate for p in curve.curve], **style)
    reference = dict(color=condition_colour(ObserverName.Q_OBS_P), linestyle="--", linewidth=1)
    if np.isfinite(plan.baseline.mean_legibility):
        ax_lam.axhline(plan.baseline.mean_legibility, label="fallback observer alone", **reference)
    ax_ok.axhline(100 * plan.baseline.success_rate, label="fallback observer alone", **reference)
    if not any(np.isfinite(p.mean_legibility) for c in plan.strategies for p in c.curve):
        ax_lam.text(0.5, 0.5, "no run reaches the target", transform=ax_lam.transAxes, ha="center")
    most = max([p.guesses for c in plan.strategies for p in c.curve] + [1])
    for ax in (ax_lam, ax_ok):
        ax.set_xlim(0.8, most * 1.5)  # fixed before the log scale: a panel without data has no limits
        ax.set_xscale("log")
        ax.set_xlabel("guesses spent (log scale; 0 drawn at 1)")
    ax_lam.set_ylabel("mean λ of successful runs\n(read by the simulated population)")
    ax_ok.set_ylabel(f"runs reaching the target (%, n = {plan.runs})")
    ax_lam.legend(fontsize=8, frameon=False)
    fig.suptitle(f"{plan.env}: {plan.runs} runs x {plan.episodes} episodes", fontsize=10)
    fig.tight_layout()
    return fig


def robustness_figure(report: dict[str, Any]) -> Figure:
    """``legibility robustness``: per strategy, the mean lambda of its learned trajectories to each
    observer who knows the target and some of the other goals (x: the known goals), with its
    mean and worst case over those observers in the legend; a plane's report says its lattice's
    resolution in the title."""
    observers = [",".join(map(str, known)) for known in report["observers"]]
    # the legend right of the axes: with several strategies it would hide their lines
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(observers) + 3.0) + 3.6, 3.8))
    x = np.arange(len(observers))
    for strategy in report["strategies"]:
        name = strategy["strategy"]
        values = [np.nan if v is None else v for v in strategy["by_observer"]]
        trained, _, partial = name.partition(" knows ")  # trained by an observer who knows some goals
        algorithm, _, shaping = trained.partition(" ")
        frontier = name == "frontier"
        colour = "0.45" if frontier else condition_colour(algorithm)
        style = "--" if frontier else {"cost": ":", "potential": (0, (5, 1)), "policy": "-."}.get(shaping, "-")
        mean, worst = strategy["mean"], strategy["worst"]
        label = f"{name} (n = {strategy['trajectories']}): mean {_number(mean)}, worst {_number(worst)}"
        # trained by a partial observer: open squares
        ax.plot(x, values, marker="s" if partial else "o", markerfacecolor="white" if partial else colour,
                markersize=4, color=colour, linestyle=style, label=label)  # fmt: skip
    ax.set_xticks(x, observers)
    ax.set_xlabel("goals the observer knows (the target among them)")
    ax.set_ylabel("mean λ to that observer")
    lattice = report.get("lattice")  # a plane: learned on its lattice, scored by its continuous model
    where = "" if lattice is None else f" (a plane's lattice, resolution {lattice['resolution']:g})"
    ax.set_title(f"{report['env']}{where}: legibility to observers who know only some goals", fontsize=10)
    ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig


def _number(value: float | None) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{value:.3f}"


def frontier_figure(env: Environment, sessions: pd.DataFrame) -> Figure:
    """The legibility frontier (the best lambda of any path of each length, ``legibility.frontier``)
    with each algorithm's learned trajectories as points: length against lambda.

    One panel per shaping form in ``sessions``; a point's area grows with the
    number of sessions that learned a trajectory of that length and lambda, and
    the algorithms are set slightly apart along the length axis.
    """
    from legibility.colours import condition_colour
    from legibility.frontier import best_path, shortest_length

    ok = sessions[sessions["reached"]]
    shapings = list(dict.fromkeys(sessions["shaping"])) if "shaping" in sessions else ["paper"]
    shortest = shortest_length(env)
    longest = max(shortest + 6, int(ok["trajectory_length"].max()) if len(ok) else shortest)
    lengths = np.arange(shortest, longest + 1)
    values = [best_path(env, int(t)).legibility for t in lengths]
    curve = np.array([np.nan if v is None else v for v in values])
    algorithms = list(dict.fromkeys(sessions["algorithm"]))
    fig, axes = plt.subplots(1, len(shapings), figsize=(5.0 * len(shapings), 3.8), squeeze=False)
    others: list[str] = []
    for ax, shaping in zip(axes[0], shapings, strict=True):
        part = ok[ok["shaping"] == shaping] if "shaping" in ok else ok
        ax.plot(lengths, curve, color="#777777", linewidth=1.4, marker=".", label="frontier", zorder=1)
        for i, alg in enumerate(algorithms):
            mine = part[part["algorithm"] == alg]
            counts = mine.groupby(["trajectory_length", mine["legibility"].round(6)]).size()
            if counts.empty:
                continue
            x = counts.index.get_level_values(0).to_numpy() + (i - (len(algorithms) - 1) / 2) * 0.12
            y = counts.index.get_level_values(1).to_numpy()
            ax.scatter(x, y, s=14 * np.sqrt(counts.to_numpy()), color=condition_colour(alg, others=others),
                       alpha=0.75, edgecolors="white", linewidths=0.4, label=alg, zorder=2)  # fmt: skip
        ax.set_xlabel("length of the learned trajectory (steps)")
        ax.set_title(f"{env.name}, shaping {shaping}", fontsize=10)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("legibility λ")
    # one key for every panel: an algorithm with points in one panel only is named too
    keyed: dict[str, Any] = {}
    for ax in axes[0]:
        for handle, name in zip(*ax.get_legend_handles_labels(), strict=True):
            keyed.setdefault(name, handle)
    fig.legend(list(keyed.values()), list(keyed), fontsize=7, loc="lower center", ncol=len(keyed), frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return fig


def write_frontier_figures(
    directory: str | Path, envs: Sequence[Environment], sessions: pd.DataFrame, *, progress: Progress | None = None
) -> list[Path]:
    """``frontier_<env>`` (PNG and SVG) for every environment; returns the written paths."""
    return _write_per_environment(Path(directory), envs, sessions, frontier_figure, "frontier", progress=progress)


def _write_per_environment(
    out: Path,
    envs: Sequence[Environment],
    sessions: pd.DataFrame,
    figure: Callable[[Environment, pd.DataFrame], Figure],
    prefix: str,
    *,
    progress: Progress | None = None,
) -> list[Path]:
    """``<prefix>_<env>`` (PNG and SVG) drawn by ``figure`` from each environment's sessions."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for env in envs:
        if progress is not None:
            progress.set_postfix_str(f"{prefix}_{env.name}")
        fig = figure(env, sessions[sessions["env"] == env.name])
        written += save_figure(fig, out / f"{prefix}_{env.name}")
        plt.close(fig)
        if progress is not None:
            progress.update()
    return written
