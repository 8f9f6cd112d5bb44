"""`legibility robustness` on a plane (issues 25 and 26 §2): learned on its lattice, each learned
trajectory scored by every observer who knows the target and some of the other goals, by the
plane's own continuous model of the goals that observer knows (docs/plane.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from legibility.lattice import lattice_of
from legibility.plane import Plane
from legibility.robustness import observer_scorer, partial_observers, robustness

#: No obstacle, so V_g is the straight-line distance and P along a path is a formula by hand.
OPEN = {"kind": "plane", "name": "open", "width": 8, "height": 8, "start": [4, 0], "prior": [0.5, 0.3, 0.2],
        "goals": [[2, 6], [6, 6], [4, 8]]}  # fmt: skip
#: Two lattice paths (resolution 1) from the start to the target: diagonals first, or last.
PATHS = {
    "early": [(4, 0), (3, 1), (2, 2), (2, 3), (2, 4), (2, 5), (2, 6)],
    "late": [(4, 0), (4, 1), (4, 2), (4, 3), (4, 4), (3, 5), (2, 6)],
}


def _p_target(point: np.ndarray, known: tuple[int, ...]) -> np.ndarray:
    """P(g* | S -> q) to an observer who knows ``known`` of OPEN: its prior renormalised over them,
    rationality 1, V the distance: p_g exp(V_g(S) - V_g(q)) normalised over the known goals."""
    start, goals, prior = np.array(OPEN["start"], float), np.array(OPEN["goals"], float), OPEN["prior"]
    w = [prior[g] * np.exp(np.linalg.norm(start - goals[g]) - np.linalg.norm(point - goals[g], axis=-1)) for g in known]
    return w[0] / np.sum(w, axis=0)


def _by_hand(points: list[tuple[int, int]], known: tuple[int, ...]) -> float:
    """lambda = int_0^T P(t) (T - t) dt / (T^2 / 2) at unit speed, by Simpson's rule on each segment."""
    corners = np.array(points, dtype=float)
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    total, begin, integral = float(lengths.sum()), 0.0, 0.0
    u = np.linspace(0.0, 1.0, 2001)
    simpson = np.ones_like(u)
    simpson[1:-1:2], simpson[2:-1:2] = 4.0, 2.0
    for a, b, d in zip(corners[:-1], corners[1:], lengths, strict=True):
        f = _p_target(a + u[:, None] * (b - a), known) * (total - begin - u * d)
        integral += d * float(np.sum(simpson * f)) / (3 * (len(u) - 1))
        begin += d
    return integral / (total**2 / 2.0)


def test_two_trajectories_to_each_partial_observer_by_hand_and_by_the_planes_quadrature():
    plane = Plane.from_dict(OPEN)
    lattice = lattice_of(plane, 1.0)
    assert partial_observers(lattice) == [(0,), (0, 1), (0, 2), (0, 1, 2)]
    cells = {name: [lattice.nearest_cell(p) for p in points] for name, points in PATHS.items()}
    [result] = robustness(lattice, {"both": list(cells.values())}, [(0,), (0, 1), (0, 1, 2)])
    assert result.trajectories == 2
    # the target alone: every prefix names it, lambda 1
    assert result.by_observer[0] == pytest.approx(1.0, abs=1e-12)
    for i, known in [(1, (0, 1)), (2, (0, 1, 2))]:
        each = []
        for name, points in PATHS.items():
            value = observer_scorer(lattice, known)(np.array([lattice.index(c) for c in cells[name]]))
            # the plane's own adaptive quadrature on the plane that observer sees, and the formula by hand
            direct = plane.known(list(known)).legibility(plane.read_path([list(p) for p in points]))
            assert value == pytest.approx(direct, abs=1e-9)
            assert value == pytest.approx(_by_hand(points, known), abs=1e-9)
            each.append(value)
        assert result.by_observer[i] == pytest.approx(np.mean(each), abs=1e-12)
    # goal 2 takes a share of P when known: the observer who does not know it reads the target sooner
    assert result.by_observer[1] > result.by_observer[2]
    assert result.mean == pytest.approx(np.mean(result.by_observer)) and result.worst == result.by_observer[2]
    # diagonals first leans to the target early: more legible to both
    early, late = (observer_scorer(lattice, (0, 1))(np.array([lattice.index(c) for c in cells[n]])) for n in PATHS)
    assert early > late


@pytest.fixture
def open_plane(tmp_path):
    path = tmp_path / "open.json"
    path.write_text(json.dumps(OPEN))
    return str(path)


