"""Plane judgement studies against the plane observer (analysis/plane.py): accuracy and
confidence by fraction shown, first correct answers, the fitted rationality, the figure, on the
env5 plane template with answers drawn from the model."""

from __future__ import annotations

import json
import math

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from analysis.plane import (
    ACCURACY_COLUMNS,
    ANSWER_COLUMNS,
    CURVE_COLUMNS,
    FIRST_CORRECT_COLUMNS,
    FIT_COLUMNS,
    SHOWN_COLUMNS,
    PlaneStudy,
    accuracy_by_fraction,
    by_shown_goals,
    first_correct,
    fitted_rationality,
    model_curve,
    plane_answers,
    plane_figure,
    plane_report,
    plane_tables,
)
from legibility.colours import condition_colour
from legibility.observers import ObserverName
from legibility.plane_fit import Answers, draw_guesses
from server.studies.templates import ENV5_PLANE_STUDY, template


@pytest.fixture(scope="module")
def study() -> PlaneStudy:
    return PlaneStudy.from_config(template(ENV5_PLANE_STUDY))


def model_answers(study: PlaneStudy, *, participants: int, rationality: float, seed: int) -> pd.DataFrame:
    """Stop-mode answers of a population that is the model: each participant stops each
    trajectory once, somewhere in its first 80 %, and names a goal drawn from P_a there."""
    rng = np.random.default_rng(seed)
    rows = []
    for label, path in study.paths.items():
        fractions = rng.uniform(0.0, 0.8, participants)
        guesses = draw_guesses(study.plane, path.points_at(fractions), rationality=rationality, rng=rng)
        for p in range(participants):
            rows.append((f"p{p:03d}", label, fractions[p], int(guesses[p]), study.plane.target,
                         int(rng.integers(1, 8)), float(rng.uniform(500, 4000))))  # fmt: skip
    return pd.DataFrame(rows, columns=list(ANSWER_COLUMNS))


def test_the_fitted_rationality_recovers_the_population_and_beats_the_uniform_guesser(study: PlaneStudy):
    answers = model_answers(study, participants=200, rationality=1.5, seed=3)
    fit = fitted_rationality(answers, study)
    assert list(fit.columns) == list(FIT_COLUMNS)
    assert list(fit["scope"]) == ["all", *sorted(study.paths)]
    overall = fit.iloc[0]
    assert overall["n"] == 600 and overall["rationality_low"] < 1.5 < overall["rationality_high"]
    assert overall["rationality"] == pytest.approx(1.5, rel=0.2)
    assert overall["uniform_log_likelihood"] == pytest.approx(-600 * math.log(3))
    assert (
        overall["log_likelihood"] > overall["log_likelihood_configured"] > overall["uniform_log_likelihood"]
    )
    assert overall["p_value"] < 1e-10 and overall["configured_rationality"] == 1.0
    # the configured likelihood is the model's own at a = 1, at the points the fractions reach
    direct = answers[answers["trajectory"] == "direct"]
    points = study.paths["direct"].points_at(direct["fraction_shown"].to_numpy())
    own = Answers.at_points(study.plane, points, guesses=direct["guess"].to_numpy()).log_likelihood(1.0)
    assert fit.set_index("scope").loc["direct", "log_likelihood_configured"] == pytest.approx(own)
    assert fit["n"].iloc[1:].sum() == 600


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - half) / (1 + z * z / n), (centre + half) / (1 + z * z / n)


def test_accuracy_by_fraction_bins_with_wilson_intervals_and_the_model_beside(study: PlaneStudy):
    answers = pd.DataFrame(
        [("a", "direct", 0.0, 1, 0, 2, 900.0), ("b", "direct", 0.05, 0, 0, None, 800.0),
         ("c", "direct", 0.09, 0, 0, 6, 700.0), ("a", "direct", 1.0, 0, 0, 7, 600.0)],
        columns=list(ANSWER_COLUMNS),
    )  # fmt: skip
    table = accuracy_by_fraction(answers, study)
    assert list(table.columns) == list(ACCURACY_COLUMNS)
    first, last = table.iloc[0], table.iloc[1]
    assert (first["bin_low"], first["bin_high"], first["n"]) == (0.0, 0.1, 3)
    assert first["accuracy"] == pytest.approx(2 / 3)
    assert (first["accuracy_low"], first["accuracy_high"]) == pytest.approx(_wilson(2, 3))
    assert first["n_confidence"] == 2 and first["mean_confidence"] == 4.0
    assert first["confidence_sem"] == pytest.approx(np.std([2, 6], ddof=1) / math.sqrt(2))
    # the model's P(target) there: 1/3 at the start, at 0.05 and 0.09 of the way (7 units long) more
    plane = study.plane
    p = plane.probabilities_at(np.array([[4.5, 0.5], [4.5, 0.85], [4.5, 1.13]]))[:, 0]
    assert first["model_p_target"] == pytest.approx(p.mean())
    assert (last["bin_low"], last["bin_high"], last["n"], last["accuracy"]) == (
        0.9,
        1.0,
        1,
        1.0,
    )  # f = 1: last bin


