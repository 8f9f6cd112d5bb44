"""What a plane costs against a grid, side by side in one run (benchmarks/README.md, "Continuous workspaces").

    python benchmarks/plane.py [--repeat 5]

* scoring a 50-waypoint path on a 10 x 10 plane with 2 obstacles (lambda by adaptive quadrature
  to 1e-6 and P(g*) at every waypoint: what `legibility score` computes), against scoring a
  50-step path on a grid (the paper's env1: a table look-up per cell);
* `legible` with 6 waypoints and 2 obstacles (slack 0.2, 4 restarts: its path has 7 segments),
  against scoring a 7-step path on the grid;
* the learners' fast scorer (legibility/lattice.py): lambda of a 50-move path of the plane's
  lattice (resolution 0.5) from its edges' integrals, against the plane's adaptive quadrature
  of the same polyline and a 50-step grid score, and what the edges' integrals cost once;
* `simulate` on the plane's lattice (Q-OBS-L, whose O-hat is the prefix's lambda, and Q-OBS-P,
  100 sessions x 120 episodes, the numpy engine) in sessions per second, against the same on
  the paper's env1 (numpy and compiled engines).

Every figure is the best of ``--repeat`` runs in one thread's CPU time (the machine is shared).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from legibility.engines import SessionSpec, train_sessions
from legibility.environment import Environment, get_preset
from legibility.inference import goal_probabilities, legibility
from legibility.lattice import Lattice, lattice_of
from legibility.observers import make_observer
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


def lattice_walk(lattice: Lattice, moves: int) -> list[int]:
    """A seeded random walk of ``moves`` moves on the lattice (each a move that goes somewhere)."""
    rng = np.random.default_rng(0)
    cells = [lattice.start_index]
    for _ in range(moves):
        moving = np.flatnonzero(lattice.transitions[cells[-1]] != cells[-1])
        cells.append(int(lattice.transitions[cells[-1], rng.choice(moving)]))
    return cells


def sessions_per_second(env: Environment, algorithm: str, *, engine: str, sessions: int = 100) -> tuple[float, float]:
    """Wall-clock sessions and agent steps per second of a simulate batch (the protocol's 120 episodes)."""
    specs = [SessionSpec(env, make_observer(algorithm), 0, run, 120) for run in range(sessions)]
    start = time.perf_counter()
    result = train_sessions(specs, engine=engine)  # type: ignore[arg-type]
    seconds = time.perf_counter() - start
    return sessions / seconds, float(result.steps_trained.sum()) / seconds


def lattice_benchmarks(*, repeat: int) -> None:
    """The fast scorer against the quadrature and the grid; simulate on the lattice against a grid."""
    start = time.thread_time()
    lattice = lattice_of(PLANE, 0.5)
    assert lattice.edge_integrals.shape == (lattice.n_cells, 8, 2)  # computed here, once
    build = time.thread_time() - start
    cells, steps = lattice_walk(lattice, 50), grid_path(50)
    polyline = PlanePath(points=tuple(map(tuple, lattice.points(cells))))
    fast = best(lambda: lattice.path_legibility(cells), repeat=repeat * 20)
    quadrature = best(lambda: PLANE.legibility(polyline), repeat=repeat)
    grid = best(lambda: legibility(GRID, steps), repeat=repeat * 20)
    gap = abs(lattice.path_legibility(cells) - PLANE.legibility(polyline))
    print(f"lattice {lattice.rows} x {lattice.cols} (resolution 0.5): edges' integrals once {build:.2f} s")
    print(
        f"lambda, 50 moves : fast {fast * 1e3:8.3f} ms   quadrature {quadrature * 1e3:8.1f} ms   grid {grid * 1e3:7.3f} ms"
        f"   quadrature / fast {quadrature / fast:8,.0f} x   fast / grid {fast / grid:5.1f} x   |difference| {gap:.1e}"
    )
    env1 = get_preset("env1")
    for algorithm in ("Q-OBS-L", "Q-OBS-P"):
        (on_plane, plane_steps), (grid_numpy, numpy_steps), (grid_compiled, _) = (
            sessions_per_second(env, algorithm, engine=engine)
            for env, engine in ((lattice, "numpy"), (env1, "numpy"), (env1, "compiled"))
        )
        print(
            f"simulate {algorithm}: lattice {on_plane:6.1f} sessions/s ({plane_steps / 1e3:5.0f} k steps/s)   "
            f"env1 numpy {grid_numpy:6.1f} ({numpy_steps / 1e3:5.0f} k steps/s)   env1 compiled {grid_compiled:7.1f}   "
            f"env1 numpy / lattice {grid_numpy / on_plane:5.1f} x"
        )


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
    lattice_benchmarks(repeat=args.repeat)


if __name__ == "__main__":
    main()
