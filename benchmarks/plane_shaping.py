"""Policy or cost shaping for the simulated observers on a plane's lattice (issues 25 and 26):
which is the better default (``legibility.parameters.default_shaping(observer)``).

    nice -n 10 python benchmarks/plane_shaping.py [--sessions 40] [--episodes 120] [--seeds 0 1]

For each plane (the env5 template, the pilot plane below and docs/plane.md's square obstacle),
each form (policy, cost) and each seed, one ``legibility simulate --env-file <plane> --shaping
<form> --algorithm Q-OBS-D Q-OBS-P Q-OBS-L`` at the plane's default resolution (the longer side
/ 16), and one ``legibility frontier`` of the same lattice. Printed per plane, observer and form
(the seeds pooled): the sessions whose greedy rollout reaches the target, their mean lambda, the
mean gap to the lattice frontier at each trajectory's own length (``frontier_gap``), and the mean
distance to the frontier's most legible shortest path (its lambda minus the session's), then
per plane and form the three observers together, and each form's seconds of simulate.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OBSERVERS = ("Q-OBS-D", "Q-OBS-P", "Q-OBS-L")
FORMS = ("policy", "cost")

#: Not a template: a wider field, the start at the left, three goals along the top, the
#: target the far right one behind an obstacle.
PILOT = {"kind": "plane", "name": "pilot", "width": 12, "height": 9, "start": [2, 0.5],
         "goals": [[10, 8], [6, 8], [2, 8]], "target": 0, "obstacles": [[[5, 3], [8, 3], [8, 5], [5, 5]]]}  # fmt: skip
SQUARE = {"kind": "plane", "name": "square", "width": 10, "height": 10, "start": [5, 0.5], "goals": [[3, 8], [7, 8]],
          "obstacles": [[[4, 3], [6, 3], [6, 5], [4, 5]]]}  # fmt: skip


def planes() -> list[dict]:
    env5 = json.loads((ROOT / "server/studies/templates/env5_plane.json").read_text())
    return [env5, PILOT, SQUARE]


def cli(*args: str) -> str:
    done = subprocess.run([sys.executable, "-m", "cli.main", *args], cwd=ROOT, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(done.stderr)
    return done.stdout


def best_shortest(plane_file: str) -> float:
    """lambda of the lattice frontier's most legible shortest path."""
    frontier = json.loads(cli("frontier", "--env-file", plane_file, "--json"))["frontier"]
    return float(min(frontier, key=lambda point: point["length"])["legibility"])


def sessions(plane_file: str, *, form: str, seed: int, args: argparse.Namespace, out: Path) -> list[dict]:
    cli("simulate", "--env-file", plane_file, "--shaping", form, "--algorithm", *OBSERVERS, "--seed", str(seed),
        "--sessions", str(args.sessions), "--episodes", str(args.episodes), "--json", "--out", str(out))  # fmt: skip
    return list(csv.DictReader((out / "sessions.csv").open()))


def row(rows: list[dict], *, best: float) -> str:
    reached = [r for r in rows if r["reached"] == "True"]
    if not reached:
        return f"{len(reached)} of {len(rows)} | - | - | -"
    lam = [float(r["legibility"]) for r in reached]
    gap = [float(r["frontier_gap"]) for r in reached]
    return (f"{len(reached)} of {len(rows)} | {sum(lam) / len(lam):.3f} | {sum(gap) / len(gap):.3f} | "
            f"{sum(best - x for x in lam) / len(lam):.3f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=40)
    parser.add_argument("--episodes", type=int, default=120)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = parser.parse_args()
    print("| plane | observer | form | reaching | mean λ | gap at own length | below the best shortest |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    totals, seconds = [], {form: 0.0 for form in FORMS}
    with tempfile.TemporaryDirectory() as folder:
        for plane in planes():
            plane_file = str(Path(folder) / f"{plane['name']}.json")
            Path(plane_file).write_text(json.dumps(plane))
            best = best_shortest(plane_file)
            by_form = {}
            for form in FORMS:
                started = time.perf_counter()
                by_form[form] = [r for seed in args.seeds for r in sessions(
                    plane_file, form=form, seed=seed, args=args, out=Path(folder) / f"{plane['name']}-{form}-{seed}")]
                seconds[form] += time.perf_counter() - started
            for observer in OBSERVERS:
                for form in FORMS:
                    rows = [r for r in by_form[form] if r["algorithm"] == observer]
                    print(f"| {plane['name']} | {observer} | {form} | {row(rows, best=best)} |", flush=True)
            totals += [(plane["name"], form, row(by_form[form], best=best)) for form in FORMS]
    print("\n| plane | form | reaching (3 observers) | mean λ | gap at own length | below the best shortest |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, form, text in totals:
        print(f"| {name} | {form} | {text} |")
    print("\n" + ", ".join(f"{form}: {s:.1f} s of simulate" for form, s in seconds.items())
          + f" (policy / cost {seconds['policy'] / seconds['cost']:.2f})")


if __name__ == "__main__":
    main()
