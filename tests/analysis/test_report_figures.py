"""The report's own figures and tables on hand-made data: learning curves say n and do
not hide runs that fail; panels have y labels; conditions keep their colours."""

from __future__ import annotations

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from analysis.report import calibration_figure, curves_figure, learning_curves
from legibility.colours import condition_colour


def test_learning_curves_count_every_run_and_average_the_reaching_ones_openly():
    # three runs of one condition at episode 0: two reach the target (lambda 0.6, 0.8), one does not
    episodes = pd.DataFrame({
        "run": [1, 2, 3, 1, 2, 3], "condition": "human", "episode": [0, 0, 0, 1, 1, 1],
        "greedy_reached": [True, True, False, False, False, False],
        "greedy_legibility": [0.6, 0.8, None, None, None, None],
    })  # fmt: skip
    curves = learning_curves(episodes).set_index("episode")
    assert curves.loc[0, "runs"] == 3 and curves.loc[0, "reaching"] == 2
    assert curves.loc[0, "mean_legibility"] == pytest.approx(0.7)
    assert curves.loc[0, "sem"] == pytest.approx(np.std([0.6, 0.8], ddof=1) / np.sqrt(2))
    assert curves.loc[1, "runs"] == 3 and curves.loc[1, "reaching"] == 0 and np.isnan(curves.loc[1, "mean_legibility"])


def test_human_vs_model_panels_have_y_labels_and_calibration_shows_n_and_intervals():
    curves = pd.DataFrame({"label": ["a", "a", "b", "b"], "trajectory_length": 6, "prefix_length": [1, 3, 1, 3],
                           "n": 10, "human_p_target": [0.3, 0.8, 0.4, 0.5], "model_p_target": [0.33, 0.9, 0.33, 0.6]})  # fmt: skip
    fig = curves_figure(curves)
    assert all(ax.get_ylabel() == "P(g* | prefix)" for ax in fig.axes[:1])
    people = [line for line in fig.axes[0].get_lines() if line.get_label().startswith("people")]
    assert mcolors.to_hex(people[0].get_color()) == condition_colour("human").lower()
    plt.close(fig)
    cal = pd.DataFrame({"model": "Q-OBS-P", "bin_low": [0.0, 0.5], "bin_high": [0.1, 0.6], "mean_model_p": [0.05, 0.55],
                        "human_share": [0.1, 0.5], "human_low": [0.02, 0.3], "human_high": [0.3, 0.7], "n": [17, 23]})  # fmt: skip
    fig = calibration_figure(cal)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert {"17", "23"} <= set(texts)
    bars = [c for c in fig.axes[0].collections if c.get_segments()]
    assert any(np.allclose([s[:, 1] for s in c.get_segments()], [[0.02, 0.3], [0.3, 0.7]]) for c in bars)
    plt.close(fig)
