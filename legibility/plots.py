"""The paper's figures: learned trajectories on the grid (Figs. 3, 7) and
mean legibility per algorithm with SEM and significance marks (Figs. 4, 6)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures are files; never open a window
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes

from legibility.environment import Cell, Environment

TARGET_COLOUR = "#1f77b4"
ALTERNATIVE_COLOUR = "#ff7f0e"


def significance_mark(p: float) -> str:
    if not np.isfinite(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else "n.s."


def draw_grid(ax: Axes, env: Environment) -> None:
    """The grid, walls, the start 'S', the target (circle) and alternatives (squares)."""
    ax.set_xlim(-0.5, env.cols - 0.5)
    ax.set_ylim(env.rows - 0.5, -0.5)
    ax.set_xticks(np.arange(-0.5, env.cols, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, env.rows, 1), minor=True)
    ax.grid(which="minor", color="#cccccc", linewidth=0.6)
    ax.tick_params(which="both", bottom=False, left=False, labelbottom=False, labelleft=False)
    ax.set_aspect("equal")
    for r, c in env.walls:
        ax.add_patch(plt.Rectangle((c - 0.5, r - 0.5), 1, 1, color="#444444"))
    for i, (r, c) in enumerate(env.goals):
        if i == env.target:
            ax.add_patch(plt.Circle((c, r), 0.35, color=TARGET_COLOUR, zorder=3))
        else:
            ax.add_patch(plt.Rectangle((c - 0.35, r - 0.35), 0.7, 0.7, color=ALTERNATIVE_COLOUR, zorder=3))
    ax.text(env.start[1], env.start[0], "S", ha="center", va="center", fontsize=11, weight="bold", zorder=4)


def draw_trajectories(
    ax: Axes, env: Environment, paths: Sequence[Sequence[Cell]], labels: Sequence[str]
) -> None:
    draw_grid(ax, env)
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(len(paths), 1)))
    for i, (path, label) in enumerate(zip(paths, labels, strict=True)):
        shift = (i - (len(paths) - 1) / 2) * 0.08  # keep overlapping paths apart
        rows = [r + shift for r, _ in path]
        cols = [c + shift for _, c in path]
        ax.plot(cols, rows, color=colours[i], linewidth=1.6, label=label, zorder=2)
    if paths:
        ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=3, frameon=False)


def trajectory_figure(env: Environment, sessions: pd.DataFrame, *, count: int = 5) -> plt.Figure:
    """Five best and five worst learned trajectories per algorithm (successful sessions)."""
    algorithms = list(dict.fromkeys(sessions["algorithm"]))
    fig, axes = plt.subplots(2, len(algorithms), figsize=(2.6 * len(algorithms), 6.0), squeeze=False)
    for j, alg in enumerate(algorithms):
        ok = sessions[(sessions["algorithm"] == alg) & sessions["reached"]]
        ranked = ok.sort_values("legibility", ascending=False, kind="stable")
        for i, (title, part) in enumerate(
            (("best", ranked.head(count)), ("worst", ranked.tail(count)[::-1]))
        ):
            ax = axes[i, j]
            draw_trajectories(
                ax,
                env,
                [[tuple(c) for c in path] for path in part["trajectory"]],
                [f"λ={v:.3f}" for v in part["legibility"]],
            )
            ax.set_title(f"{alg}: {title} {len(part)}", fontsize=9)
    fig.suptitle(f"{env.name}: learned trajectories", fontsize=11)
    fig.tight_layout()
    return fig


def legibility_bar_figure(summary: pd.DataFrame) -> plt.Figure:
    """Mean legibility per algorithm and environment, SEM error bars, Mann-Whitney marks vs Q-L."""
    envs = list(dict.fromkeys(summary["env"]))
    fig, axes = plt.subplots(1, len(envs), figsize=(3.2 * len(envs), 3.4), squeeze=False)
    for ax, env_name in zip(axes[0], envs, strict=True):
        part = summary[summary["env"] == env_name]
        x = np.arange(len(part))
        means = part["mean_legibility"].to_numpy()
        sems = np.nan_to_num(part["sem"].to_numpy())
        ax.bar(x, means, yerr=sems, capsize=3, color="#8fb3d9", edgecolor="#34495e")
        for xi, m, s, p in zip(x, means, sems, part["p_value_vs_q_l"], strict=True):
            mark = significance_mark(float(p))
            if mark and np.isfinite(m):
                ax.text(xi, m + s + 0.01, mark, ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, part["algorithm"], rotation=30, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(env_name, fontsize=10)
    axes[0, 0].set_ylabel("mean legibility λ (± SEM)")
    fig.tight_layout()
    return fig


def write_paper_figures(
    directory: str | Path, envs: Sequence[Environment], sessions: pd.DataFrame, summary: pd.DataFrame
) -> list[Path]:
    """Write every figure as PNG into ``directory``; returns the written paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for env in envs:
        fig = trajectory_figure(env, sessions[sessions["env"] == env.name])
        written.append(out / f"trajectories_{env.name}.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    fig = legibility_bar_figure(summary)
    written.append(out / "legibility.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    return written


def frontier_figure(env: Environment, sessions: pd.DataFrame) -> plt.Figure:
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
    axes[0, -1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return fig


def write_frontier_figures(
    directory: str | Path, envs: Sequence[Environment], sessions: pd.DataFrame
) -> list[Path]:
    """``frontier_<env>.png`` for every environment; returns the written paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for env in envs:
        fig = frontier_figure(env, sessions[sessions["env"] == env.name])
        written.append(out / f"frontier_{env.name}.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written
