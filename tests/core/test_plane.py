"""The plane workspace (docs/plane.md): its validation, V_g, goal inference, legibility by
quadrature, timed paths and the optimiser against its plain baseline."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest

from legibility.environment import PRESETS, IllegalPath, InvalidEnvironment
from legibility.inference import goal_probabilities, legibility, softmax
from legibility.lattice import lattice_of
from legibility.plane import MAX_CORNERS, MAX_GOALS, MAX_OBSTACLES, Plane, PlanePath
from legibility.plane_optimise import initial_waypoints, most_legible_path, optimise_waypoints
from legibility.workspace import GridWorkspace, load_workspace

#: The worked example of docs/plane.md: two goals above the start, the left one the target.
WORKED = {
    "kind": "plane",
    "name": "worked",
    "width": 10,
    "height": 10,
    "start": [5, 0.5],
    "goals": [[3, 8], [7, 8]],
}
#: The same with a square in front of the start.
SQUARE = [[4, 3], [6, 3], [6, 5], [4, 5]]
WORKED_OBSTACLE = {**WORKED, "name": "worked-obstacle", "obstacles": [SQUARE]}
#: A U open at the top and a lid overlapping its arms: the notch inside is walled in (obstacles
#: that only touch leave a way through, since a path may slide along an edge).
U_SHAPE = [[6, 6], [9, 6], [9, 9], [8, 9], [8, 7], [7, 7], [7, 9], [6, 9]]
U_LID = [[6.5, 8.5], [8.5, 8.5], [8.5, 9.5], [6.5, 9.5]]


def plane(**changes: object) -> Plane:
    data = copy.deepcopy(WORKED)
    data.update(changes)
    workspace = load_workspace(data)
    assert isinstance(workspace, Plane)
    return workspace


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("changes", "field", "rule"),
    [
        ({"start": [11, 1]}, "start", "outside the rectangle"),
        ({"start": [5, 4], "obstacles": [SQUARE]}, "start", "inside obstacles[0]"),
        ({"goals": [[3, 8], [7, -1]]}, "goals[1]", "outside the rectangle"),
        ({"goals": [[3, 8], [5, 4]], "obstacles": [SQUARE]}, "goals[1]", "inside obstacles[0]"),
        ({"obstacles": [[[1, 1], [3, 3], [3, 1], [1, 3]]]}, "obstacles[0]", "Self-intersection"),
        ({"obstacles": [[[1, 1], [3, 3]]]}, "obstacles[0]", "at least 3 corners"),
        ({"obstacles": [[[1, 1], [12, 1], [1, 3]]]}, "obstacles[0]", "outside the rectangle"),
        ({"prior": [0.7, -0.3]}, "prior", "not negative"),
        ({"prior": [0.5, 0.4]}, "prior", "sum to 1"),
        ({"prior": [1.0]}, "prior", "one per goal"),
        ({"goals": [[i + 1, 9] for i in range(MAX_GOALS + 1)]}, "goals", f"1 to {MAX_GOALS} goals"),
        (
            {
                "obstacles": [
                    [[0.1 * i, 9], [0.1 * i + 0.05, 9], [0.1 * i, 9.05]] for i in range(MAX_OBSTACLES + 1)
                ]
            },
            "obstacles",
            f"at most {MAX_OBSTACLES} obstacles",
        ),
        (
            {
                "obstacles": [
                    [[9 + 0.5 * math.cos(a), 9 + 0.5 * math.sin(a)] for a in np.linspace(0, 6.28, 514)[:-1]]
                ]
            },
            "obstacles",
            f"at most {MAX_CORNERS} corners",
        ),
        ({"target": 2}, "target", "not a goal index"),
        ({"goals": [[3, 8], [3, 8]]}, "goals[1]", "duplicate of goals[0]"),
        (
            {"goals": [[3, 8], [7.5, 8]], "obstacles": [U_SHAPE, U_LID]},
            "goals[1]",
            "unreachable from the start",
        ),
        ({"goals": [[5, 0.5], [3, 8]]}, "goals[0]", "cannot be the start"),
        ({"rationality": 0}, "rationality", "positive"),
        ({"width": -1}, "width", "positive"),
        ({"walls": []}, "walls", "unknown field"),
        ({"kind": "sphere"}, "kind", "expected one of"),
    ],
)
def test_bad_planes_are_refused_naming_the_field_and_the_rule(changes, field, rule):
    with pytest.raises(InvalidEnvironment) as refused:
        plane(**changes)
    assert refused.value.field == field
    assert rule in refused.value.message


def test_without_kind_a_file_is_a_grid_with_the_grids_own_numbers():
    env = PRESETS["env5"]
    workspace = load_workspace(env.to_dict())
    assert isinstance(workspace, GridWorkspace) and workspace.env == env
    path = [(r, 4) for r in range(8, 0, -1)]
    assert workspace.legibility(path) == legibility(env, path)  # bit for bit: the grid's own code
    assert np.array_equal(workspace.goal_probabilities(path), goal_probabilities(env, path))


# --------------------------------------------------------------------- V_g
def test_values_go_round_an_obstacle_by_its_corners():
    # Q below a square, g above it: around a corner, up its side, on to g
    square = load_workspace(
        {
            **WORKED,
            "start": [5, 1],
            "goals": [[5, 9], [1, 9]],
            "obstacles": [[[4, 4], [6, 4], [6, 6], [4, 6]]],
        }
    )
    assert isinstance(square, Plane)
    values = square.goal_values(np.array([[5.0, 1.0], [5.0, 7.0], [4.5, 3.0]]))
    assert values[0, 0] == pytest.approx(2 * math.sqrt(10) + 2, abs=1e-12)
    assert values[1, 0] == pytest.approx(2.0, abs=1e-12)  # g in sight: straight
    # to the nearer corner (4, 4), up the side to (4, 6), on to g
    assert values[2, 0] == pytest.approx(math.hypot(0.5, 1) + 2 + math.hypot(1, 3), abs=1e-12)
    # sliding along an edge and touching a corner are allowed, crossing the interior is not
    a, b = np.array([[4.0, 2.0], [3.0, 3.0], [3.0, 5.0]]), np.array([[4.0, 8.0], [4.0, 4.0], [7.0, 5.0]])
    assert square.blocked(a, b).tolist() == [-1, -1, 0]


def test_a_point_a_rounding_error_inside_an_edge_still_sees_the_goals():
    """A lattice move along a slanted edge: its points land within rounding of the edge, some a
    hair inside the polygon. They are points of the edge (in sight of the goals, finite values),
    and a segment that really crosses is still refused. Before, every segment from such a point
    crossed, its P was NaN, and the adaptive quadrature of the lattice's edges halved for ever
    (minutes and gigabytes for a 425-cell lattice)."""
    pentagon = [[5, 2], [8, 2], [8.5, 4], [7, 5.5], [5.5, 4.5]]
    plane = load_workspace({**WORKED, "width": 12, "height": 8, "start": [1, 1], "goals": [[11, 7], [6, 7.5], [11, 1.5]],
                            "obstacles": [pentagon]})  # fmt: skip
    assert isinstance(plane, Plane)
    start, end = np.array([8.0, 4.5]), np.array([8.5, 4.0])  # on the edge [8.5, 4] -> [7, 5.5]
    points = start + np.linspace(0, 1, 41)[:, None] * (end - start)
    values = plane.goal_values(points)
    assert np.isfinite(values).all()
    assert np.allclose(plane.probabilities_at(points).sum(axis=1), 1.0)
    assert plane.blocked(points[:-1], points[1:]).tolist() == [-1] * 40
    assert plane.blocked(np.array([[6.0, 1.0]]), np.array([[6.5, 6.0]])).tolist() == [0]  # through it
    lattice = lattice_of(plane, 0.5)
    assert np.isfinite(lattice.edge_integrals).all()


def test_without_obstacles_values_are_distances_and_shortest_path_is_straight():
    workspace = plane()
    q = np.array([[1.0, 2.0]])
    assert workspace.goal_values(q)[0] == pytest.approx([math.hypot(2, 6), math.hypot(6, 6)], abs=1e-12)
    assert workspace.shortest_path().points == ((5.0, 0.5), (3.0, 8.0))


# --------------------------------------------------------------- inference
def test_inference_is_normalised_and_starts_at_the_prior():
    workspace = plane(goals=[[3, 8], [7, 8], [9, 2]], prior=[0.5, 0.3, 0.2], obstacles=[SQUARE])
    points = np.array([[5.0, 0.5], [1.0, 1.0], [9.0, 9.0], [5.0, 6.0]])
    p = workspace.probabilities_at(points)
    assert p.sum(axis=1) == pytest.approx(np.ones(4), abs=1e-15)
    assert p[0] == pytest.approx([0.5, 0.3, 0.2], abs=1e-15)
    # P(g) exp(-a (V_g(Q) - V_g(S))) normalised, by hand at one point
    v = workspace.goal_values(points[1:2])[0] - workspace.start_values
    weights = np.array([0.5, 0.3, 0.2]) * np.exp(-v)
    assert p[1] == pytest.approx(weights / weights.sum(), abs=1e-15)


# -------------------------------------------------------------- legibility
def test_worked_example_straight_to_the_target():
    workspace = plane()
    assert workspace.legibility(workspace.read_path([[5, 0.5], [3, 8]])) == pytest.approx(0.64059, abs=1e-5)
    assert workspace.legibility(PlanePath(points=((5.0, 0.5),))) == 1.0  # a path of length 0


def riemann_legibility(workspace: Plane, path: PlanePath, *, steps: int) -> float:
    """lambda by the midpoint rule in time: the check the quadrature is held to."""
    pts = path.array
    lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    ends = np.concatenate([[0.0], np.cumsum(lengths)])
    total = ends[-1]
    t = (np.arange(steps) + 0.5) * total / steps
    j = np.minimum(np.searchsorted(ends, t, side="right") - 1, len(lengths) - 1)
    x = pts[j] + ((t - ends[j]) / lengths[j])[:, None] * (pts[j + 1] - pts[j])
    p = workspace.probabilities_at(x)[:, workspace.target]
    return float(np.sum(p * (total - t)) * (total / steps) / (total * total / 2))


def test_worked_example_with_an_obstacle_quadrature_and_riemann_sum_agree():
    workspace = load_workspace(WORKED_OBSTACLE)
    assert isinstance(workspace, Plane)
    path = workspace.read_path([[5, 0.5], [3.5, 3], [3, 8]])  # left of the square
    by_quadrature = workspace.legibility(path)
    assert by_quadrature == pytest.approx(0.734992, abs=1e-6)  # docs/plane.md
    assert abs(by_quadrature - riemann_legibility(workspace, path, steps=20_000)) < 1e-6
    # a path that passes the square's corner, where V_g has kinks the quadrature splits at
    corner = workspace.read_path([[5, 0.5], [6, 3], [6, 5], [3, 8]])
    assert abs(workspace.legibility(corner) - riemann_legibility(workspace, corner, steps=20_000)) < 1e-6


def test_a_timed_path_at_constant_speed_is_the_untimed_one_and_dwelling_scores_as_predicted():
    workspace = plane(obstacles=[SQUARE])
    points = [[5, 0.5], [3.5, 3], [3, 8]]
    untimed = workspace.read_path(points)
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(untimed.array, axis=0), axis=1))])
    timed = workspace.read_path(
        [[x, y, t / 2.0] for (x, y), t in zip(points, lengths, strict=True)]
    )  # speed 2
    assert workspace.legibility(timed) == pytest.approx(workspace.legibility(untimed), abs=1e-12)
    # waiting w at the start, then the same path at speed 1: the wait adds P0 (w L + w^2 / 2) to the
    # numerator (P0 = P(g*) at the start, the prior) and T becomes w + L
    w, length, lam = 2.0, untimed.length, workspace.legibility(untimed)
    dwelling = workspace.read_path(
        [[5, 0.5, 0], [5, 0.5, w]]
        + [[x, y, w + t] for (x, y), t in zip(points[1:], lengths[1:], strict=True)]
    )
    predicted = (0.5 * (w * length + w * w / 2) + lam * length * length / 2) / ((w + length) ** 2 / 2)
    assert workspace.legibility(dwelling) == pytest.approx(predicted, abs=1e-9)
    assert predicted < lam  # the observer waits at the prior: less legible


def test_paths_are_refused_at_their_first_bad_point_or_segment():
    workspace = plane(obstacles=[SQUARE])
    with pytest.raises(IllegalPath, match=r"segment 2 \(\[3.5, 3\] -> \[7, 4\]\) crosses obstacle 0"):
        workspace.read_path([[5, 0.5], [3.5, 3], [7, 4]])
    with pytest.raises(IllegalPath, match="leaves the rectangle"):
        workspace.read_path([[5, 0.5], [12, 3]])
    with pytest.raises(IllegalPath, match="starts at the start"):
        workspace.read_path([[5, 1], [3, 8]])
    with pytest.raises(IllegalPath, match="times must start at 0 and increase"):
        workspace.read_path([[5, 0.5, 0], [3, 8, 0]])


# ---------------------------------------------------------------- optimiser
def test_the_optimiser_is_at_least_the_plain_optimiser_and_the_shortest_path():
    workspace = plane()
    result = most_legible_path(workspace, slack=0.2, waypoints=6, seed=0)
    shortest = workspace.shortest_path()
    plain, _ = optimise_waypoints(
        workspace, initial_waypoints(shortest.array, 6), budget=1.2 * shortest.length
    )
    assert plain is not None
    plain_path = PlanePath(points=tuple(map(tuple, np.vstack([[5, 0.5], plain, [3, 8]]))))
    assert result.legibility >= workspace.legibility(plain_path) - 1e-12
    assert result.legibility >= result.shortest_legibility
    assert result.legibility == pytest.approx(0.77, abs=0.01)
    assert result.length <= 1.2 * result.shortest_length
    assert len(result.path.points) == 8


def test_with_no_slack_the_shortest_path_is_returned():
    workspace = plane(obstacles=[SQUARE])
    result = most_legible_path(workspace, slack=0.0, waypoints=3, seed=0, restarts=1)
    assert result.length <= result.shortest_length and result.legibility >= result.shortest_legibility


def test_a_point_from_which_no_goal_is_reached_has_no_posterior_and_no_warning():
    # inside the square every sight line crosses its interior: V is inf for both goals, every
    # logit -inf; softmax gives NaN (as a grid's wall) instead of -inf - -inf's RuntimeWarning
    workspace = plane(obstacles=[SQUARE])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = workspace.probabilities_at(np.array([[5.0, 4.0], [5.0, 0.5], [3.0, 4.0]]))
    assert np.isnan(p[0]).all()
    assert np.isfinite(p[1:]).all() and np.allclose(p[1:].sum(axis=1), 1.0)
    assert p[1] == pytest.approx([0.5, 0.5])  # the start: the prior, as before
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rows = softmax(np.array([[-np.inf, -np.inf], [0.0, -np.inf]]))
    assert np.isnan(rows[0]).all() and rows[1].tolist() == [1.0, 0.0]


def test_what_the_page_draws_carries_no_float_noise():
    plane = Plane.from_dict({"kind": "plane", "name": "odd", "width": 7.3, "height": 6.1, "start": [1.0, 1.0],
                             "goals": [[6.0, 5.0], [1.0, 5.0]], "target": 0})  # fmt: skip
    assert plane.shown()["goal_radius"] == 0.2745  # 0.045 x 6.1 is 0.27449999999999997 in floats
