"""Observers who know only some goals on a plane's lattice (issue 26 §2): Q-OBS-D, Q-OBS-P and
Q-OBS-L read the agent as the plane they see (those goals alone) would, by hand and bit for bit,
and `legibility simulate --known-goals` takes a plane file as it takes a grid."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from legibility.engines import SessionSpec, train_sessions
from legibility.lattice import lattice_of
from legibility.observers import CellTables, make_observer
from legibility.parameters import LearningParameters
from legibility.plane import Plane

#: No obstacle, so V_g is the straight-line distance and every value below is a formula by hand.
OPEN = {"kind": "plane", "name": "open", "width": 8, "height": 8, "start": [4, 0], "prior": [0.5, 0.3, 0.2],
        "goals": [[2, 6], [6, 6], [4, 8]]}  # fmt: skip
#: With an obstacle, for the learners (the lattice's moves around it).
WALLED = {**OPEN, "name": "walled", "height": 8.5, "start": [4, 0.5], "goals": [[2, 6.5], [6, 6.5], [4, 8]],
          "obstacles": [[[3.5, 3], [4.5, 3], [4.5, 4], [3.5, 4]]]}  # fmt: skip
KNOWN = (0, 1)  # the target and goal 1: goal 2 unknown


def _p_target(x: float, y: float) -> float:
    """P(g* | S -> (x, y)) to an observer who knows goals 0 and 1 of OPEN: their prior (0.5, 0.3)
    renormalised, rationality 1, V the distance: p_g exp(V_g(S) - V_g(q)) normalised over 0 and 1."""
    (sx, sy), goals, prior = OPEN["start"], OPEN["goals"], OPEN["prior"]
    w = [prior[g] * math.exp(math.dist((sx, sy), goals[g]) - math.dist((x, y), goals[g])) for g in KNOWN]
    return w[0] / (w[0] + w[1])


def test_the_observers_tables_on_a_lattice_are_the_known_goals_by_hand():
    lattice = lattice_of(Plane.from_dict(OPEN), 1.0)
    tables = CellTables([lattice])
    cell = lattice.index(lattice.nearest_cell((3.0, 3.0)))
    x, y = lattice.point(lattice.cell(cell))
    assert (x, y) == (3.0, 3.0)
    p = make_observer("Q-OBS-P", known_goals=KNOWN).cell_table(tables)
    assert p[cell] == pytest.approx(_p_target(x, y), rel=1e-12)
    assert make_observer("Q-OBS-P").cell_table(tables)[cell] < p[cell]  # goal 2 takes a share when known
    # Q-OBS-D: exp(-sigma d_g) over the known goals (no prior in it)
    d0, d1 = (math.dist((x, y), OPEN["goals"][g]) for g in KNOWN)
    expected = math.exp(-0.3 * d0) / (math.exp(-0.3 * d0) + math.exp(-0.3 * d1))
    assert make_observer("Q-OBS-D", known_goals=KNOWN).cell_table(tables)[cell] == pytest.approx(expected, rel=1e-12)
    # Q-OBS-L: its running sums integrate its own P along each move: (A, B) = the integrals of
    # P and u P over the segment, here by Simpson's rule on the formula above
    up_right = 5
    end = lattice.point(lattice.cell(int(lattice.transitions[cell, up_right])))
    u = np.linspace(0.0, 1.0, 2001)
    along = np.array([_p_target(x + t * (end[0] - x), y + t * (end[1] - y)) for t in u])
    simpson = np.ones_like(u)
    simpson[1:-1:2], simpson[2:-1:2] = 4.0, 2.0
    a, b = (float(np.sum(simpson * f) / (3 * (len(u) - 1))) for f in (along, u * along))
    assert tables.segment_integrals(KNOWN)[cell, up_right] == pytest.approx([a, b], rel=1e-9)
    assert not np.allclose(tables.segment_integrals(None)[cell, up_right], [a, b])


@pytest.mark.parametrize("algorithm", ["Q-OBS-D", "Q-OBS-P", "Q-OBS-L"])
def test_a_learner_whose_observer_knows_some_goals_learns_as_on_the_plane_it_sees(algorithm):
    plane = Plane.from_dict(WALLED)
    full, seen = lattice_of(plane, 1.0), lattice_of(plane.known(KNOWN), 1.0)
    params = LearningParameters(shaping="cost")

    def trained(lattice, known):
        observer = make_observer(algorithm, known_goals=known)
        return train_sessions([SessionSpec(lattice, observer, seed=3, run=r, episodes=12, params=params)
                               for r in range(2)]).q  # fmt: skip

    knowing = trained(full, KNOWN)
    assert np.array_equal(knowing, trained(seen, None))  # the other goals change nothing but O-hat
    assert not np.array_equal(knowing, trained(full, None))


def test_q_obs_l_sessions_of_several_known_sets_in_one_batch_are_each_alone():
    lattice = lattice_of(Plane.from_dict(WALLED), 1.0)
    specs = [SessionSpec(lattice, make_observer("Q-OBS-L", known_goals=known), seed=5, run=0, episodes=8,
                         params=LearningParameters(shaping="cost")) for known in (KNOWN, None, (0, 2))]  # fmt: skip
    together = train_sessions(specs).q
    for i, spec in enumerate(specs):
        assert np.array_equal(together[i], train_sessions([spec]).q[0])


def test_simulate_on_a_plane_takes_known_goals(cli, tmp_path):
    path = tmp_path / "walled.json"
    path.write_text(json.dumps(WALLED))
    args = ["simulate", "--env-file", str(path), "--resolution", "1", "--algorithm", "Q-OBS-P", "Q-OBS-L",
            "--sessions", "4", "--episodes", "15", "--json"]  # fmt: skip
    runs = {}
    for name, extra in (("partial", ["--known-goals", "0,1"]), ("full", []), ("every", ["--known-goals", "0,1,2"])):
        results = json.loads(cli(*args, *extra, "--out", str(tmp_path / name)).stdout)["results"]
        with open(tmp_path / name / "sessions.csv") as f:
            runs[name] = (results, [row["trajectory"] for row in csv.DictReader(f)])
    assert runs["every"] == runs["full"]  # knowing every goal is the paper's observer
    results, trajectories = runs["partial"]
    assert [r["algorithm"] for r in results] == ["Q-OBS-P", "Q-OBS-L"]
    # on a lattice the observer learners' default form is policy, as on a grid (benchmarks/plane_shaping.py)
    assert [r["shaping"] for r in results] == ["policy", "policy"]
    assert trajectories != runs["full"][1]  # goal 2 unknown: other feedback, other learning
    refused = cli(*args, "--known-goals", "1,2", check=False)
    assert refused.returncode == 2 and "--known-goals: must include the target" in refused.stderr
