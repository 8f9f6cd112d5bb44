"""The choice of a judgement snippet with ``shown_goals`` (prefixes balanced within each set of
goals) against the choice over everyone, side by side on one SQLite database per size.

    python benchmarks/set_balance.py [--participants 100 1000 4000] [--trajectories 20] [--fractions 3]

Each size: a migrated database holding one judgement study (trajectories x fractions snippets),
``participants`` people in two sets, each having answered every trajectory once; then both
statements choose for a new participant (who has seen nothing, so every snippet is a candidate),
timed over many calls: microseconds a choice and their ratio.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.migrate import upgrade
from server.participants import tasks

NOW = "2026-01-01 00:00:00.000000"


def build(path: Path, *, participants: int, trajectories: int, fractions: int) -> None:
    """The study, its snippets and everyone's answered assignments, inserted directly."""
    upgrade(f"sqlite:///{path}")
    with sqlite3.connect(path) as db:
        db.execute("INSERT INTO studies (id, slug, kind, config, status, pilot, completion_code, created_at) "
                   "VALUES (1, 's', 'judgement', '{}', 'active', 0, 'C', :now)", {"now": NOW})  # fmt: skip
        snippets = [(i * fractions + f + 1, i) for i in range(trajectories) for f in range(fractions)]
        db.executemany(
            "INSERT INTO snippets (id, study_id, kind, mode, position, cells, prefix_key, target_goal, guesses_needed, "
            "guesses, target_guesses, status, created_at) VALUES (?, 1, 'judgement', 'prefix', ?, '[]', 'k', 0, 1, 0, 0, "
            "'open', '2026-01-01')", snippets)  # fmt: skip
        people = [(n + 2, f"p{n}", "0,1" if n % 2 else "0,1,2") for n in range(participants)]
        people.append((1, "new", "0,1"))  # the one who chooses now
        db.executemany(
            "INSERT INTO participants (id, public_id, study_id, status, pilot, goal_order, palette, receipt, consented_at, "
            "practice_done, tasks_done, attention_done, attention_failed, questionnaire_done, goal_set) VALUES (?, ?, 1, "
            "'active', 0, '[]', '[]', ?, '2026-01-01', 0, 0, 0, 0, 0, ?)",
            [(pid, public, f"R{pid}", goal_set) for pid, public, goal_set in people])  # fmt: skip
        rows = [(f"a{pid}-{t}", t * fractions + (pid + t) % fractions + 1, pid)
                for pid, _, _ in people[:-1] for t in range(trajectories)]  # fmt: skip
        db.executemany("INSERT INTO assignments (public_id, snippet_id, participant_id, status, issued_at, expires_at) "
                       "VALUES (?, ?, ?, 'answered', '2026-01-01', '2026-01-01')", rows)  # fmt: skip
        db.execute("UPDATE snippets SET guesses = (SELECT count(*) FROM assignments a WHERE a.snippet_id = snippets.id)")


def per_choice(path: Path, statement: str, *, calls: int) -> float:
    """Microseconds a choice, best of 3 rounds of ``calls``."""
    params = {"study_id": 1, "participant_id": 1, "now": NOW}
    with sqlite3.connect(path) as db:
        best = float("inf")
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(calls):
                db.execute(statement, params).fetchone()
            best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, nargs="+", default=[100, 1000, 4000])
    parser.add_argument("--trajectories", type=int, default=20)
    parser.add_argument("--fractions", type=int, default=3)
    args = parser.parse_args()
    print("| participants | assignments | over everyone (µs) | within the set (µs) | ratio |")
    print("|---|---|---|---|---|")
    for n in args.participants:
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "study.sqlite"
            build(path, participants=n, trajectories=args.trajectories, fractions=args.fractions)
            calls = max(20, 20000 // n)
            everyone = per_choice(path, tasks._NEXT_JUDGEMENT_SNIPPET.sqlite, calls=calls)
            within = per_choice(path, tasks._NEXT_JUDGEMENT_SNIPPET_IN_SET.sqlite, calls=calls)
            print(f"| {n} | {n * args.trajectories} | {everyone:.0f} | {within:.0f} | {within / everyone:.1f} |")


if __name__ == "__main__":
    main()
