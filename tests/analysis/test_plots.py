"""The paper figures: marks from Holm-adjusted p with a legend that says so, n per
bar, condition colours, a key for the grid, PNG and SVG files."""

from __future__ import annotations

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import pandas as pd

from analysis.figures import legibility_bar_figure, trajectory_figure, write_paper_figures
from legibility.colours import condition_colour
from legibility.environment import PRESETS


def _summary() -> pd.DataFrame:
    # Q-OBS-D: p = 0.03 unadjusted but 0.057 after Holm (as env5 in the issue): not significant
    return pd.DataFrame(
        {
            "env": "env5",
            "algorithm": ["Q-L", "Q-OBS-D", "Q-OBS-P"],
            "sessions": [100, 100, 100],
            "successes": [97, 88, 90],
            "mean_legibility": [0.40, 0.45, 0.60],
            "sem": [0.01, 0.01, 0.01],
            "p_value_vs_q_l": [float("nan"), 0.03, 0.0001],
            "p_holm_vs_q_l": [float("nan"), 0.057, 0.0002],
        }
    )


def _texts(fig: plt.Figure) -> list[str]:
    return [t.get_text() for t in fig.findobj(plt.Text)]


def test_bar_marks_come_from_the_holm_adjusted_p_and_bars_show_n():
    fig = legibility_bar_figure(_summary())
    texts = _texts(fig)
    assert "n.s." in texts and "***" in texts and "*" not in texts
    assert {"n=97/100", "n=88/100", "n=90/100"} <= set(texts)
    assert any("Holm-adjusted" in t and "Q-L" in t for t in texts)
    bars = [p for p in fig.axes[0].patches]
    assert [mcolors.to_hex(b.get_facecolor()) for b in bars] == [
        condition_colour(a).lower() for a in ("Q-L", "Q-OBS-D", "Q-OBS-P")
    ]
    plt.close(fig)


def test_trajectory_figure_has_a_key_and_the_condition_colour():
    env = PRESETS["env1"]
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 5], [3, 6], [2, 7]]
    sessions = pd.DataFrame(
        {"env": "env1", "algorithm": ["Q-OBS-P", "Q-L"], "legibility": [0.7, 0.5], "reached": True,
         "trajectory": [path, path]}
    )  # fmt: skip
    fig = trajectory_figure(env, sessions)
    key = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert key == ["target goal", "alternative goal", "start"]  # env1 has no walls: no wall in the key
    lines = [line for line in fig.axes[0].get_lines() if line.get_label().startswith("λ")]
    assert lines and mcolors.to_hex(lines[0].get_color()) == condition_colour("Q-OBS-P").lower()
    plt.close(fig)


def test_every_figure_is_written_as_png_and_svg(tmp_path):
    path = [[8, 4], [7, 4], [6, 4], [5, 4], [4, 5], [3, 6], [2, 7]]
    sessions = pd.DataFrame(
        {"env": "env1", "algorithm": ["Q-L"], "legibility": [0.5], "reached": True, "trajectory": [path]}
    )
    written = write_paper_figures(tmp_path, [PRESETS["env1"]], sessions, _summary().assign(env="env1"))
    assert sorted(p.name for p in written) == [
        "legibility.png", "legibility.svg", "trajectories_env1.png", "trajectories_env1.svg",
    ]  # fmt: skip
    for p in written:
        head = p.read_bytes()[:200]
        assert head.startswith(b"\x89PNG") if p.suffix == ".png" else b"<svg" in p.read_bytes()[:2000]


def test_the_frontier_key_names_every_algorithm_whatever_panel_its_points_are_in():
    from analysis.figures import frontier_figure
    from legibility.frontier import shortest_length

    env = PRESETS["env1"]
    shortest = shortest_length(env)
    # Q-L learned under the paper's form only; the observer learners under both forms
    sessions = pd.DataFrame([
        {"algorithm": alg, "shaping": shaping, "reached": True, "trajectory_length": shortest, "legibility": 0.5}
        for alg, shaping in (("Q-L", "paper"), ("Q-OBS-P", "paper"), ("Q-OBS-P", "policy"), ("Q-OBS-D", "policy"))
    ])  # fmt: skip
    fig = frontier_figure(env, sessions)
    assert [ax.get_title() for ax in fig.axes] == ["env1, shaping paper", "env1, shaping policy"]
    (key,) = fig.legends
    names = [t.get_text() for t in key.get_texts()]
    assert sorted(names) == ["Q-L", "Q-OBS-D", "Q-OBS-P", "frontier"]
    colours = {t.get_text(): mcolors.to_hex(h.get_facecolor()[0]) for t, h in zip(key.get_texts(), key.legend_handles, strict=True)
               if t.get_text() != "frontier"}  # fmt: skip
    assert colours == {alg: condition_colour(alg).lower() for alg in ("Q-L", "Q-OBS-D", "Q-OBS-P")}
    plt.close(fig)
