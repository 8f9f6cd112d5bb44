"""The report's own figures and tables on hand-made data: learning curves say n and do
not hide runs that fail; panels have y labels; every observer is drawn in its own
colour; people's shares carry intervals; residual dots grow with the guesses; count
labels neither overlap nor leave the figure; report.md's tables are compact."""

from __future__ import annotations

import re

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import LineCollection, PathCollection

from analysis.models import COMPARISON_COLUMNS
from analysis.report import (
    calibration_figure,
    curves_figure,
    learning_curves,
    markdown_table,
    model_summary,
    residual_figure,
)
from legibility.colours import condition_colour

OBSERVERS = ("Q-OBS-P", "Q-OBS-D", "Q-OBS-L")


def _hex(colour: object) -> str:
    return mcolors.to_hex(colour)  # type: ignore[arg-type]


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


def test_the_observers_compared_have_distinct_colours():
    colours = [condition_colour(o) for o in (*OBSERVERS, "human")]
    assert len(set(colours)) == 4
    # not two blues: the hues of any two are at least 1/12 of the circle apart
    hues = [mcolors.rgb_to_hsv(mcolors.to_rgb(c))[0] for c in colours]
    gaps = [min(abs(a - b), 1 - abs(a - b)) for i, a in enumerate(hues) for b in hues[i + 1 :]]
    assert min(gaps) > 1 / 24


def _curves() -> pd.DataFrame:
    return pd.DataFrame({
        "label": ["a", "a", "b", "b"], "trajectory_length": 6, "prefix_length": [1, 3, 1, 3], "n": 10,
        "human_p_target": [0.3, 0.8, 0.4, 1.0], "human_low": [0.11, 0.49, 0.17, 0.72],
        "human_high": [0.6, 0.94, 0.69, 1.0], "p_target_Q-OBS-P": [0.33, 0.9, 0.33, 0.6],
        "p_target_Q-OBS-D": [0.3, 0.7, 0.3, 0.5], "p_target_Q-OBS-L": [0.34, 0.4, 0.34, 0.38],
    })  # fmt: skip


