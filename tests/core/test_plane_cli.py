"""`legibility score` and `legibility legible` on a plane, as a user runs them (docs/plane.md)."""

from __future__ import annotations

import json

import pytest

from tests.core.test_plane import SQUARE, WORKED  # docs/plane.md's worked example


@pytest.fixture
def worked(tmp_path):
    path = tmp_path / "worked.json"
    path.write_text(json.dumps(WORKED))
    return str(path)


@pytest.fixture
def obstacle(tmp_path):
    path = tmp_path / "obstacle.json"
    path.write_text(
        json.dumps({**WORKED, "name": "obstacle", "obstacles": [SQUARE, [[1, 6], [2, 6], [2, 7], [1, 7]]]})
    )
    return str(path)


def test_score_on_a_plane_prints_legibility_target_probabilities_and_length(cli, worked):
    data = json.loads(
        cli("score", "--env-file", worked, "--path", "[[5, 0.5], [4, 3], [3, 8]]", "--json").stdout
    )
    assert set(data) == {"legibility", "target_probability", "goal_probabilities", "length"}
    assert len(data["target_probability"]) == 3 and data["target_probability"][0] == pytest.approx(0.5)
    # every goal's P at each point, as on a grid: rows sum to 1, the target's column is target_probability
    for row, target in zip(data["goal_probabilities"], data["target_probability"], strict=True):
        assert sum(row) == pytest.approx(1.0) and row[0] == target
    assert data["length"] == pytest.approx((1 + 2.5**2) ** 0.5 + (1 + 25) ** 0.5)
    straight = json.loads(cli("score", "--env-file", worked, "--path", "[[5, 0.5], [3, 8]]", "--json").stdout)
    assert straight["legibility"] == pytest.approx(0.64059, abs=1e-5)
    assert "legibility 0.6406" in cli("score", "--env-file", worked, "--path", "[[5, 0.5], [3, 8]]").stdout
    timed = json.loads(
        cli("score", "--env-file", worked, "--path", "[[5, 0.5, 0], [5, 0.5, 2], [3, 8, 9]]", "--json").stdout
    )
    assert (
        timed["length"] == pytest.approx(straight["length"]) and timed["legibility"] < straight["legibility"]
    )


@pytest.mark.parametrize(
    ("path", "message"),
    [
        ("[[5, 0.5], [3.5, 2], [7, 4], [3, 8]]", "--path: segment 2 ([3.5, 2] -> [7, 4]) crosses obstacle 0"),
        (
            "[[5, 0.5], [5, 2], [11, 4]]",
            "--path: segment 2 ([5, 2] -> [11, 4]) leaves the rectangle [0, 10] x [0, 10]",
        ),
        ("[[5, 1], [3, 8]]", "--path: path[0]: a path starts at the start [5.0, 0.5]"),
        ("[[5, 0.5], [3]]", "--path: path[1]"),
    ],
)
def test_a_bad_path_is_refused_in_one_line_naming_its_segment(cli, obstacle, path, message):
    proc = cli("score", "--env-file", obstacle, "--path", path, check=False)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_legible_keeps_the_budget_beats_the_shortest_path_and_is_deterministic(cli, worked):
    args = ("legible", "--env-file", worked, "--slack", "0.2", "--seed", "3", "--json")
    first = json.loads(cli(*args).stdout)
    assert set(first) == {"path", "legibility", "length", "shortest_length", "shortest_legibility"}
    assert first["length"] <= 1.2 * first["shortest_length"]
    assert first["shortest_legibility"] == pytest.approx(0.64059, abs=1e-5)
    assert first["legibility"] >= first["shortest_legibility"]
    assert first["legibility"] == pytest.approx(0.77, abs=0.01)
    assert len(first["path"]) == 8 and first["path"][0] == [5.0, 0.5] and first["path"][-1] == [3.0, 8.0]
    assert json.loads(cli(*args).stdout) == first  # the same seed: the same path to the last digit
    # its path scores as it says
    scored = json.loads(
        cli("score", "--env-file", worked, "--path", json.dumps(first["path"]), "--json").stdout
    )
    assert scored["legibility"] == first["legibility"]


def test_legible_among_obstacles_gives_a_clear_path_within_budget(cli, obstacle):
    data = json.loads(
        cli("legible", "--env-file", obstacle, "--slack", "0.2", "--waypoints", "4", "--json").stdout
    )
    assert data["length"] <= 1.2 * data["shortest_length"]
    assert data["legibility"] >= data["shortest_legibility"]
    # score refuses a path that leaves the rectangle or crosses an obstacle: this one it accepts
    cli("score", "--env-file", obstacle, "--path", json.dumps(data["path"]), "--json")


def test_legible_refuses_a_grid(cli, worked):
    # every other command takes both kinds (robustness on a plane: tests/core/test_lattice_robustness.py)
    proc = cli("legible", "--env", "env1", "--slack", "0.1", check=False)
    assert proc.returncode == 2  # legible takes a plane file only
    proc = cli("legible", "--env-file", worked, "--slack", "-1", check=False)
    assert proc.returncode == 2 and "--slack" in proc.stderr