def test_robustness_on_a_plane_file(cli, open_plane, tmp_path):
    figure = tmp_path / "robustness.png"
    args = ["--env-file", open_plane, "--resolution", "1", "--algorithm", "Q-L", "Q-OBS-P", "--sessions", "4",
            "--episodes", "40"]  # fmt: skip
    report = json.loads(cli("robustness", *args, "--train-known-goals", "0,1", "--json", "--figure",
                            str(figure)).stdout)  # fmt: skip
    assert set(report) == {"env", "observers", "sessions", "strategies", "lattice"}
    assert report["env"] == "open" and report["sessions"] == 4
    assert report["lattice"] == {"resolution": 1.0, "rows": 9, "cols": 9}
    assert report["observers"] == [[0], [0, 1], [0, 2], [0, 1, 2]]
    names = [s["strategy"] for s in report["strategies"]]
    assert names == ["Q-L", "Q-OBS-P", "Q-OBS-P knows 0,1", "frontier"]
    for s in report["strategies"]:
        assert set(s) == {"strategy", "trajectories", "mean", "worst", "by_observer", "shaping"}
        assert len(s["by_observer"]) == 4 and s["by_observer"][0] == pytest.approx(1.0, abs=1e-12)
        assert s["worst"] == min(s["by_observer"]) and s["mean"] == pytest.approx(np.mean(s["by_observer"]))
    assert [s["shaping"] for s in report["strategies"]] == ["paper", "policy", "policy", None]
    # the full-knowledge observer is the paper's: simulate's mean lambda of the same sessions ...
    for known, strategies in [(None, report["strategies"][:2]), ("0,1", report["strategies"][2:3])]:
        extra = [] if known is None else ["--known-goals", known]
        algorithms = [s["strategy"].split()[0] for s in strategies]
        simulated = json.loads(cli("simulate", *args[:4], "--algorithm", *algorithms, *args[6:], *extra,
                                   "--json").stdout)["results"]  # fmt: skip
        for s, r in zip(strategies, simulated, strict=True):
            assert s["trajectories"] == r["successes"]
            if r["successes"]:
                assert s["by_observer"][-1] == pytest.approx(r["mean_legibility"], abs=1e-12)
    # ... and the frontier's is the lattice frontier's at the shortest length
    best = json.loads(cli("frontier", "--env-file", open_plane, "--resolution", "1", "--extra", "0",
                          "--json").stdout)["frontier"][0]  # fmt: skip
    assert report["strategies"][-1]["by_observer"][-1] == pytest.approx(best["legibility"], abs=1e-12)
    # to the observer who knows goals 0 and 1, the frontier path scores as `score --known-goals` says
    scored = json.loads(cli("score", "--env-file", open_plane, "--path", json.dumps(best["path"]), "--known-goals",
                            "0,1", "--json").stdout)  # fmt: skip
    assert report["strategies"][-1]["by_observer"][1] == pytest.approx(scored["legibility"], abs=1e-9)
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "resolution 1" in figure.with_suffix(".svg").read_text()
    text = cli("robustness", *args).stdout
    assert "lattice of resolution 1 (9 x 9 cells, 8 moves)" in text and "frontier" in text


@pytest.mark.parametrize(
    ("known", "message"),
    [("1,2", "--train-known-goals: must include the target, goal 0 of open"),
     ("0,3", "--train-known-goals: 3 is not a goal index of open (0..2)")],
)  # fmt: skip
def test_robustness_on_a_plane_refuses_a_bad_train_known_goals_naming_it(cli, open_plane, known, message):
    refused = cli("robustness", "--env-file", open_plane, "--train-known-goals", known, "--json", check=False)
    assert refused.returncode == 2
    assert message in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
    assert refused.stdout == ""


def test_robustness_refuses_a_resolution_on_a_grid(cli):
    refused = cli("robustness", "--env", "env4", "--resolution", "1", check=False)
    assert refused.returncode == 2 and "--resolution" in refused.stderr and refused.stdout == ""


def test_the_paths_are_lattice_paths():
    lattice = lattice_of(Plane.from_dict(OPEN), 1.0)
    for points in PATHS.values():
        cells = [lattice.nearest_cell(p) for p in points]
        assert [lattice.point(c) for c in cells] == [tuple(map(float, p)) for p in points]
        assert math.isclose(lattice.path_legibility([lattice.index(c) for c in cells]),
                            Plane.from_dict(OPEN).legibility(Plane.from_dict(OPEN).read_path([list(p) for p in points])),
                            abs_tol=1e-9)  # fmt: skip