def test_human_vs_model_panels_show_every_observer_and_peoples_intervals():
    curves = _curves()
    fig = curves_figure(curves)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "P(g* | prefix)"
    lines = {line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")}
    (errorbar,) = ax.containers  # people: points with their intervals
    people = errorbar.lines[0]
    lines[errorbar.get_label()] = people
    assert errorbar.get_label().startswith("people")
    assert _hex(people.get_color()) == condition_colour("human").lower()
    for model in OBSERVERS:
        line = lines[f"{model}: P(g*)"]
        assert _hex(line.get_color()) == condition_colour(model).lower()
        assert list(line.get_ydata()) == list(curves.loc[curves["label"] == "a", f"p_target_{model}"])
    # the models' points at a prefix sit side by side, each within a quarter step of it
    xs = np.array([lines[f"{m}: P(g*)"].get_xdata() for m in OBSERVERS], dtype=float)
    assert (np.abs(xs - [1, 3]) <= 0.25).all() and all(len(set(column)) == len(OBSERVERS) for column in xs.T)
    assert list(ax.get_xticks()) == [1, 3]  # ticks at the prefixes asked, not at the offsets
    assert len({_hex(line.get_color()) for line in lines.values()}) == 4
    # people's 95 % intervals: an error bar per prefix whose ends contain the share
    bars = [c for c in ax.collections if isinstance(c, LineCollection) and _hex(c.get_color()[0]) == _hex(people.get_color())]
    assert bars
    segments = bars[0].get_segments()
    part = curves[curves["label"] == "a"]
    assert np.allclose([s[:, 1] for s in segments], part[["human_low", "human_high"]].to_numpy())
    for (low, high), share in zip([s[:, 1] for s in segments], part["human_p_target"], strict=True):
        assert low <= share <= high
    key = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert key[0].startswith("people") and "Wilson" in key[0]
    assert {f"{m}: P(g*)" for m in OBSERVERS} <= set(key)
    plt.close(fig)


def _inside(box: object, fig: plt.Figure) -> bool:
    whole = fig.bbox
    return whole.x0 <= box.x0 and box.x1 <= whole.x1 and whole.y0 <= box.y0 and box.y1 <= whole.y1  # type: ignore[attr-defined]


def test_calibration_shows_every_model_with_n_and_intervals_and_labels_that_do_not_collide():
    # three models whose bins sit on top of each other: their counts cannot all go beside the points
    rows = []
    for i, model in enumerate(OBSERVERS):
        for b in range(10):
            x = b / 10 + 0.05
            rows.append((model, b / 10, b / 10 + 0.1, x, x + 0.005 * i, max(x - 0.05, 0), min(x + 0.05, 1), 10 + 100 * i + b))
    cal = pd.DataFrame(rows, columns=["model", "bin_low", "bin_high", "mean_model_p", "human_share", "human_low",
                                      "human_high", "n"])  # fmt: skip
    fig = calibration_figure(cal)
    ax = fig.axes[0]
    drawn = {c.get_label(): _hex(c.lines[0].get_color()) for c in ax.containers}  # errorbars
    assert drawn == {f"{m} (95 % CI)": condition_colour(m).lower() for m in OBSERVERS}
    assert len(set(drawn.values())) == 3
    bars = [c for c in ax.collections if isinstance(c, LineCollection) and len(c.get_segments()) == 10]
    assert len(bars) == 3
    for c, model in zip(bars, OBSERVERS, strict=True):
        shares = cal.loc[cal["model"] == model, "human_share"]
        for (low, high), share in zip([s[:, 1] for s in c.get_segments()], shares, strict=True):
            assert low <= share <= high
    key = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert {f"{m} (95 % CI)" for m in OBSERVERS} <= set(key)
    fig.canvas.draw()
    counts = [t for t in ax.texts if t.get_text().isdigit()]
    assert counts and set(t.get_text() for t in counts) <= {str(n) for n in cal["n"]}
    boxes = [t.get_window_extent() for t in counts]
    for i, box in enumerate(boxes):
        assert _inside(box, fig) and _inside(box, fig.axes[0])  # type: ignore[arg-type]
        assert not any(box.overlaps(other) for other in boxes[i + 1 :]), counts[i].get_text()
    # and none lies on a drawn line (a model's, or the diagonal of perfect calibration)
    paths = [line.get_transform().transform_path(line.get_path()) for line in ax.get_lines()]
    assert len(paths) >= 4 and not any(p.intersects_bbox(box, filled=False) for p in paths for box in boxes)
    plt.close(fig)


def test_calibration_keeps_every_count_where_there_is_room():
    cal = pd.DataFrame({"model": "Q-OBS-P", "bin_low": [0.0, 0.5], "bin_high": [0.1, 0.6], "mean_model_p": [0.05, 0.55],
                        "human_share": [0.1, 0.5], "human_low": [0.02, 0.3], "human_high": [0.3, 0.7], "n": [17, 23]})  # fmt: skip
    fig = calibration_figure(cal)
    assert {"17", "23"} <= {t.get_text() for t in fig.axes[0].texts}
    bars = [c for c in fig.axes[0].collections if isinstance(c, LineCollection)]
    assert any(np.allclose([s[:, 1] for s in c.get_segments()], [[0.02, 0.3], [0.3, 0.7]]) for c in bars)
    plt.close(fig)


def _models() -> pd.DataFrame:
    frame = pd.DataFrame({c: [np.nan] * 3 for c in COMPARISON_COLUMNS})
    frame["model"] = list(OBSERVERS)
    frame["n"] = 120
    frame["rank"] = [1, 2, 3]
    frame["gof_df"] = 10
    frame["note"] = ["", "absolute fit rejected", ""]
    frame["tied_with"] = ""
    frame["identified"] = True
    for column, values in {
        "rationality": [0.873266, 2.90738, 50.0], "rationality_low": [0.791287, 2.68126, 33.0966],
        "rationality_high": [0.987723, 3.18655, np.inf], "lapse": [0.00455132, 0.0, 0.126306],
        "delta_aic": [0.0, 129.678, 223.285], "accuracy": [0.765278, 0.756944, 0.713889],
        "gof_p_bootstrap": [0.275, 0.001, 0.001], "deviance": [11.2, 24.1, 33.4], "gof_p": [0.34, 0.007, 0.0002],
    }.items():
        frame[column] = values
    return frame


def test_residual_dots_grow_with_the_guesses_and_have_a_size_key():
    res = pd.DataFrame({"model": np.repeat(OBSERVERS, 4), "group": list(range(4)) * 3, "n": [5, 20, 60, 120] * 3,
                        "observed_share": 0.5, "predicted_share": [0.1, 0.4, 0.6, 0.9] * 3,
                        "residual": [0.5, -1.0, 2.5, 0.1] * 3})  # fmt: skip
    fig = residual_figure(res, _models())
    colours = []
    for ax, model in zip(fig.axes, OBSERVERS, strict=True):
        (points,) = [c for c in ax.collections if isinstance(c, PathCollection)]
        sizes = points.get_sizes()
        assert len(sizes) == 4 and np.all(np.diff(sizes) > 0)
        assert sizes / sizes[-1] == pytest.approx(np.array([5, 20, 60, 120]) / 120)  # area proportional to n
        colours.append(_hex(points.get_facecolor()[0]))
        assert colours[-1] == condition_colour(model).lower()
    assert len(set(colours)) == 3
    (key,) = fig.legends
    labels = [t.get_text() for t in key.get_texts()]
    assert labels[0] == "5 guesses" and labels[-1] == "120 guesses"
    marker_sizes = [h.get_markersize() for h in key.legend_handles]  # type: ignore[union-attr]
    assert np.all(np.diff(marker_sizes) > 0)
    fig.canvas.draw()
    for text in [*key.get_texts(), key.get_title(), *(ax.title for ax in fig.axes)]:
        assert _inside(text.get_window_extent(), fig), text.get_text()
    plt.close(fig)


NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[+-]?\d+)?")


