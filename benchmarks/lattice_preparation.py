"""A plane's lattice preparation against cells x corners, this checkout beside an earlier one (benchmarks/README.md).

    git worktree add /tmp/before <commit>        # e.g. the commit before the preparation work
    nice -n 10 python benchmarks/lattice_preparation.py [--before /tmp/before] [--repeat 1]

Preparing a lattice is laying it out and computing every edge's integrals of P
(``Lattice.edge_integrals``, nearly all of the time): what a learning study on a plane waits
for once per process. Each case runs in a fresh process (the plane's caches are cold, as in a
server after a restart), here and, with ``--before``, on that checkout's ``legibility``; each
prints its CPU time (best of ``--repeat``; the machine is shared), its cells, corners and goals, ``lattice_work`` (the
cap's units) and the largest difference between the two checkouts' edge integrals (over the moves
both have, from cells in reach in both: a lattice centre on an obstacle's edge is free now, a rounding
error inside it was a wall).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

WALL = {"kind": "plane", "name": "wall", "width": 12, "height": 8, "start": [6, 0.5],
        "goals": [[2, 7], [6, 7], [10, 7]],
        "obstacles": [[[1, 3], [4, 3], [6, 3.5], [8, 3], [11, 3], [11, 4], [8, 4.5], [4, 4.5], [1, 4]]]}  # fmt: skip
PENTAGON = {"kind": "plane", "name": "pentagon", "width": 10, "height": 10, "start": [5, 0.5],
            "goals": [[2, 8], [8, 8]], "obstacles": [[[4, 3], [6, 3], [6.6, 4.5], [5, 5.6], [3.4, 4.5]]]}  # fmt: skip


def octagons(count: int, corners: int) -> dict[str, Any]:
    """``count`` small regular polygons of ``corners`` corners in rows: a plane of many corners."""
    obstacles = []
    for i in range(count):
        cx, cy = 1.5 + (i % 8) * 1.1, 2.5 + (i // 8) * 1.3
        obstacles.append([[round(cx + 0.3 * math.cos(2 * math.pi * j / corners), 6),
                           round(cy + 0.3 * math.sin(2 * math.pi * j / corners), 6)] for j in range(corners)])  # fmt: skip
    return {"kind": "plane", "name": f"{count}x{corners}", "width": 10.5, "height": 9, "start": [5, 0.5],
            "goals": [[2, 8.5], [5, 8.5], [8, 8.5]], "obstacles": obstacles}  # fmt: skip


#: (plane, resolution): the tester's wall at 425 and 1,734 cells and near the cap, the pentagon
#: at 1,089 cells and near the cap, 128 corners at the cap.
CASES = [(WALL, 0.5), (WALL, 0.24), (WALL, 0.18), (PENTAGON, 0.3), (PENTAGON, 0.13), (octagons(16, 8), 1.5)]

#: What one process measures: it prints a JSON line, and saves the edge integrals for the comparison.
_CHILD = """
import json, sys, time
import numpy as np
from legibility.lattice import Lattice
from legibility.plane import Plane
resolution, repeat = float(sys.argv[2]), int(sys.argv[3])
times = []
for _ in range(repeat):
    fresh = Plane.from_dict(json.loads(sys.argv[1]))
    start = time.process_time()
    lattice = Lattice.build(fresh, resolution)
    lattice.edge_integrals
    times.append(time.process_time() - start)
np.save(sys.argv[4], lattice.edge_integrals)
np.save(sys.argv[4].removesuffix(".npy") + ".moves.npy", lattice.transitions)
np.save(sys.argv[4].removesuffix(".npy") + ".reached.npy", lattice.reachable)
print(json.dumps({"seconds": min(times), "cells": lattice.n_cells}))
"""


def measure(plane: dict[str, Any], resolution: float, *, root: Path, repeat: int, out: Path) -> dict[str, Any]:
    """One case in a fresh process on ``root``'s ``legibility``."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    done = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(plane), str(resolution), str(repeat), str(out)],
                          env=env, cwd=root, capture_output=True, text=True, check=False)  # fmt: skip
    if done.returncode != 0:
        raise RuntimeError(done.stderr)
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", type=Path, help="an earlier checkout to measure beside this one")
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    import numpy as np

    from legibility.lattice import lattice_work
    from legibility.plane import Plane

    here = Path(__file__).resolve().parent.parent
    print("| plane | resolution | cells | corners | goals | work | before (s) | now (s) | before / now | integrals differ by |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for plane, resolution in CASES:
            now = measure(plane, resolution, root=here, repeat=args.repeat, out=Path(tmp) / "now.npy")
            loaded = Plane.from_dict(plane)
            cells = now["cells"]
            before, same, ratio = "-", "-", "-"
            if args.before is not None:
                earlier = measure(plane, resolution, root=args.before, repeat=args.repeat, out=Path(tmp) / "before.npy")
                before = f"{earlier['seconds']:.2f}"
                ratio = f"{earlier['seconds'] / now['seconds']:.1f}"
                gap = np.abs(np.load(Path(tmp) / "now.npy") - np.load(Path(tmp) / "before.npy"))
                moves = np.load(Path(tmp) / "now.moves.npy") == np.load(Path(tmp) / "before.moves.npy")
                both = np.load(Path(tmp) / "now.reached.npy") & np.load(Path(tmp) / "before.reached.npy")
                alike = moves.all(axis=1) & both  # cells with the same moves, in reach in both
                same = f"{np.nanmax(gap[alike]):.1e}" + ("" if moves.all() else f" ({(~moves).sum()} moves differ)")
            shown = f"{now['seconds']:.2f}"
            print(f"| {plane['name']} | {resolution:g} | {cells:,} | {len(loaded.corners)} | {loaded.n_goals} | "
                  f"{lattice_work(loaded, cells):,} | {before} | {shown} | {ratio} | {same} |")  # fmt: skip


if __name__ == "__main__":
    main()
