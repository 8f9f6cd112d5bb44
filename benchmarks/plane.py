"""What a plane costs against a grid, side by side in one run (benchmarks/README.md, "Continuous workspaces").

    python benchmarks/plane.py [--repeat 5]

* scoring a 50-waypoint path on a 10 x 10 plane with 2 obstacles (lambda by adaptive quadrature
  to 1e-6 and P(g*) at every waypoint: what `legibility score` computes), against scoring a
  50-step path on a grid (the paper's env1: a table look-up per cell);
* `legible` with 6 waypoints and 2 obstacles (slack 0.2, 4 restarts: its path has 7 segments),
  against scoring a 7-step path on the grid.

Every figure is the best of ``--repeat`` runs in one thread's CPU time (the machine is shared).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from legibility.environment import Environment
from legibility.inference import goal_probabilities, legibility
from legibility.plane import Plane, PlanePath
from legibility.plane_optimise import most_legible_path

PLANE = Plane.from_dict(
    {
        "kind": "plane",
        "name": "bench",
        "width": 10,
        "height": 10,
        "start": [5, 0.5],
        "goals": [[3, 8], [7, 8]],
        "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]], [[1, 6], [2, 6], [2, 7], [1, 7]]],
    }
)
#: A 26 x 26 grid, start at the bottom middle, two goals: a 50-step path fits in it.
GRID = Environment(name="bench", rows=26, cols=26, start=(25, 12), goals=((0, 0), (0, 25)))


def best(fn: Callable[[], Any], *, repeat: int) -> float:
    """Seconds of one call of ``fn``, the best of ``repeat`` (thread CPU time)."""
    times = []
    for _ in range(repeat):
        start = time.thread_time()
        fn()
        times.append(time.thread_time() - start)
    return min(times)


def plane_path(waypoints: int) -> PlanePath:
    """A clear path of ``waypoints`` segments: left of the first square, on to the target."""
    legs = [
        np.linspace([5, 0.5], [3.5, 3], waypoints // 2 + 1),
        np.linspace([3.5, 3], [3, 8], waypoints - waypoints // 2 + 1)[1:],
    ]
    points = np.vstack(legs)
    return PLANE.read_path(points.tolist())


def grid_path(steps: int) -> list[tuple[int, int]]:
    """``steps`` moves from the start: up 25, left 12, then back and forth along the top row."""
    path = [(25 - r, 12) for r in range(26)] + [(0, 12 - c) for c in range(1, 13)]
    while len(path) < steps + 1:
        path.append((0, 1) if path[-1] == (0, 0) else (0, 0))
    return path[: steps + 1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    path, cells = plane_path(50), grid_path(50)
    assert len(path.points) == 51 and len(cells) == 51
    PLANE.legibility(path)  # the visibility graph and D_g, once per workspace, out of the timing

    def score_plane() -> None:
        PLANE.legibility(path)
        PLANE.goal_probabilities(path)

    def score_grid(steps: list[tuple[int, int]]) -> None:
        legibility(GRID, steps)
        goal_probabilities(GRID, steps)

    plane_score = best(score_plane, repeat=args.repeat)
    grid_score = best(lambda: score_grid(cells), repeat=args.repeat * 20)
    legible = best(
        lambda: most_legible_path(PLANE, slack=0.2, waypoints=6, seed=0), repeat=max(1, args.repeat // 3)
    )
    grid_short = best(lambda: score_grid(cells[:8]), repeat=args.repeat * 20)
    print(
        f"score, 50 steps  : plane {plane_score * 1e3:10.2f} ms   grid {grid_score * 1e3:7.3f} ms   ratio {plane_score / grid_score:10,.0f} x"
    )
    print(
        f"legible, 7 steps : plane {legible * 1e3:10.2f} ms   grid {grid_short * 1e3:7.3f} ms   ratio {legible / grid_short:10,.0f} x"
    )
    result = most_legible_path(PLANE, slack=0.2, waypoints=6, seed=0)
    print(
        f"  legible: lambda {result.legibility:.4f} (shortest {result.shortest_legibility:.4f}), length {result.length:.4f} <= 1.2 x {result.shortest_length:.4f}"
    )


if __name__ == "__main__":
    main()
