"""What a judgement study asks of a workspace, on a plane and on a grid: prefixes at fractions of a
path's duration, the stop-mode playback, the observers' utilities, the model's P(target) at a
fraction; and the trajectory files researchers bring."""

from __future__ import annotations

import math

import numpy as np
import pytest

from legibility.environment import PRESETS
from legibility.inference import softmax
from legibility.plane import Plane
from legibility.trajectory_files import TrajectoryFileError, read_trajectories
from legibility.workspace import GridWorkspace, cached_workspace, target_probability_at

WORKED = {"kind": "plane", "name": "worked", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]]}


@pytest.fixture(scope="module")
def plane() -> Plane:
    return Plane.from_dict(WORKED)


def test_a_prefix_ends_at_its_fraction_of_the_length_or_of_the_time(plane):
    path = plane.read_path([[5, 0.5], [5, 3], [3, 8]])  # 2.5 then sqrt(29) = 5.385 long
    (f, prefix), = plane.prefixes(path, [0.25])
    assert f == 0.25 and prefix.length == pytest.approx(0.25 * path.length)
    assert prefix.points[:1] == ((5.0, 0.5),) and prefix.points[1] == pytest.approx((5, 0.5 + 0.25 * path.length))
    assert plane.prefix(path, 1.0) == path and plane.prefix(path, 0.0).points == ((5.0, 0.5),)
    # a prefix ending on a corner keeps the corner once
    at_corner = plane.prefix(path, 2.5 / path.length)
    assert len(at_corner.points) == 2 and at_corner.points[1] == pytest.approx((5, 3))
    timed = plane.read_path([[5, 0.5, 0], [5, 3, 4], [3, 8, 5]])  # slow, then fast
    half = plane.prefix(timed, 0.5)  # 2.5 s of 5: 5/8 of the way up the first leg (4 s)
    assert half.points[1] == pytest.approx((5, 0.5 + 2.5 * 5 / 8)) and half.times == pytest.approx((0, 2.5))
    assert plane.duration(timed) == 5.0 and plane.duration(path) == pytest.approx(2.5 + math.sqrt(29))


def test_a_stop_playback_ends_on_the_edge_of_the_goal_it_ends_on(plane):
    path = plane.read_path([[5, 0.5], [3, 8]])
    played = plane.played(path)
    assert played.points[0] == (5.0, 0.5) and math.dist(played.points[-1], (3, 8)) == pytest.approx(plane.goal_radius)
    assert plane.goal_radius == pytest.approx(0.45)
    elsewhere = plane.read_path([[5, 0.5], [5, 5]])
    assert plane.played(elsewhere) == elsewhere  # it names no goal: played whole


def test_the_observers_utilities_give_the_plane_s_goal_inference(plane):
    path = plane.read_path([[5, 0.5], [4, 4]])
    belief = softmax(plane.goal_utilities(path, "Q-OBS-P"), 1.0)
    assert belief == pytest.approx(plane.goal_probabilities(path)[-1])
    distances = plane.goal_values(np.array([[4.0, 4.0]]))[0]
    assert plane.goal_utilities(path, "Q-OBS-D", sigma=0.5) == pytest.approx(-0.5 * distances)
    assert target_probability_at(plane, plane.read_path([[5, 0.5], [3, 8]]), 1.0) == pytest.approx(0.9820137900379085)
    with pytest.raises(ValueError, match="Q-OBS-L"):
        plane.goal_utilities(path, "Q-OBS-L")


def test_grids_answer_with_their_own_steps():
    env = PRESETS["env1"]
    grid = GridWorkspace(env)
    path = grid.read_path([[8, 4], [7, 4], [6, 4], [5, 4], [4, 4], [3, 4], [2, 4], [2, 5], [2, 6], [2, 7]])
    # the rounding a grid judgement study always had: at least one step, each length once
    assert grid.prefixes(path, [0.05, 0.1, 0.5, 0.51]) == [(1 / 9, path[:2]), (4 / 9, path[:5]), (5 / 9, path[:6])]
    assert grid.played(path) == path[:-1] and grid.duration(path) == 9.0
    assert target_probability_at(grid, path, 3 / 9) == grid.goal_probabilities(path[:4])[-1, 0]
    assert cached_workspace("env1") == grid and cached_workspace({**env.to_dict(), "kind": "grid"}).env == env


def test_trajectory_files_in_json_and_csv():
    assert read_trajectories("x,y,t\n5,0.5,0\n3,8,4.5\n\n", name="runs/left.csv") == [
        {"label": "left", "path": [[5, 0.5, 0], [3, 8, 4.5]]}
    ]
    two = read_trajectories("trajectory,y,x\nA,0.5,5\nB,0.5,5\nA,8,3\n", name="two.csv")
    assert two == [{"label": "A", "path": [[5, 0.5], [3, 8]]}, {"label": "B", "path": [[5, 0.5]]}]
    assert read_trajectories('{"label": "mine", "path": [{"x": 5, "y": 0.5}, {"x": 3, "y": 8, "t": 2}]}', name="a.json") == [
        {"label": "mine", "path": [[5, 0.5], [3, 8, 2]]}
    ]
    for text, name, message in [
        ("x,y\n5,0.5\n3\n", "short.csv", "short.csv: row 3: expected 2 values, got 1"),
        ("x,y,speed\n", "head.csv", "head.csv: row 1: the header names the columns x, y"),
        ("x,y\n5,nan\n", "nan.csv", "nan.csv: row 2: y: expected a finite number"),
        ("[[5, 0.5], [3]]", "p.json", "p.json: path[1]: expected [x, y] or [x, y, t]"),
        ('{"trajectories": []}', "e.json", "e.json: trajectories: expected a non-empty list"),
        ("[[5, 0.5]", "cut.json", "cut.json: not JSON"),
    ]:
        with pytest.raises(TrajectoryFileError, match=message.replace("[", r"\[").replace("]", r"\]")):
            read_trajectories(text, name=name)
