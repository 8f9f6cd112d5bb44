"""The learners, the frontier and partial goal knowledge on a plane, as a user runs them
(`legibility simulate`, `frontier`, `score --known-goals` on a plane file; docs/plane.md)."""

from __future__ import annotations

import csv
import json
import math

import pytest

WORKED = {"kind": "plane", "name": "worked", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]]}
SQUARE = [[4, 3], [6, 3], [6, 5], [4, 5]]
#: A small plane (a 9 x 9 lattice at resolution 1), so that every edge's integrals are quick.
SMALL = {"kind": "plane", "name": "small", "width": 8, "height": 8.5, "start": [4, 0.5], "goals": [[2, 6.5], [6, 6.5]],
         "obstacles": [[[3.5, 3], [4.5, 3], [4.5, 4], [3.5, 4]]]}  # fmt: skip


@pytest.fixture
def small(tmp_path):
    path = tmp_path / "small.json"
    path.write_text(json.dumps(SMALL))
    return str(path)


def score(cli, env_file, points, *extra):
    return json.loads(cli("score", "--env-file", env_file, "--path", json.dumps(points), "--json", *extra).stdout)


def test_simulate_on_a_plane_learns_on_its_lattice_and_says_its_resolution(cli, small, tmp_path):
    out = tmp_path / "out"
    data = json.loads(
        cli("simulate", "--env-file", small, "--resolution", "1", "--sessions", "6", "--episodes", "40",
            "--json", "--out", str(out)).stdout
    )  # fmt: skip
    assert data["lattices"] == {"small": {"resolution": 1.0, "rows": 9, "cols": 9}}
    assert json.loads((out / "summary.json").read_text())["lattices"] == data["lattices"]
    assert [r["algorithm"] for r in data["results"]] == ["Q-L", "Q-OBS-D", "Q-OBS-P", "Q-OBS-L"]
    assert all(r["sessions"] == 6 for r in data["results"])
    assert sum(r["successes"] for r in data["results"]) > 0
    rows = [r for r in csv.DictReader((out / "sessions.csv").open()) if r["reached"] == "True"]
    assert rows
    for row in rows[:: max(1, len(rows) // 4)]:
        # a learned trajectory is a path of the plane: `score` takes it, and the plane's quadrature
        # gives the lambda the learners' fast scorer gave it (and its length)
        points = json.loads(row["trajectory"])
        scored = score(cli, small, points)
        assert abs(scored["legibility"] - float(row["legibility"])) <= 1e-9
        assert scored["length"] == pytest.approx(float(row["trajectory_length"]), abs=1e-9)
        assert float(row["frontier_legibility"]) >= float(row["legibility"]) - 1e-12
        assert float(row["shortest_length"]) <= float(row["trajectory_length"]) + 1e-9


def test_simulate_on_a_plane_prints_the_lattice_it_learned_on(cli, small):
    text = cli("simulate", "--env-file", small, "--sessions", "2", "--episodes", "5", "--algorithm", "Q-OBS-P").stdout
    # the default resolution: the longer side over 16, h = 8.5 / 16; centres from the start at
    # x = 4 +- 7 h (15 columns) and y = 0.5 + 0..15 h (16 rows)
    assert "small: a plane, learned on its lattice of resolution 0.53125 (16 x 15 cells, 8 moves)" in text


def test_the_same_seed_learns_the_same_trajectories_on_a_plane(cli, small):
    args = ("simulate", "--env-file", small, "--resolution", "1", "--sessions", "3", "--episodes", "20",
            "--algorithm", "Q-OBS-L", "--json")  # fmt: skip
    assert json.loads(cli(*args).stdout) == json.loads(cli(*args).stdout)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--resolution", "0"), "--resolution: expected a positive number"),
        (("--resolution", "0.01"), "--resolution: 0.01 gives"),
        # 8,366 cells (within 10,000), but 8,366 x (4 corners + 2 goals + 4)^2 to prepare
        (("--resolution", "0.09"), "--resolution: 0.09 gives 8366 cells; with 4 corners and 2 goals that is 8366 x "
         "(6 + 4)^2 = 836,600 units of preparation, more than 800,000 (some seconds): use a coarser one, e.g. 0.094"),
        (("--engine", "compiled"), "a plane's lattice runs on numpy"),
        (("--figures", "figs"), "--figures: grids only so far"),
    ],
)
def test_simulate_refuses_what_a_plane_cannot_do_by_name(cli, small, extra, message):
    resolution = () if extra[0] == "--resolution" else ("--resolution", "1")
    proc = cli("simulate", "--env-file", small, "--sessions", "1", "--episodes", "1", *resolution, *extra, check=False)
    assert proc.returncode == 2
    assert message in proc.stderr