def test_answers_from_the_model_fall_inside_the_intervals_around_its_curve(study: PlaneStudy):
    answers = model_answers(study, participants=300, rationality=1.0, seed=5)
    table = accuracy_by_fraction(answers, study)
    inside = (table["accuracy_low"] <= table["model_p_target"]) & (
        table["model_p_target"] <= table["accuracy_high"]
    )
    assert table["n"].sum() == 900 and inside.mean() >= 0.8
    curve = model_curve(study, rationalities=(1.0, 2.0), points=11)
    assert list(curve.columns) == list(CURVE_COLUMNS) and len(curve) == 2 * 3 * 11
    direct = curve[(curve["trajectory"] == "direct") & (curve["rationality"] == 1.0)]["p_target"].to_numpy()
    assert direct[0] == pytest.approx(1 / 3) and np.all(np.diff(direct) > 0)


def test_first_correct_answer_per_participant_and_trajectory(study: PlaneStudy):
    rows = [("p", "direct", f, g, 0, 4, 100.0 * f) for f, g in ((0.8, 0), (0.2, 1), (0.4, 0), (0.6, 2))]
    rows += [("q", "direct", 0.5, 1, 0, 3, 50.0), ("q", "detour right", 0.3, 0, 0, 5, 70.0)]
    table = first_correct(pd.DataFrame(rows, columns=list(ANSWER_COLUMNS)), study)
    assert list(table.columns) == list(FIRST_CORRECT_COLUMNS)
    by = table.set_index(["participant", "trajectory"])
    p = by.loc[("p", "direct")]
    assert p["answers"] == 4 and p["first_correct_fraction"] == 0.4
    assert p["first_correct_time"] == pytest.approx(0.4 * 7.0)  # 7 units long, at constant speed
    assert p["first_correct_response_time_ms"] == 40.0 and not p["correct_after"]  # wrong again at 0.6
    assert math.isnan(by.loc[("q", "direct"), "first_correct_fraction"])
    detour = by.loc[("q", "detour right")]
    assert detour["correct_after"] and detour["first_correct_time"] == pytest.approx(
        0.3 * study.paths["detour right"].length
    )
    # the model names the target from its first step on each env5 path (the target gains fastest)
    assert set(table["model_first_fraction"]) == {0.001}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.drop(columns="guess"), "missing column 'guess'"),
        (lambda f: f.assign(trajectory="nowhere"), "trajectory: 'nowhere' is not a trajectory"),
        (lambda f: f.assign(fraction_shown=1.2), "fraction_shown: expected numbers from 0 to 1"),
        (lambda f: f.assign(guess=3), "guess: expected goal indices"),
        (lambda f: f.assign(target=-1), "target: expected goal indices"),
    ],
)
def test_bad_answers_are_refused_by_column(study: PlaneStudy, change, message: str):
    answers = model_answers(study, participants=2, rationality=1.0, seed=0)
    for analyse in (accuracy_by_fraction, first_correct, fitted_rationality):
        with pytest.raises(ValueError, match=message):
            analyse(change(answers), study)


def test_the_figure_and_the_report(study: PlaneStudy, tmp_path):
    answers = model_answers(study, participants=40, rationality=1.0, seed=1)
    files = plane_report(answers, study, out=tmp_path)
    assert sorted(files) == [
        "plane_accuracy",
        "plane_figure",
        "plane_first_correct",
        "plane_model_curve",
        "plane_rationality",
    ]
    assert all(f.stat().st_size > 0 for f in files.values()) and (tmp_path / "plane_accuracy.svg").exists()
    fitted = pd.read_csv(files["plane_rationality"])
    assert list(fitted.columns) == list(FIT_COLUMNS)
    curve = pd.read_csv(files["plane_model_curve"])
    assert sorted(set(curve["rationality"])) == sorted({1.0, fitted["rationality"].iloc[0]})
    fig = plane_figure(accuracy_by_fraction(answers, study), curve, study=study)
    try:
        panel = fig.axes[1]  # the first trajectory's accuracy panel
        colours = {mcolors.to_hex(line.get_color()) for line in panel.get_lines()}
        assert condition_colour(ObserverName.HUMAN).lower() in colours  # people: vermillion
        assert condition_colour(ObserverName.Q_OBS_P).lower() in colours  # the model: Q-OBS-P's blue
        assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == list(study.paths)
    finally:
        plt.close(fig)