def significant_digits(token: str) -> int:
    mantissa = token.lstrip("-").split("e")[0].replace(".", "").lstrip("0")
    return len(mantissa.rstrip("0")) if "." not in token.split("e")[0] else len(mantissa)


def test_the_report_table_of_models_is_compact_at_three_significant_digits():
    table = markdown_table(model_summary(_models())).splitlines()
    header = [c.strip() for c in table[0].strip("|").split("|")]
    assert len(header) <= 8 and header[0] == "model"
    body = [[c.strip() for c in row.strip("|").split("|")] for row in table[2:]]
    assert body[0][header.index("rationality (95 % CI)")] == "0.873 [0.791, 0.988]"
    assert body[2][header.index("rationality (95 % CI)")] == "50 [33.1, unbounded above]"
    for row in body:
        for cell, column in zip(row, header, strict=True):
            if column in ("n", "rank"):
                continue  # counts are exact
            for token in NUMBER.findall(cell):
                assert significant_digits(token) <= 3, (column, cell)


def test_calibration_leaves_out_the_counts_that_have_no_room():
    x = 0.5 + 0.002 * np.arange(12)  # twelve bins' points on top of each other
    cal = pd.DataFrame({"model": "Q-OBS-P", "bin_low": 0.5, "bin_high": 0.6, "mean_model_p": x, "human_share": x,
                        "human_low": x - 0.01, "human_high": x + 0.01, "n": np.arange(100, 112)})  # fmt: skip
    fig = calibration_figure(cal)
    fig.canvas.draw()
    counts = [t for t in fig.axes[0].texts if t.get_text().isdigit()]
    assert 0 < len(counts) < 12
    boxes = [t.get_window_extent() for t in counts]
    assert not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])
    plt.close(fig)
