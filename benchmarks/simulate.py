"""Speed of the paper protocol: the batched fast path against a straightforward
per-step pure-Python implementation, side by side in one run.

    python benchmarks/simulate.py [--naive-sessions 4] [--repeat 3]
    python benchmarks/simulate.py --baseline DIR [--repeat 5] [--shaping cost]

The full protocol is 5 environments x 4 algorithms x 100 sessions x 120
episodes, greedy evaluation and Mann-Whitney statistics included. The naive
implementation (written below the way a researcher would first write it:
Python lists, ``random``, ``math.exp``, Q-OBS-L re-scoring the whole prefix
at every step) runs ``--naive-sessions`` sessions per cell and is scaled to
100 sessions by its measured time per agent step.

``--baseline DIR`` instead compares this checkout with another one (e.g. the
previous commit, unpacked with ``git archive`` and its C loop built) side by
side: the two alternate, ``--repeat`` times each, and the best of each is
kept, for the whole ``simulate --json`` process and in process.
``--shaping`` picks this checkout's form (the baseline runs its own default).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import resource
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from legibility.engines import compiled_available  # noqa: E402
from legibility.environment import PRESETS  # noqa: E402
from legibility.experiment import paper_protocol, run_experiments, summarize  # noqa: E402
from legibility.observers import ALGORITHMS  # noqa: E402

SESSIONS, EPISODES = 100, 120


# ----------------------------------------------------------------- naive
def naive_session(env, algorithm: str, seed: int, episodes: int) -> tuple[float | None, int]:
    """One session, step by step in plain Python. Returns (legibility or None, steps)."""
    rnd = random.Random(seed)
    rows, cols = env.rows, env.cols
    goals = list(env.goals)
    target = goals[env.target]
    start = env.start
    q = {(r, c): [rnd.uniform(0, 2) for _ in range(4)] for r in range(rows) for c in range(cols)}
    moves = [(-1, 0), (1, 0), (0, -1), (0, 1)]

    def dist(a, b):
        return abs(a[0] - b[0]) + abs(a[1] - b[1])

    def prob_target(cell):
        weights = [math.exp(dist(start, g) - dist(cell, g)) for g in goals]
        return weights[env.target] / sum(weights)

    def legibility(path):
        big_t = len(path) - 1
        if big_t == 0:
            return 1.0
        num = sum(prob_target(p) * (big_t - t) for t, p in enumerate(path))
        return num / sum(big_t - t for t in range(big_t + 1))

    def observer(path):
        here = path[-1]
        if algorithm == "Q-L":
            return 0.0
        if algorithm == "Q-OBS-D":
            w = [math.exp(-0.3 * dist(here, g)) for g in goals]
            return w[env.target] / sum(w)
        if algorithm == "Q-OBS-P":
            return prob_target(here)
        return legibility(path)

    steps = 0
    for _ in range(episodes):
        state, path, visited = start, [start], {start}
        for _ in range(1000):
            action = rnd.randrange(4) if rnd.random() < 0.1 else q[state].index(max(q[state]))
            nr, nc = state[0] + moves[action][0], state[1] + moves[action][1]
            nxt = (nr, nc) if 0 <= nr < rows and 0 <= nc < cols else state
            path.append(nxt)
            done = nxt == target
            reward = 0.0 if done else (-0.2 if nxt in visited else -0.1)
            reward += 0.2 * observer(path)
            best_next = 0.0 if done else max(q[nxt])
            q[state][action] += 0.9 * (reward + 0.9 * best_next - q[state][action])
            visited.add(nxt)
            state = nxt
            steps += 1
            if done:
                break
    state, path = start, [start]
    for _ in range(rows * cols):
        action = q[state].index(max(q[state]))
        nr, nc = state[0] + moves[action][0], state[1] + moves[action][1]
        state = (nr, nc) if 0 <= nr < rows and 0 <= nc < cols else state
        path.append(state)
        if state == target:
            return legibility(path), steps
    return None, steps


def run_naive(sessions_per_cell: int) -> tuple[float, int, dict]:
    from scipy import stats

    t0 = time.perf_counter()
    steps = 0
    legibilities: dict[tuple[str, str], list[float]] = {}
    for env in PRESETS.values():
        for alg in ALGORITHMS:
            for s in range(sessions_per_cell):
                leg, n = naive_session(env, alg, seed=hash((env.name, alg, s)) & 0xFFFF, episodes=EPISODES)
                steps += n
                if leg is not None:
                    legibilities.setdefault((env.name, alg), []).append(leg)
        for alg in ALGORITHMS[1:]:  # the statistics, as the fast path does them
            a, b = legibilities.get((env.name, alg), []), legibilities.get((env.name, "Q-L"), [])
            if a and b:
                stats.mannwhitneyu(a, b)
    return time.perf_counter() - t0, steps, legibilities


# ------------------------------------------------------------------ fast
def run_fast_in_process(engine: str = "auto") -> tuple[float, int]:
    t0 = time.perf_counter()
    sessions = run_experiments(paper_protocol(sessions=SESSIONS, episodes=EPISODES, seed=0), engine=engine)
    summarize(sessions)
    return time.perf_counter() - t0, int(sessions["steps_trained"].sum())


def run_fast_process(root: Path = ROOT, extra: Sequence[str] = ()) -> tuple[float, float]:
    """Wall time and peak RSS (MB) of a whole ``legibility simulate --json`` process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "cli.main", "simulate", "--env", "all", "--algorithm", "all",
         "--sessions", str(SESSIONS), "--episodes", str(EPISODES), "--seed", "0", "--json", *extra],
        cwd=root, capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(root)},
    )  # fmt: skip
    elapsed = time.perf_counter() - t0
    json.loads(proc.stdout)
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return elapsed, max(peak, before) / 1024


