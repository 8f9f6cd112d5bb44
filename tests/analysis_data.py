"""Databases with known ground truth for the analysis tests: bots of a known
observer model answer a judgement study (and a learning study) over HTTP."""

from __future__ import annotations

import random
import subprocess
import sys
import time
from pathlib import Path

import httpx

from legibility.environment import PRESETS
from tests.conftest import ADMIN, ROOT
from tests.servers import Server, free_port


def varied_paths(count: int, seed: int = 0) -> list[list[list[int]]]:
    """Trajectories from the start to env2's target of varied shapes (some detours)."""
    env = PRESETS["env2"]
    rng = random.Random(seed)
    target = env.goals[env.target]
    paths = []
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


def make_database(
    folder: Path, *, model: str, rationality: float, bots: int = 60, trajectories: int = 24, learning: bool = True
) -> str:
    url = f"sqlite:///{folder / f'analysis-{model}.sqlite'}"
    server = Server(url, free_port())
    server.start()
    try:
        judgement = {
            "kind": "judgement", "slug": "judge", "environment": "env2", "mode": "prefix",
            "prefix_fractions": [0.15, 0.3, 0.45, 0.6],
            "trajectories": [{"label": f"t{i:02d}", "path": p} for i, p in enumerate(varied_paths(trajectories))],
            "tasks_per_participant": trajectories, "participant_quota": 1000,
        }  # fmt: skip
        learning_study = {
            "kind": "learning", "slug": "learn", "environment": "env1", "episodes": 4, "seed": 0,
            "conditions": [{"observer": "human", "runs": 3}, {"observer": "Q-OBS-P", "runs": 6}, {"observer": "Q-L", "runs": 6}],
            "human_feedback": {"judged_episodes": [0, 3], "every_steps": 5}, "tasks_per_participant": 20,
            "participant_quota": 1000,
        }  # fmt: skip
        for config in (judgement, learning_study) if learning else (judgement,):
            r = httpx.post(f"{server.base}/api/v1/admin/studies", json=config, headers=ADMIN, timeout=60)
            assert r.status_code == 201, r.text
        for slug, n in (("judge", bots), ("learn", 4)) if learning else (("judge", bots),):
            subprocess.run(
                [sys.executable, "-m", "cli.main", "bots", "--url", server.base, "--study", slug,
                 "--participants", str(n), "--model", model, "--rationality", str(rationality), "--lapse", "0.02",
                 "--seed", "7"],
                cwd=ROOT, check=True, capture_output=True, timeout=600,
            )  # fmt: skip
        # the simulated conditions finish in the background
        for _ in range(600 if learning else 0):
            runs = httpx.get(f"{server.base}/api/v1/admin/studies/learn", headers=ADMIN).json()["runs"]
            if all(r["status"] == "done" for r in runs if r["observer"] != "human"):
                break
            time.sleep(0.1)
    finally:
        server.stop()
    return url
