"""Speed of the analysis on a large study: 1,000 participants x 200 guesses.

    python benchmarks/analysis.py [--participants 1000] [--guesses 200]

Builds a judgement study (env2, 60 varied trajectories shown at 4 prefix
lengths) in a fresh SQLite file through the server's own code, writes the
guesses of Boltzmann-rational simulated participants (Q-OBS-P model,
rationality 2, lapse 2 %) straight into the tables (the point is the analysis,
not the HTTP path), then times loading, model fitting and the whole report.
"""

from __future__ import annotations

import argparse
import random
import secrets
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sqlalchemy import insert, select  # noqa: E402

from analysis.data import load_study  # noqa: E402
from analysis.models import calibration, compare_models  # noqa: E402
from analysis.report import analyze  # noqa: E402
from analysis.synthetic import varied_paths  # noqa: E402
from legibility.inference import softmax  # noqa: E402
from legibility.observers import goal_utilities  # noqa: E402
from server.db import Database  # noqa: E402
from server.migrate import upgrade  # noqa: E402
from server.models import Assignment, Participant, Response, Snippet, utcnow  # noqa: E402
from server.studies.configs_schema import JudgementStudyConfig  # noqa: E402
from server.studies.service import create_study  # noqa: E402


def build(url: str, participants: int, guesses: int, seed: int = 0) -> None:
    upgrade(url)
    db = Database(url)
    config = JudgementStudyConfig.model_validate(
        {
            "slug": "big", "environment": "env2", "prefix_fractions": [0.15, 0.3, 0.45, 0.6],
            "trajectories": [{"label": f"t{i:02d}", "path": p} for i, p in enumerate(varied_paths(60, seed))],
            "tasks_per_participant": guesses, "participant_quota": participants,
        }
    )  # fmt: skip
    env = config.env()
    rng = random.Random(seed)
    now = utcnow()
    with db.transaction() as session:
        study = create_study(session, config=config, now=now)
        snippets = session.scalars(select(Snippet).where(Snippet.study_id == study.id)).all()
        choice = {
            s.id: softmax(goal_utilities(env, s.cells, "Q-OBS-P"), 2.0) for s in snippets
        }  # the bots' model, rationality 2
        session.execute(
            insert(Participant),
            [
                {"public_id": secrets.token_hex(8), "study_id": study.id,
                 "goal_order": list(range(env.n_goals)), "palette": ["#000"] * env.n_goals,
                 "receipt": secrets.token_hex(6), "consented_at": now, "status": "completed", "pilot": False,
                 "practice_done": 0, "tasks_done": guesses, "attention_done": 0, "attention_failed": 0,
                 "questionnaire_done": True}
                for _ in range(participants)
            ],
        )  # fmt: skip
        ids = session.scalars(select(Participant.id).where(Participant.study_id == study.id)).all()
        assignments, responses = [], []
        next_assignment = (
            session.scalar(select(Assignment.id).order_by(Assignment.id.desc()).limit(1)) or 0
        ) + 1
        if guesses > len(snippets):
            raise SystemExit(f"--guesses: at most {len(snippets)} (one guess per snippet and participant)")
        for pid in ids:
            for s in rng.sample(snippets, guesses):
                p = choice[s.id]
                goal = (
                    rng.randrange(env.n_goals)
                    if rng.random() < 0.02
                    else int(np.searchsorted(np.cumsum(p), rng.random()))
                )
                goal = min(goal, env.n_goals - 1)
                assignments.append({"id": next_assignment, "public_id": secrets.token_hex(10), "snippet_id": s.id,
                                    "participant_id": pid, "status": "answered", "issued_at": now, "expires_at": now})  # fmt: skip
                responses.append({"response_id": secrets.token_hex(16), "participant_id": pid, "snippet_id": s.id,
                                  "assignment_id": next_assignment, "kind": "judgement", "goal": goal, "shown_index": goal,
                                  "correct": goal == env.target, "counted": True, "confidence": None,
                                  "response_time_ms": 1500.0, "focus_lost": False, "created_at": now})  # fmt: skip
                next_assignment += 1
    db.dispose()
    _bulk(url, assignments, responses)


def _bulk(url: str, assignments: list[dict], responses: list[dict]) -> None:
    db = Database(url)
    with db.engine.begin() as conn:
        conn.execute(insert(Assignment.__table__), assignments)
        conn.execute(insert(Response.__table__), responses)
    db.dispose()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--participants", type=int, default=1000)
    parser.add_argument("--guesses", type=int, default=200)
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="legibility-analysis-"))
    url = f"sqlite:///{folder / 'big.sqlite'}"
    t0 = time.perf_counter()
    build(url, args.participants, args.guesses)
    t_build = time.perf_counter() - t0

    t0 = time.perf_counter()
    data = load_study(url, "big")
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    models = compare_models(data.guesses)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    calibration(data.guesses)
    t_cal = time.perf_counter() - t0
    t0 = time.perf_counter()
    analyze(url, folder / "report")
    t_report = time.perf_counter() - t0

    p = models.set_index("model").loc["Q-OBS-P"]
    print(f"{args.participants} participants x {args.guesses} guesses = {len(data.guesses):,d} guesses")
    print(f"build database          {t_build:7.2f} s (not part of the analysis)")
    print(f"load tidy tables        {t_load:7.2f} s")
    print(f"fit 3 observer models   {t_fit:7.2f} s   (Q-OBS-P rationality {p['rationality']:.3f} "
          f"[{p['rationality_low']:.3f}, {p['rationality_high']:.3f}], true 2; rank {p['rank']})")  # fmt: skip
    print(f"calibration             {t_cal:7.2f} s")
    print(f"whole report (analyze)  {t_report:7.2f} s")


if __name__ == "__main__":
    main()