def test_a_grid_beside_a_plane_learns_what_it_learns_alone(cli, small):
    args = ("--sessions", "3", "--episodes", "15", "--algorithm", "Q-OBS-L", "Q-OBS-P", "--json")
    both = json.loads(cli("simulate", "--env", "env1", "--env-file", small, "--resolution", "1", *args).stdout)
    alone = json.loads(cli("simulate", "--env", "env1", *args).stdout)
    assert [r for r in both["results"] if r["env"] == "env1"] == alone["results"]
    assert {r["env"] for r in both["results"]} == {"env1", "small"} and list(both["lattices"]) == ["small"]


def test_resolution_is_refused_where_there_is_no_plane(cli):
    proc = cli("simulate", "--env", "env1", "--sessions", "1", "--episodes", "1", "--resolution", "1", check=False)
    assert proc.returncode == 2 and "--resolution" in proc.stderr and "grid" in proc.stderr


def test_frontier_on_a_plane_gives_the_best_lattice_path_of_each_length(cli, small):
    data = json.loads(cli("frontier", "--env-file", small, "--resolution", "1", "--extra", "2", "--json").stdout)
    assert data["lattice"] == {"resolution": 1.0, "rows": 9, "cols": 9}
    points = data["frontier"]
    lengths = [p["length"] for p in points]
    assert lengths == sorted(lengths) and lengths[-1] <= lengths[0] + 2 + 1e-9
    for p in points:
        assert p["length"] == pytest.approx(p["straight"] + math.sqrt(2) * p["diagonal"])
        assert p["steps"] == len(p["path"]) - 1
        scored = score(cli, small, p["path"])  # a clear path of the plane, to the target's cell
        assert abs(scored["legibility"] - p["legibility"]) <= 1e-9
        assert scored["length"] == pytest.approx(p["length"])
    # the shortest has the most direct path: nothing is shorter, and longer paths can read better
    assert max(p["legibility"] for p in points) > points[0]["legibility"]
    text = cli("frontier", "--env-file", small, "--resolution", "1", "--extra", "0").stdout
    assert "resolution 1, 9 x 9 cells" in text
    proc = cli("frontier", "--env-file", small, "--extra", "21", check=False)
    assert proc.returncode == 2 and "--extra: on a plane's lattice at most 20" in proc.stderr


# --------------------------------------------------------- score --known-goals on a plane
#: Three goals level with the start or above it; the target straight above (prior 1/2, 1/4, 1/4).
THREE = {"kind": "plane", "name": "three", "width": 10, "height": 10, "start": [5, 1],
         "goals": [[5, 5], [1, 1], [9, 1]], "prior": [0.5, 0.25, 0.25]}  # fmt: skip


def simpson(f, n=2000):
    """int_0^1 f(u) du by composite Simpson's rule (n even): the test's own quadrature."""
    h = 1.0 / n
    return h / 3 * (f(0.0) + f(1.0) + sum((4 if i % 2 else 2) * f(i * h) for i in range(1, n)))


def target_probability(u, *, known_left_only):
    """P(target | S -> (5, 1 + u)) by hand: V_target falls by u; V of the goal at (1, 1) (and of
    the one at (9, 1)) rises by sqrt(16 + u^2) - 4; the prior restricted to the known goals and
    renormalised: (1/2, 1/4) -> (2/3, 1/3), or all three (1/2, 1/4, 1/4)."""
    side = math.exp(-(math.sqrt(16 + u * u) - 4))
    if known_left_only:
        return (2 / 3) * math.exp(u) / ((2 / 3) * math.exp(u) + (1 / 3) * side)
    return 0.5 * math.exp(u) / (0.5 * math.exp(u) + 0.25 * side + 0.25 * side)