_IN_PROCESS = """
import sys, time
from legibility.experiment import paper_protocol, run_experiments, summarize
kwargs = {"shaping": sys.argv[1]} if len(sys.argv) > 1 else {}
best, best_cpu = float("inf"), float("inf")
for _ in range(3):
    t0, c0 = time.perf_counter(), time.process_time()
    summarize(run_experiments(paper_protocol(sessions=100, episodes=120, seed=0, **kwargs)))
    best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
print(best, best_cpu)
"""


def run_in_process_at(root: Path, extra: Sequence[str] = ()) -> tuple[float, float]:
    """Best of 3 in-process protocols (training, evaluation, summary) of the checkout at ``root``:
    wall time and CPU time (all threads; steadier than wall time on a shared machine)."""
    proc = subprocess.run(
        [sys.executable, "-c", _IN_PROCESS, *extra], cwd=root, capture_output=True, text=True, check=True,
        env={**os.environ, "PYTHONPATH": str(root)},
    )  # fmt: skip
    wall, cpu = proc.stdout.split()
    return float(wall), float(cpu)


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def compare_with(baseline: Path, repeat: int, shaping: str | None) -> None:
    """This checkout against ``baseline``, alternating, best of ``repeat`` each."""
    mine = ["--shaping", shaping] if shaping else []
    kinds = ("process wall", "process cpu", "in-process wall", "in-process cpu")
    times: dict[str, list[float]] = {f"{who} {kind}": [] for kind in kinds for who in ("baseline", "this")}
    for _ in range(repeat):
        for who, root, extra in (("baseline", baseline, []), ("this", ROOT, mine)):
            cpu0 = _children_cpu()
            times[f"{who} process wall"].append(run_fast_process(root, extra)[0])
            times[f"{who} process cpu"].append(_children_cpu() - cpu0)
            wall, cpu = run_in_process_at(root, [shaping] if shaping and who == "this" else [])
            times[f"{who} in-process wall"].append(wall)
            times[f"{who} in-process cpu"].append(cpu)
    for name, values in times.items():
        print(f"{name:27s} best {min(values):.3f} s   all {' '.join(f'{v:.3f}' for v in values)}")
    for kind in kinds:
        ratio = min(times[f"this {kind}"]) / min(times[f"baseline {kind}"])
        print(f"this / baseline, {kind}: {ratio:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--naive-sessions", type=int, default=4, help="naive sessions per cell")
    parser.add_argument("--repeat", type=int, default=3, help="fast-path repetitions (best is kept)")
    parser.add_argument("--baseline", type=Path, help="compare with the checkout in this directory")
    parser.add_argument(
        "--shaping", help="this checkout's shaping form with --baseline (default: its default)"
    )
    args = parser.parse_args()
    if args.baseline is not None:
        compare_with(args.baseline.resolve(), args.repeat, args.shaping)
        return

    process_times, in_process = [], []
    peak_mb = 0.0
    for _ in range(args.repeat):
        elapsed, peak = run_fast_process()
        process_times.append(elapsed)
        peak_mb = max(peak_mb, peak)
        in_process.append(run_fast_in_process())
    fast_process = min(process_times)
    fast_in, fast_steps = min(in_process)
    portable_in, _ = run_fast_in_process(engine="numpy")

    naive_time, naive_steps, _ = run_naive(args.naive_sessions)
    naive_per_step = naive_time / naive_steps
    naive_full = naive_time * SESSIONS / args.naive_sessions

    print(f"protocol: 5 envs x 4 algorithms x {SESSIONS} sessions x {EPISODES} episodes")
    print(f"fast path agent steps           {fast_steps:>14,d}")
    print(f"fast path, whole process        {fast_process:>10.2f} s   (best of {args.repeat})")
    print(
        f"fast path, in process           {fast_in:>10.2f} s   ({fast_steps / fast_in / 1e6:.1f} M steps/s)"
    )
    print(
        f"fast path, numpy engine, in proc{portable_in:>10.2f} s   (compiled loop built: {compiled_available()})"
    )
    print(f"fast path peak memory (process) {peak_mb:>10.0f} MB")
    print(
        f"naive: {args.naive_sessions} sessions/cell, {naive_steps:,d} steps in {naive_time:.1f} s "
        f"({naive_per_step * 1e6:.1f} us/step)"
    )
    print(f"naive, scaled to {SESSIONS} sessions     {naive_full:>10.1f} s")
    print(f"speed-up, whole process         {naive_full / fast_process:>10.0f} x")
    print(f"speed-up, in process            {naive_full / fast_in:>10.0f} x")
    print(f"speed-up, numpy engine, in proc {naive_full / portable_in:>10.0f} x")


if __name__ == "__main__":
    main()
