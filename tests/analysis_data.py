"""Databases with known ground truth for the analysis tests: bots of a known
observer model answer a judgement study (and a learning study) over HTTP."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx

from analysis.synthetic import varied_paths
from tests.factories import ADMIN, ROOT
from tests.servers import Server, free_port, wait_for_runs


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
                 "--seed", "7", "--not-pilot"],
                cwd=ROOT, check=True, capture_output=True, timeout=600,
            )  # fmt: skip
        if learning:  # the simulated conditions finish in the background
            wait_for_runs(server, "learn", humans=False)
    finally:
        server.stop()
    return url