def test_score_on_a_plane_for_an_observer_who_knows_some_goals(cli, tmp_path):
    env_file = tmp_path / "three.json"
    env_file.write_text(json.dumps(THREE))
    path = [[5, 1], [5, 2]]
    known = score(cli, str(env_file), path, "--known-goals", "0,1")
    assert known["known_goals"] == [0, 1]
    assert known["target_probability"] == pytest.approx([2 / 3, target_probability(1.0, known_left_only=True)], abs=1e-12)
    # lambda of a path of duration 1: 2 int_0^1 P(u) (1 - u) du
    by_hand = 2 * simpson(lambda u: target_probability(u, known_left_only=True) * (1 - u))
    assert abs(known["legibility"] - by_hand) <= 1e-9
    assert [row[2] for row in known["goal_probabilities"]] == [0.0, 0.0]  # a goal it does not know
    assert [sum(row) for row in known["goal_probabilities"]] == pytest.approx([1.0, 1.0])
    everyone = score(cli, str(env_file), path)
    assert abs(everyone["legibility"] - 2 * simpson(lambda u: target_probability(u, known_left_only=False) * (1 - u))) <= 1e-9
    assert known["legibility"] != pytest.approx(everyone["legibility"], abs=1e-3)
    assert score(cli, str(env_file), path, "--known-goals", "0,1,2")["legibility"] == everyone["legibility"]


@pytest.mark.parametrize(("goals", "message"), [("1,2", "must include the target"), ("0,5", "5 is not a goal index")])
def test_known_goals_on_a_plane_are_refused_by_name(cli, tmp_path, goals, message):
    env_file = tmp_path / "three.json"
    env_file.write_text(json.dumps(THREE))
    proc = cli("score", "--env-file", str(env_file), "--path", "[[5, 1], [5, 2]]", "--known-goals", goals, check=False)
    assert proc.returncode == 2 and "--known-goals" in proc.stderr and message in proc.stderr


def test_plan_runs_both_strategies_on_a_plane(cli, small):
    data = json.loads(
        cli("plan", "--env-file", small, "--resolution", "1", "--runs", "6", "--episodes", "30", "--budget", "60",
            "--round-guesses", "20", "--seed", "3", "--every-step-budgets", "60", "600", "--json").stdout
    )  # fmt: skip
    assert data["lattice"] == {"resolution": 1.0, "rows": 9, "cols": 9}
    learned, every = data["strategies"]
    assert learned["strategy"] == "learned" and every["strategy"] == "every-step"
    guesses = [p["guesses"] for p in learned["curve"]]
    assert guesses[0] == 0 and guesses[-1] == 60 and guesses == sorted(guesses)  # the whole budget, in rounds
    assert all(0 <= p["success_rate"] <= 1 for p in learned["curve"])
    # the per-step strategy on the server's step-by-step learner, on the lattice: one point per budget,
    # each run asking at most budget // runs guesses (fewer when its readable prefixes run out)
    spent = [p["guesses"] for p in every["curve"]]
    assert spent[0] == 0 and len(spent) == 3 and 0 < spent[1] <= 60 and spent[1] <= spent[2] <= 600
    assert all(0 <= p["success_rate"] <= 1 for p in every["curve"])


def test_simulate_shapes_the_policy_on_a_plane_as_the_servers_learner_does(cli, small, tmp_path):
    """`--shaping policy` on a plane: Advise over the lattice's 8 moves, each session's greedy
    trajectory the one the server's step-by-step learner learns with the same seed and run."""
    from legibility.lattice import lattice_of
    from legibility.learner import StepLearner
    from legibility.observers import make_observer
    from legibility.parameters import LearningParameters, Shaping
    from legibility.plane import Plane

    out = tmp_path / "out"
    data = json.loads(
        cli("simulate", "--env-file", small, "--resolution", "1", "--sessions", "3", "--episodes", "40",
            "--algorithm", "Q-OBS-L", "--shaping", "policy", "--seed", "4", "--json", "--out", str(out)).stdout
    )  # fmt: skip
    [result] = data["results"]
    assert result["shaping"] == "policy" and result["sessions"] == 3 and result["successes"] >= 1
    rows = list(csv.DictReader((out / "sessions.csv").open()))
    env = lattice_of(Plane.from_dict(SMALL), 1.0)
    model = make_observer("Q-OBS-L")
    for row in rows:
        assert row["shaping"] == "policy"
        learner = StepLearner(env, seed=4, run=int(row["session"]), episodes=40,
                              params=LearningParameters(shaping=Shaping.POLICY))  # fmt: skip
        while not learner.done:
            learner.advance_with_model(model, max_steps=500)
        learned = env.points([env.index(cell) for cell in learner.greedy().cells])
        assert json.loads(row["trajectory"]) == learned
        assert int(row["steps_trained"]) == learner.steps_trained
        if row["reached"] == "True":
            assert float(row["frontier_legibility"]) >= float(row["legibility"]) - 1e-12