def test_the_exports_judgements_name_trajectories_by_index_and_pilots_are_left_out(study: PlaneStudy):
    answers = model_answers(study, participants=30, rationality=1.0, seed=2)
    exported = answers.assign(
        trajectory=answers["trajectory"].map({label: i for i, label in enumerate(study.paths)}),
        label=answers["trajectory"], pilot=False, counted=True, mode="stop", correct=answers["guess"] == 0,
    )  # fmt: skip
    extra = exported.iloc[:5].assign(pilot=True, guess=1)
    uncounted = exported.iloc[5:8].assign(counted=False, guess=2)
    tidy = plane_answers(pd.concat([exported, extra, uncounted], ignore_index=True))
    assert list(tidy.columns) == list(ANSWER_COLUMNS) and len(tidy) == len(answers)
    pd.testing.assert_frame_equal(accuracy_by_fraction(tidy, study), accuracy_by_fraction(answers, study))
    with pytest.raises(ValueError, match="trajectory: '7' is not a trajectory"):
        accuracy_by_fraction(tidy.assign(trajectory=7), study)
    with pytest.raises(ValueError, match="judgements: missing column 'fraction_shown'"):
        plane_answers(exported.drop(columns="fraction_shown"))


def shown_answers(study: PlaneStudy, *, participants: int, rationality: float, seed: int) -> pd.DataFrame:
    """Prefix answers of a population that is the model, participant p shown goals {0, 1} (p even)
    or {0, 2} (p odd), its guess drawn over those two."""
    rng = np.random.default_rng(seed)
    sets = [(0, 1), (0, 2)]
    rows = []
    for label, path in study.paths.items():
        fractions = rng.uniform(0.0, 0.8, participants)
        shown = np.zeros((participants, study.plane.n_goals), dtype=bool)
        for p in range(participants):
            shown[p, list(sets[p % 2])] = True
        guesses = draw_guesses(study.plane, path.points_at(fractions), rationality=rationality, rng=rng, shown=shown)
        rows += [(f"p{p:03d}", label, fractions[p], int(guesses[p]), 0, 4, 1000.0) for p in range(participants)]
    answers = pd.DataFrame(rows, columns=list(ANSWER_COLUMNS))
    participants_table = pd.DataFrame({"participant": [f"p{p:03d}" for p in range(participants)],
                                       "shown_goals": [json.dumps(list(sets[p % 2])) for p in range(participants)]})  # fmt: skip
    return plane_answers(answers.assign(pilot=False, counted=True), participants_table)


def test_each_answer_is_read_over_the_goals_its_participant_saw_and_reported_per_set(study: PlaneStudy):
    answers = shown_answers(study, participants=200, rationality=1.5, seed=5)
    assert set(answers["shown_goals"]) == {(0, 1), (0, 2)}
    # 99.99 % intervals: a seed of the test is one draw, which a 95 % interval misses 1 time in 20
    fit = fitted_rationality(answers, study, level=0.9999).iloc[0]
    assert fit["rationality_low"] < 1.5 < fit["rationality_high"]
    assert fit["uniform_log_likelihood"] == pytest.approx(-600 * math.log(2))
    # read over every goal instead, answers that never name the goal not shown look surer than
    # they were: a larger rationality
    every = fitted_rationality(answers.drop(columns="shown_goals"), study).iloc[0]
    assert every["rationality"] > fit["rationality"] and every["uniform_log_likelihood"] == pytest.approx(-600 * math.log(3))
    table = by_shown_goals(answers, study, level=0.9999)
    assert list(table.columns) == list(SHOWN_COLUMNS)
    assert list(table["shown_goals"]) == ["[0, 1]", "[0, 2]"] and list(table["n"]) == [300, 300]
    assert list(table["participants"]) == [100, 100]
    assert all(table["rationality_low"] < 1.5) and all(table["rationality_high"] > 1.5)
    # the model's P(target) of an answer is over the goals shown: at the start, 1/2 (not 1/3)
    start = answers.iloc[:1].assign(fraction_shown=0.0)
    assert accuracy_by_fraction(start, study)["model_p_target"].iloc[0] == pytest.approx(0.5)
    assert "plane_shown_goals" in plane_tables(answers, study)
    assert "plane_shown_goals" not in plane_tables(answers.drop(columns="shown_goals"), study)


def test_an_answer_naming_a_goal_its_participant_did_not_see_is_refused(study: PlaneStudy):
    answers = shown_answers(study, participants=4, rationality=1.0, seed=1)
    wrong = answers.assign(guess=[2 if s == (0, 1) else g for s, g in zip(answers["shown_goals"], answers["guess"], strict=True)])
    with pytest.raises(ValueError, match=r"shown_goals: answer 0's guess was not among the goals shown"):
        fitted_rationality(wrong, study)
    # an answer by someone the participants table does not have: named, not guessed at
    lone = pd.DataFrame({"participant": ["p000"], "shown_goals": ["[0, 1]"]})
    with pytest.raises(ValueError, match=r"participants: no row for participant 'p001', who answered"):
        plane_answers(answers.drop(columns="shown_goals").iloc[:2].assign(participant=["p000", "p001"]), lone)
