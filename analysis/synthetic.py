"""Judgement-study trajectories of varied shapes, for studies whose answers are known.

The analysis tests and benchmarks/analysis.py both build such studies (bots of a known
observer model answer them), so the paths live here rather than in either.
"""

from __future__ import annotations

import random

from legibility.environment import PRESETS


def varied_paths(count: int, seed: int = 0) -> list[list[list[int]]]:
    """Trajectories from the start to env2's target of varied shapes (some detours)."""
    env = PRESETS["env2"]
    rng = random.Random(seed)
    target = env.goals[env.target]
    paths: list[list[list[int]]] = []
    while len(paths) < count:
        cell, path = env.start, [list(env.start)]
        detour = rng.choice([(0, -1), (0, 1), (-1, 0), None])
        steps = 0
        while tuple(cell) != target and steps < 40:
            dr, dc = target[0] - cell[0], target[1] - cell[1]
            options = [(int(dr > 0) - int(dr < 0), 0)] * (dr != 0) + [(0, int(dc > 0) - int(dc < 0))] * (
                dc != 0
            )
            move = detour if detour and steps < rng.randint(2, 5) else rng.choice(options)
            nxt = (cell[0] + move[0], cell[1] + move[1])
            if 0 <= nxt[0] < env.rows and 0 <= nxt[1] < env.cols and nxt not in env.goals[1:]:
                cell = nxt
                path.append(list(cell))
            steps += 1
        if tuple(cell) == target and path not in paths:
            paths.append(path)
    return paths
