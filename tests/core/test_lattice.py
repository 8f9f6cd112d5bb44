"""The lattice of a plane (legibility/lattice.py): its cells and moves, and the fast scorer held
to the plane's own quadrature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from legibility.environment import InvalidEnvironment
from legibility.inference import segment_legibility, segment_sums
from legibility.lattice import MAX_LATTICE_CELLS, Lattice, lattice_of
from legibility.plane import Plane, PlanePath

WORKED = {"kind": "plane", "name": "worked", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]]}
SQUARE = [[4, 3], [6, 3], [6, 5], [4, 5]]
SMALL = [[1, 6], [2, 6], [2, 7], [1, 7]]


def obstacles_plane(**changes: object) -> Plane:
    return Plane.from_dict({**WORKED, "name": "obstacles", "obstacles": [SQUARE, SMALL], **changes})


def random_walk(lattice: Lattice, rng: np.random.Generator, steps: int) -> list[int]:
    """A lattice path that moves at every step (a random action among those that move)."""
    cells = [lattice.start_index]
    for _ in range(steps):
        here = cells[-1]
        moving = np.flatnonzero(lattice.transitions[here] != here)
        cells.append(int(lattice.transitions[here, rng.choice(moving)]))
    return cells


def test_the_start_is_a_cell_centre_and_goals_are_their_nearest_cells():
    lattice = lattice_of(obstacles_plane(), 1.0)
    assert lattice.point(lattice.start) == (5.0, 0.5)
    # centres at x = 0..10 (11 columns), y = 0.5..9.5 (10 rows); row 0 at the top
    assert (lattice.rows, lattice.cols) == (10, 11)
    assert [lattice.point(g) for g in lattice.goals] == [(3.0, 8.5), (7.0, 8.5)]  # y = 8: a tie goes up


def test_cells_whose_centre_is_inside_an_obstacle_are_walls_and_moves_that_cross_one_stay():
    lattice = lattice_of(obstacles_plane(), 1.0)
    # the square [4, 6] x [3, 5] holds the centre (5, 3.5) and (5, 4.5) in its interior; centres on its
    # edge (x = 4 or 6) are outside (a path may slide along an edge)
    inside = {lattice.point(c) for c in lattice.walls}
    assert inside == {(5.0, 3.5), (5.0, 4.5)}
    below = lattice.nearest_cell((5.0, 2.5))
    here = lattice.index(below)
    assert lattice.transitions[here, 0] == here  # up: into the square's cell, blocked
    # up-left from (5, 2.5) to (4, 3.5), on the square's edge, cuts its corner: blocked
    assert lattice.transitions[here, 4] == here
    # up-right from (3, 2.5) to the same (4, 3.5) only touches it there: allowed
    left = lattice.index(lattice.nearest_cell((3.0, 2.5)))
    assert lattice.point(lattice.cell(lattice.transitions[left, 5])) == (4.0, 3.5)
    # from (4, 3.5) right-up would end in (5, 4.5), a wall; up to (4, 4.5) slides along the edge
    edge = lattice.index(lattice.nearest_cell((4.0, 3.5)))
    assert lattice.point(lattice.cell(lattice.transitions[edge, 0])) == (4.0, 4.5)
    assert lattice.transitions[edge, 5] == edge
    # a diagonal move is sqrt(2) steps long, a straight one 1, a blocked one 0
    assert lattice.durations[left, 5] == math.sqrt(2.0)
    assert lattice.durations[here, 2] == 1.0
    assert lattice.durations[here, 0] == lattice.durations[here, 4] == 0.0


def test_the_lattice_values_are_the_planes_at_the_centres():
    plane = obstacles_plane()
    lattice = lattice_of(plane, 0.5)
    free = np.flatnonzero(lattice.reachable)
    np.testing.assert_array_equal(lattice.goal_distances[free], plane.goal_values(lattice.centres[free]))
    assert (lattice.goal_distances[~lattice.reachable] == -1).all()


def test_the_fast_scorer_gives_the_planes_legibility_on_random_lattice_paths():
    """What it mirrors: Plane.legibility (adaptive quadrature per segment, combine_segments) of the
    polyline through the centres; the fast scorer adds per-edge integrals computed once."""
    plane = obstacles_plane()
    rng = np.random.default_rng(7)
    for resolution in (1.0, 1.25):
        lattice = lattice_of(plane, resolution)
        for steps in (1, 2, 7, 25):
            cells = random_walk(lattice, rng, steps)
            expected = plane.legibility(PlanePath(points=tuple(map(tuple, lattice.points(cells)))))
            assert abs(lattice.path_legibility(cells) - expected) <= 1e-9


def test_running_sums_give_every_prefix_its_own_legibility():
    plane = obstacles_plane()
    lattice = lattice_of(plane, 1.0)
    cells = random_walk(lattice, np.random.default_rng(3), 12)
    actions = lattice.actions_of(np.array(cells))
    time = s0 = s1 = 0.0
    for k, (s, a) in enumerate(zip(cells[:-1], actions, strict=True), start=1):
        time, s0, s1 = segment_sums(time, s0, s1, duration=lattice.durations[s, a], integrals=lattice.edge_integrals[s, a])
        prefix = PlanePath(points=tuple(map(tuple, lattice.points(cells[: k + 1]))))
        assert abs(segment_legibility(time, s0, s1) - plane.legibility(prefix)) <= 1e-9
        assert time == pytest.approx(prefix.length)
    assert segment_legibility(0.0, 0.0, 0.0) == 1.0  # a prefix that has not moved


@pytest.mark.parametrize(
    ("obstacles", "resolution", "rule"),
    [
        ([SQUARE], 0, "expected a positive number"),
        ([SQUARE], -1.0, "expected a positive number"),
        ([SQUARE], 0.05, f"more than {MAX_LATTICE_CELLS}"),
        ([], 6.0, "goals[1] [7.0, 8.0] falls in the same lattice cell as goals[0] at resolution 6"),
        ([SQUARE], 6.0, "goals[0] [3.0, 8.0]: its lattice cell is blocked or out of reach at resolution 6"),  # up is through the square
        ([], 20.0, "falls in the same lattice cell as the start at resolution 20"),
    ],
)
def test_a_resolution_that_makes_no_usable_lattice_is_refused_by_name(obstacles, resolution, rule):
    with pytest.raises(InvalidEnvironment) as info:
        Lattice.build(obstacles_plane(obstacles=obstacles), resolution)
    assert info.value.field == "resolution"
    assert rule in info.value.message


@pytest.mark.parametrize("resolution", [0.05, 0.1, 0.02])
def test_a_too_fine_resolution_names_a_coarser_one_that_passes(resolution):
    plane = obstacles_plane(obstacles=[SQUARE])
    with pytest.raises(InvalidEnvironment) as info:
        Lattice.build(plane, resolution)
    suggested = float(info.value.message.rsplit("e.g. ", 1)[1])
    assert suggested > resolution and Lattice.build(plane, suggested).n_cells <= MAX_LATTICE_CELLS
    # and it is about the finest that passes: 10 % finer is refused
    with pytest.raises(InvalidEnvironment):
        Lattice.build(plane, suggested / 1.1)


def test_the_lattice_frontier_is_the_best_of_every_path_of_its_mix_of_moves():
    """Against brute force: every lattice path of each mix (straight, diagonal) that first reaches
    the target at its end, on a small plane with an obstacle."""
    from legibility.lattice import lattice_frontier, move_counts

    plane = Plane.from_dict({"kind": "plane", "name": "tiny", "width": 4, "height": 4, "start": [2, 0.5],
                             "goals": [[1, 3], [3, 3]], "obstacles": [[[1.6, 1.4], [2.4, 1.4], [2.4, 1.8], [1.6, 1.8]]]})  # fmt: skip
    lattice = lattice_of(plane, 1.0)
    assert lattice.walls == {(2, 2)}

    def best_by_enumeration(straight: int, diagonal: int) -> float:
        best = -1.0
        stack = [([lattice.start_index], straight, diagonal)]
        while stack:
            cells, a, b = stack.pop()
            if cells[-1] == lattice.target_index:
                if a == b == 0:
                    best = max(best, lattice.path_legibility(cells))
                continue
            for action in range(8):
                nxt = int(lattice.transitions[cells[-1], action])
                if nxt != cells[-1] and (a if action < 4 else b) > 0:
                    stack.append(([*cells, nxt], a - (action < 4), b - (action >= 4)))
        return best

    points = lattice_frontier(lattice, extra=2)
    assert len(points) >= 4
    for point in points:
        assert move_counts(lattice, point.path) == (point.straight, point.diagonal)
        assert point.path[-1] == lattice.target_index and lattice.target_index not in point.path[:-1]
        assert point.legibility == best_by_enumeration(point.straight, point.diagonal)


def test_q_obs_l_on_a_lattice_tells_each_step_the_planes_legibility_of_its_prefix():
    """What the learners' Q-OBS-L says at every step of training (the numpy engine's running
    sums of segments) is the plane's quadrature of the prefix polyline, stays included."""
    from legibility.engines import SessionSpec, train_sessions
    from legibility.observers import LegibilityObserver, Prefixes
    from legibility.parameters import LearningParameters

    told: list[float] = []

    class Recording(LegibilityObserver):
        def feedback(self, prefixes: Prefixes) -> np.ndarray:
            result = super().feedback(prefixes)
            told.extend(result.tolist())
            return result

    plane = obstacles_plane()
    lattice = lattice_of(plane, 1.0)
    spec = SessionSpec(lattice, Recording(), 5, 0, 1, LearningParameters(max_steps=12, epsilon=0.5))
    result = train_sessions([spec], record=True)
    assert result.trajectories is not None
    cells = result.trajectories[0][0]
    assert len(told) == len(cells) - 1 == 12
    assert len(set(cells.tolist())) < len(cells)  # it went back or stayed somewhere: a real prefix test
    for k, o_hat in enumerate(told, start=1):
        prefix = PlanePath(points=tuple(map(tuple, lattice.points(cells[: k + 1]))))
        assert abs(o_hat - plane.legibility(prefix)) <= 1e-9


def test_q_obs_p_on_a_lattice_is_the_planes_goal_inference_at_the_centres():
    """With the plane's own rationality and a prior that rules a goal out: the learners' table is
    the plane's P(g | S -> Q) at each reachable centre, to the bit."""
    from legibility.inference import goal_probability_table

    plane = obstacles_plane(rationality=2.5, goals=[[3, 8], [7, 8], [1, 9]], prior=[0.5, 0.5, 0.0])
    lattice = lattice_of(plane, 1.0)
    free = np.flatnonzero(lattice.reachable)
    table = goal_probability_table(lattice)
    np.testing.assert_array_equal(table[free], plane.probabilities_at(lattice.centres[free]))
    assert (table[free, 2] == 0.0).all()
    assert np.isnan(table[~lattice.reachable]).all()
