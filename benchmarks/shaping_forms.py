"""The shaping forms side by side (paper, cost, policy), and the pilot that sets policy shaping's C.

    python benchmarks/shaping_forms.py pilot [--sessions 40 --seed 5]
    python benchmarks/shaping_forms.py protocol [--sessions 100 --seed 0] [--envs env1 ... env5]
    python benchmarks/shaping_forms.py protocol --sessions 40 --seed 11 --envs env4 env2
    python benchmarks/shaping_forms.py engines [--sessions 100 --seed 0]

``pilot`` trains the four algorithms under policy shaping on the pilot grid below
(not one of env1-env5: another size, start and goals) for each temperature tau of
``PILOT_TEMPERATURES`` and consistency C of ``PILOT_CONSISTENCIES`` and prints, per
(tau, C), the success rate and the mean gap to the frontier at the shortest length of
the observer learners; the defaults of ``LearningParameters.temperature`` and
``.consistency`` are the pair the pilot picks (the highest mean success, then the
smallest gap). ``protocol`` prints, per environment, algorithm and form, the
success count, mean lambda, mean length, the share at the shortest length, the mean
gap to the frontier at each trajectory's own length and the mean distance to the
frontier's most legible shortest path (``best_shortest - lambda``), as a Markdown table.
``engines`` trains the policy form's protocol on the compiled loop and on the numpy engine,
alternately, and prints each one's seconds, their ratio and whether the sessions are equal.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pandas as pd  # noqa: E402

from legibility.environment import Environment, get_preset  # noqa: E402
from legibility.experiment import paper_protocol, run_experiments, summarize  # noqa: E402
from legibility.frontier import best_path, shortest_length  # noqa: E402

#: The pilot grid: 7 x 7, start at the bottom left, the target at the top right, two alternatives
#: (one of them in the way). Not a preset: C is set here, never on env1-env5.
PILOT = Environment(name="pilot", rows=7, cols=7, start=(6, 1), goals=((0, 5), (2, 3), (0, 0)), target=0)
PILOT_CONSISTENCIES = (0.55, 0.6, 0.7, 0.8)
PILOT_TEMPERATURES = (0.02, 0.05, 0.1)
OBSERVERS = ("Q-OBS-D", "Q-OBS-P", "Q-OBS-L")


def best_shortest(env: Environment) -> float:
    value = best_path(env, shortest_length(env)).legibility
    assert value is not None
    return value


def form_table(envs: list[Environment], shapings: list[str], *, sessions: int, seed: int, **params: object) -> pd.DataFrame:
    rows = []
    for shaping in shapings:
        started = time.perf_counter()
        frame = run_experiments(paper_protocol(envs, sessions=sessions, seed=seed, shaping=shaping, **params))
        summary = summarize(frame)
        summary["shaping"] = shaping
        summary["seconds"] = time.perf_counter() - started
        rows.append(summary)
    table = pd.concat(rows, ignore_index=True)
    best = {env.name: best_shortest(env) for env in envs}
    table["best_shortest"] = table["env"].map(best)
    table["gap_to_best_shortest"] = table["best_shortest"] - table["mean_legibility"]
    return table


def markdown(table: pd.DataFrame, columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "| " + " | ".join("---" for _ in columns) + " |"]
    for _, row in table.iterrows():
        cells = []
        for c in columns:
            v = row[c]
            cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pilot(sessions: int, seed: int) -> None:
    print(f"pilot grid {PILOT.to_dict()}; best shortest-path lambda {best_shortest(PILOT):.3f}")
    rows = []
    for tau in PILOT_TEMPERATURES:
        for c in PILOT_CONSISTENCIES:
            t = form_table([PILOT], ["policy"], sessions=sessions, seed=seed, consistency=c, temperature=tau)
            t["temperature"], t["consistency"] = tau, c
            rows.append(t)
            print(f"tau = {tau}, C = {c}: {t['seconds'].iloc[0]:.0f} s", flush=True)
    table = pd.concat(rows, ignore_index=True)
    print(markdown(table, ["temperature", "consistency", "algorithm", "successes", "mean_legibility", "mean_length",
                           "shortest_share", "gap_to_best_shortest"]))  # fmt: skip
    observers = table[table["algorithm"].isin(OBSERVERS)]
    score = observers.groupby(["temperature", "consistency"]).agg(
        success=("success_rate", "mean"), gap=("gap_to_best_shortest", "mean"))  # fmt: skip
    print(score.to_string())
    best = score.sort_values(["success", "gap"], ascending=[False, True]).index[0]
    print(f"chosen temperature, C = {best}")


def engines(sessions: int, seed: int, *, rounds: int = 2) -> None:
    configs = paper_protocol(None, sessions=sessions, seed=seed, shaping="policy")
    seconds: dict[str, list[float]] = {"compiled": [], "numpy": []}
    frames: dict[str, pd.DataFrame] = {}
    for _ in range(rounds):
        for engine in seconds:
            started = time.process_time()
            frames[engine] = run_experiments(configs, engine=engine)  # type: ignore[arg-type]
            seconds[engine].append(time.process_time() - started)
    best = {engine: min(values) for engine, values in seconds.items()}
    same = frames["compiled"].equals(frames["numpy"])
    print(f"policy protocol ({sessions} sessions, seed {seed}), CPU seconds, best of {rounds}: "
          f"compiled {best['compiled']:.2f}, numpy {best['numpy']:.2f}, "
          f"numpy / compiled {best['numpy'] / best['compiled']:.1f}; sessions equal: {same}")  # fmt: skip


def protocol(envs: list[str], sessions: int, seed: int, shapings: list[str]) -> None:
    table = form_table([get_preset(e) for e in envs], shapings, sessions=sessions, seed=seed)
    table = table.sort_values(["env", "algorithm", "shaping"], key=lambda s: s.map(
        {n: i for i, n in enumerate([*envs, "Q-L", *OBSERVERS, *shapings])}))  # fmt: skip
    print(markdown(table, ["env", "algorithm", "shaping", "successes", "mean_legibility", "mean_length",
                           "shortest_share", "mean_frontier_gap", "gap_to_best_shortest"]))  # fmt: skip
    for shaping in shapings:
        part = table[table["shaping"] == shaping]
        print(f"{shaping}: {part['seconds'].iloc[0]:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["pilot", "protocol", "engines"])
    parser.add_argument("--sessions", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--envs", nargs="+", default=["env1", "env2", "env3", "env4", "env5"])
    parser.add_argument("--shaping", nargs="+", default=["paper", "cost", "policy"])
    args = parser.parse_args()
    if args.mode == "pilot":
        pilot(args.sessions or 40, 5 if args.seed is None else args.seed)
    elif args.mode == "engines":
        engines(args.sessions or 100, 0 if args.seed is None else args.seed)
    else:
        protocol(args.envs, args.sessions or 100, 0 if args.seed is None else args.seed, args.shaping)


if __name__ == "__main__":
    main()
