"""The env5 plane study template (server/studies/templates/, docs/plane.md "env5 on a plane"):
the layout, its three paths as the model makes them, the stop-mode study over them, and what
docs/plane.md says the model predicts of each."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from analysis.plane import PlaneStudy, model_predictions
from legibility.environment import PRESETS
from legibility.plane import Plane
from legibility.plane_optimise import most_legible_path
from legibility.workspace import load_workspace
from server.studies.configs_schema import JudgementStudyConfig
from server.studies.templates import (
    ENV5_DETOUR,
    ENV5_LABELS,
    ENV5_PLANE,
    ENV5_PLANE_STUDY,
    ENV5_SLACK,
    template,
)
from tests.factories import ROOT


@pytest.fixture(scope="module")
def study() -> dict:
    return template(ENV5_PLANE_STUDY)


def test_the_layout_is_env5_one_unit_a_cell(study: dict):
    layout = template(ENV5_PLANE)
    assert study["environment"] == layout
    plane = load_workspace(layout)
    assert isinstance(plane, Plane)
    env = PRESETS["env5"]
    # cell (row, col) at (col + 1/2, rows - row - 1/2): y up, rows down
    assert plane.start == (env.start[1] + 0.5, 9 - env.start[0] - 0.5) == (4.5, 0.5)
    assert plane.goals == ((4.5, 7.5), (1.5, 4.5), (7.5, 4.5)) and plane.target == 0 and not plane.obstacles
    assert (plane.width, plane.height, plane.rationality) == (9.0, 9.0, 1.0)


def test_the_paths_are_the_direct_one_the_papers_detour_and_legibles(study: dict):
    plane = Plane.from_dict(study["environment"])
    paths = {t["label"]: np.array(t["path"]) for t in study["trajectories"]}
    assert list(paths) == list(ENV5_LABELS)
    assert paths["direct"].tolist() == [list(p) for p in plane.shortest_path().points]
    assert paths["detour right"].tolist() == [list(p) for p in ENV5_DETOUR]
    legible = most_legible_path(plane, slack=ENV5_SLACK)
    assert _legibility(plane, paths["most legible (slack 0.2)"].tolist()) == pytest.approx(legible.legibility, abs=LEGIBILITY_TOLERANCE)
    budget = (1 + ENV5_SLACK) * 7.0
    for path in paths.values():
        lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
        assert lengths.sum() <= budget + 1e-9
        plane.read_path(path.tolist())  # inside the workspace, from the start
        assert path[-1].tolist() == [4.5, 7.5]


def test_the_study_is_a_stop_mode_judgement_study_of_the_three_paths(study: dict):
    assert study["kind"] == "judgement" and study["mode"] == "stop"
    assert set(study) <= set(JudgementStudyConfig.model_fields)  # the grid schema's own fields
    assert set(study["environment"]) <= {
        "kind", "name", "width", "height", "start", "goals", "target", "prior", "obstacles", "rationality",
    }  # fmt: skip
    assert study["tasks_per_participant"] == len(study["trajectories"]) == 3


def test_the_templates_are_what_the_model_writes_again(tmp_path):
    subprocess.run([sys.executable, "-m", "server.studies.templates", str(tmp_path)], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)  # fmt: skip
    assert json.loads((tmp_path / ENV5_PLANE.name).read_text()) == template(ENV5_PLANE)
    written, stored = json.loads((tmp_path / ENV5_PLANE_STUDY.name).read_text()), template(ENV5_PLANE_STUDY)
    plane = Plane.from_dict(stored["environment"])
    for new, old in zip(written.pop("trajectories"), stored.pop("trajectories"), strict=True):
        assert new["label"] == old["label"]
        assert _legibility(plane, new["path"]) == pytest.approx(_legibility(plane, old["path"]), abs=LEGIBILITY_TOLERANCE)
    assert written == stored


#: The most legible path is not one path: env5's side goals mirror each other, so the optimum
#: is flat, and another machine's rounding (numpy's SIMD sums) lands the optimiser on another
#: point of it, up to 0.1 away (a clean CI machine did), as legible to 1e-6. What the template
#: must hold is the legibility, and the length budget (checked with the other paths).
LEGIBILITY_TOLERANCE = 1e-5


def _legibility(plane: Plane, path: list) -> float:
    return plane.legibility(plane.read_path(path))


def _docs_rows() -> dict[str, list[str]]:
    text = (ROOT / "docs" / "plane.md").read_text()
    section = text[text.index("**What the model predicts**") :]
    rows = {}
    for label in ENV5_LABELS:
        line = next(line for line in section.splitlines() if line.startswith(f"| {label} |"))
        rows[label] = [cell.strip() for cell in line.strip("|").split("|")][1:]
    return rows


def test_what_docs_say_the_model_predicts(study: dict):
    predictions = model_predictions(PlaneStudy.from_config(study)).set_index("trajectory")
    for label, cells in _docs_rows().items():
        row = predictions.loc[label]
        assert cells == [
            f"{row['length']:.4f}", f"{row['legibility']:.4f}", f"{row['p_target_25']:.3f}",
            f"{row['p_target_50']:.3f}", f"{row['p_target_75']:.3f}",
            f"{row['time_p90']:.3f} ({row['fraction_p90']:.3f})",
        ]  # fmt: skip
    # the metric's remark: both longer paths score higher than the direct one
    lam = predictions["legibility"]
    assert lam["most legible (slack 0.2)"] > lam["detour right"] > lam["direct"]
    # by hand on the direct path (x = 4.5, y = 0.5 + t): P(target) = 0.9 when the target's
    # lead over each alternative, (sqrt(9 + (4 - t)^2) - 5) - (-t), is log 18
    t = predictions.loc["direct", "time_p90"]
    assert math.sqrt(9 + (4 - t) ** 2) - 5 + t == pytest.approx(math.log(18), abs=1e-7)
    assert predictions.loc["most legible (slack 0.2)", "time_p90"] == pytest.approx(t, abs=1e-5)


def test_the_cli_scores_the_template_as_docs_say(cli, study: dict):
    rows = _docs_rows()
    for item in study["trajectories"]:
        out = json.loads(
            cli("score", "--env-file", str(ENV5_PLANE), "--path", json.dumps(item["path"]), "--json").stdout
        )
        assert f"{out['legibility']:.4f}" == rows[item["label"]][1]
        assert f"{out['length']:.4f}" == rows[item["label"]][0]
