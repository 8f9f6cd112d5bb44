"""The server's simulated training under each condition's default form (issue 26) against the
previous single default (cost for every condition), side by side in one run.

    nice -n 10 python benchmarks/default_forms.py [--repeat 3]

The demo learning study (`make run`'s, env1, 30 episodes): its 40 simulated runs (Q-L,
Q-OBS-D, Q-OBS-P, Q-OBS-L, 10 each) trained by the server's worker loop (``run_once``: read a
run, train a chunk, store its feedback rows) on a fresh SQLite database, once with every
condition in the cost form and once with the defaults (Q-L paper, the observer learners
policy). The two alternate, ``--repeat`` times each; the best CPU time of each is kept. Printed:
CPU seconds, agent steps, steps per CPU second, and per condition its runs' greedy paths at
the end (how many reach the target, their mean lambda).
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import select  # noqa: E402

from legibility.learner import StepLearner  # noqa: E402
from server.db import Database  # noqa: E402
from server.migrate import upgrade  # noqa: E402
from server.models import Condition, Run, utcnow  # noqa: E402
from server.runs.worker import run_once  # noqa: E402
from server.studies.configs_schema import LearningStudyConfig  # noqa: E402
from server.studies.demo import DEMO_LEARNING  # noqa: E402
from server.studies.service import create_study  # noqa: E402


def _simulated_only(forms: str) -> dict[str, Any]:
    """The demo study's simulated conditions; ``cost``: each in the cost form, ``defaults``: none named."""
    config = copy.deepcopy(DEMO_LEARNING)
    config["conditions"] = [c for c in config["conditions"] if c["observer"] != "human"]
    if forms == "cost":
        config["conditions"] = [{**c, "shaping": "cost"} for c in config["conditions"]]
    return config


def train(forms: str, folder: Path) -> dict[str, Any]:
    url = f"sqlite:///{folder / f'{forms}.sqlite'}"
    upgrade(url)
    db = Database(url)
    try:
        config = LearningStudyConfig.model_validate(_simulated_only(forms))
        with db.transaction() as session:
            create_study(session, config=config, now=utcnow())
        start = time.process_time()
        while run_once(db):
            pass
        cpu = time.process_time() - start
        with db.read() as session:
            runs = session.execute(select(Run, Condition.name).join(Condition).order_by(Run.id)).all()
            learners = [(name, StepLearner.from_json(run.state)) for run, name in runs]
            steps = sum(run.steps_trained for run, _ in runs)
    finally:
        db.dispose()
    by_condition: dict[str, list[Any]] = {}
    for name, learner in learners:
        by_condition.setdefault(f"{name} {learner.params.shaping}", []).append(learner.greedy())
    return {"cpu": cpu, "steps": steps, "conditions": by_condition}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    best: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            for forms in ("cost", "defaults"):
                folder = Path(tmp) / f"{i}"
                folder.mkdir(exist_ok=True)
                result = train(forms, folder)
                if forms not in best or result["cpu"] < best[forms]["cpu"]:
                    best[forms] = result
    print(f"demo learning study, simulated conditions (10 runs each), best CPU of {args.repeat}")
    for forms, r in best.items():
        print(f"{forms}: {r['cpu']:.2f} CPU s, {r['steps']} steps, {r['steps'] / r['cpu']:.0f} steps/s")
        for name, greedy in r["conditions"].items():
            reached = [g.legibility for g in greedy if g.reached]
            mean = f"{sum(reached) / len(reached):.3f}" if reached else "-"
            print(f"  {name:<18} greedy path reaches the target {len(reached):>2} / {len(greedy)}, mean λ {mean}")
    cost, new = best["cost"], best["defaults"]
    print(f"defaults / cost: CPU {new['cpu'] / cost['cpu']:.2f}, steps {new['steps'] / cost['steps']:.2f}, "
          f"CPU per step {(new['cpu'] / new['steps']) / (cost['cpu'] / cost['steps']):.2f}")

if __name__ == "__main__":
    main()
