"""The learned strategy's smallest guess budget, per integration form (policy against cost).

For each form, a learned human condition of 100 runs against simulated people, at budgets
of 1,000, 300, 100 and 50 guesses: the learned strategy of ``legibility.planning``
(``plan_learned``, the rounds the study server runs: the same fit_version,
candidate_queries, within_budget, refit_every and top_up), then its mean lambda over
successful runs, read by the population itself, against Q-OBS-P of the same form (the
model condition beside it in a study). A budget passes when the learned condition is
non-inferior (the lower end of a 95 % percentile bootstrap interval of learned - Q-OBS-P
above -0.02) and >= 97 % of its runs reach the target. Two settings: env1 with people
following the method's inference (rationality 1.5, lapse 0.05), and a 9x9 grid where
people name the nearest goal as the crow flies (they read differently from the model).
The estimated C (share of the guesses naming the goal the method's inference finds most
likely, ``legibility.human_model.guess_consistency``) is printed beside each row.

    nice -n 10 python benchmarks/learned_budgets.py [--shaping cost policy] [--budgets 1000 300 100 50]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import stats

from legibility.environment import Environment, get_preset
from legibility.human_model import guess_consistency
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from legibility.planning import LearnedStrategy, Population, path_legibility, plan_learned, train_condition

DISAGREE = Environment.from_dict(
    {"name": "disagree", "rows": 9, "cols": 9, "start": [8, 4], "goals": [[1, 6], [2, 8], [1, 0]]}
)
MARGIN = 0.02
MIN_SUCCESS = 0.97


def legibilities(env: Environment, truth: np.ndarray, greedy: list[np.ndarray], reached: np.ndarray) -> np.ndarray:
    return np.array(
        [path_legibility(truth, env.target, g) if r else np.nan for g, r in zip(greedy, reached, strict=True)]
    )


def difference_interval(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    ci = stats.bootstrap((a, b), lambda x, y: np.mean(x) - np.mean(y), n_resamples=4000, confidence_level=0.95,
                         random_state=np.random.default_rng(0), vectorized=False).confidence_interval  # fmt: skip
    return float(ci.low), float(ci.high)


def measure(env: Environment, population: Population, *, shaping: str, budgets: list[int], runs: int) -> list[dict]:
    params = LearningParameters(shaping=shaping)
    truth = population.table(env)
    base_result = train_condition(env, make_observer("Q-OBS-P"), runs=runs, episodes=120, seed=0, params=params)
    base = legibilities(env, truth, base_result.greedy, base_result.reached)
    b = base[np.isfinite(base)]
    rows = []
    for budget in budgets:
        started = time.perf_counter()
        plan = plan_learned(env, population, LearnedStrategy(guess_budget=budget), runs=runs, params=params)
        seconds = time.perf_counter() - started
        learned = plan.final_legibility
        a = learned[np.isfinite(learned)]
        low, high = difference_interval(a, b)
        success = len(a) / runs
        c = guess_consistency(env, plan.guesses)
        rows.append({
            "env": env.name, "shaping": shaping, "budget": budget, "guesses": len(plan.guesses),
            "success": success, "base_success": len(b) / runs, "mean": float(np.mean(a)), "base_mean": float(np.mean(b)),
            "low": low, "high": high, "passes": low > -MARGIN and success >= MIN_SUCCESS,
            "c": c.consistency, "seconds": seconds,
        })  # fmt: skip
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shaping", nargs="+", default=["cost", "policy"])
    parser.add_argument("--budgets", type=int, nargs="+", default=[1000, 300, 100, 50])
    parser.add_argument("--runs", type=int, default=100)
    args = parser.parse_args()
    settings = [
        (get_preset("env1"), Population(kind="design", rationality=1.5, lapse=0.05), "design 1.5 / 0.05"),
        (DISAGREE, Population(kind="nearest"), "nearest-goal"),
    ]
    rows = []
    for env, population, _ in settings:
        for shaping in args.shaping:
            rows += measure(env, population, shaping=shaping, budgets=args.budgets, runs=args.runs)
    names = {env.name: name for env, _, name in settings}
    print("| env | people | form | budget | success learned / Q-OBS-P | mean λ learned / Q-OBS-P "
          "| 95 % CI of the difference | passes | estimated C | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c = "-" if r["c"] is None else f"{r['c']:.2f}"
        print(
            f"| {r['env']} | {names[r['env']]} | {r['shaping']} | {r['budget']} | {r['success']:.2f} / {r['base_success']:.2f} "
            f"| {r['mean']:.3f} / {r['base_mean']:.3f} | [{r['low']:+.3f}, {r['high']:+.3f}] "
            f"| {'yes' if r['passes'] else 'no'} | {c} | {r['seconds']:.0f} |"
        )
    print()
    for env, _, name in settings:
        for shaping in args.shaping:
            passing = [r["budget"] for r in rows if r["env"] == env.name and r["shaping"] == shaping and r["passes"]]
            smallest = min(passing) if passing else None
            print(f"{env.name} ({name}), {shaping}: smallest passing budget {smallest if smallest else 'none'}")


if __name__ == "__main__":
    main()
