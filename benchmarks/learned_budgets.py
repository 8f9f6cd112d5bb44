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

    nice -n 10 python benchmarks/learned_budgets.py [--shaping cost policy] [--budgets 50 100 300 1000]
"""

from __future__ import annotations

import argparse
import math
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


def legibilities(env: Environment, truth: np.ndarray, *, greedy: list[np.ndarray], reached: np.ndarray) -> np.ndarray:
    return np.array(
        [path_legibility(truth, env.target, g) if r else np.nan for g, r in zip(greedy, reached, strict=True)]
    )


def difference_interval(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """95 % percentile bootstrap of mean(a) - mean(b); NaN when a side has fewer than 2 runs."""
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan
    ci = stats.bootstrap((a, b), lambda x, y: np.mean(x) - np.mean(y), n_resamples=4000, confidence_level=0.95, method="percentile",
                         random_state=np.random.default_rng(0), vectorized=False).confidence_interval  # fmt: skip
    return float(ci.low), float(ci.high)


def baseline(env: Environment, truth: np.ndarray, *, shaping: str, runs: int) -> np.ndarray:
    """lambda (read by the population) of Q-OBS-P's successful runs in the same form."""
    result = train_condition(env, make_observer("Q-OBS-P"), runs=runs, episodes=120, seed=0,
                             params=LearningParameters(shaping=shaping))  # fmt: skip
    lam = legibilities(env, truth, greedy=result.greedy, reached=result.reached)
    return lam[np.isfinite(lam)]


def measure(env: Environment, population: Population, *, shaping: str, budget: int, runs: int, base: np.ndarray) -> dict:
    started = time.perf_counter()
    plan = plan_learned(env, population, LearnedStrategy(guess_budget=budget), runs=runs,
                        params=LearningParameters(shaping=shaping))  # fmt: skip
    seconds = time.perf_counter() - started
    learned = plan.final_legibility
    a = learned[np.isfinite(learned)]
    low, high = difference_interval(a, base)
    success = len(a) / runs
    row = {
        "env": env.name, "shaping": shaping, "budget": budget, "guesses": len(plan.guesses),
        "success": success, "base_success": len(base) / runs, "mean": float(np.mean(a)),
        "base_mean": float(np.mean(base)), "low": low, "high": high,
        "passes": low > -MARGIN and success >= MIN_SUCCESS,
        "c": guess_consistency(env, plan.guesses).consistency, "seconds": seconds,
    }  # fmt: skip
    print(row, flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shaping", nargs="+", default=["cost", "policy"])
    parser.add_argument("--budgets", type=int, nargs="+", default=[50, 100, 300, 1000])
    parser.add_argument("--runs", type=int, default=100)
    args = parser.parse_args()
    settings = [
        (get_preset("env1"), Population(kind="design", rationality=1.5, lapse=0.05), "design 1.5 / 0.05"),
        (DISAGREE, Population(kind="nearest"), "nearest-goal"),
    ]
    rows = []
    bases: dict[tuple[str, str], np.ndarray] = {}
    for budget in args.budgets:  # in the order given: the small budgets first finish first
        for env, population, _ in settings:
            for shaping in args.shaping:
                key = (env.name, shaping)
                if key not in bases:
                    bases[key] = baseline(env, population.table(env), shaping=shaping, runs=args.runs)
                rows.append(measure(env, population, shaping=shaping, budget=budget, runs=args.runs, base=bases[key]))
    rows.sort(key=lambda r: (r["env"] != "env1", r["shaping"], -r["budget"]))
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
