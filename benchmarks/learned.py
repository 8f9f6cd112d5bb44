"""The learned strategy against the model observers, measured with simulated populations.

Budget: with at most 1,000 guesses a learned condition of 100 runs is
non-inferior to Q-OBS-P (margin 0.02 on mean lambda over successful runs,
lambda read by the population; the lower end of a 95 % bootstrap interval of
the difference above -0.02) and at most 5 points below it in success rate:
env1, env2 and a 9x9 grid with a wall, a population following the method's
inference with rationality 1.5 and lapse 0.05.

Adapting: with nearest-goal readers, where the method's goal inference and they
disagree, the learned condition is more legible to them than Q-OBS-P
(Mann-Whitney over 30 runs per condition).

    python benchmarks/learned.py [--shaping paper cost] [--runs 100]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import stats

from legibility.environment import Environment, get_preset
from legibility.observers import make_observer
from legibility.parameters import LearningParameters
from legibility.planning import LearnedStrategy, Population, path_legibility, plan_learned, train_condition

WALLED = Environment.from_dict(
    {
        "name": "walled9",
        "rows": 9,
        "cols": 9,
        "start": [8, 4],
        "goals": [[2, 7], [2, 1], [0, 4]],
        "walls": [[5, 2], [5, 3], [5, 4], [5, 5], [5, 6]],
    }
)
DISAGREE = Environment.from_dict(
    {"name": "disagree", "rows": 9, "cols": 9, "start": [8, 4], "goals": [[1, 6], [2, 8], [1, 0]]}
)


def legibilities(env: Environment, truth: np.ndarray, result) -> np.ndarray:
    return np.array(
        [path_legibility(truth, env.target, g) if r else np.nan for g, r in zip(result.greedy, result.reached, strict=True)]
    )


def compare(env: Environment, population: Population, *, runs: int, budget: int, params: LearningParameters) -> dict:
    truth = population.table(env)
    started = time.perf_counter()
    plan = plan_learned(env, population, LearnedStrategy(guess_budget=budget), runs=runs, params=params)
    seconds = time.perf_counter() - started
    base = legibilities(env, truth, train_condition(env, make_observer("Q-OBS-P"), runs=runs, episodes=120,
                                                     seed=0, params=params))  # fmt: skip
    learned = plan.final_legibility
    a, b = learned[np.isfinite(learned)], base[np.isfinite(base)]
    ci = stats.bootstrap((a, b), lambda x, y: np.mean(x) - np.mean(y), n_resamples=4000, confidence_level=0.95,
                         random_state=np.random.default_rng(0), vectorized=False).confidence_interval  # fmt: skip
    mwu = stats.mannwhitneyu(a, b, alternative="two-sided")
    return {
        "env": env.name, "shaping": params.shaping, "guesses": len(plan.guesses),
        "family": plan.models[-1].family if plan.models else "-",
        "learned_success": len(a) / runs, "q_obs_p_success": len(b) / runs,
        "learned_mean": float(np.mean(a)), "q_obs_p_mean": float(np.mean(b)),
        "diff_low": float(ci.low), "diff_high": float(ci.high), "p": float(mwu.pvalue), "seconds": seconds,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shaping", nargs="+", default=["paper", "cost"])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--budget", type=int, default=1000)
    args = parser.parse_args()
    design = Population(kind="design", rationality=1.5, lapse=0.05)
    rows = []
    for shaping in args.shaping:
        params = LearningParameters(shaping=shaping)
        for env in (get_preset("env1"), get_preset("env2"), WALLED):
            rows.append(compare(env, design, runs=args.runs, budget=args.budget, params=params))
        rows.append(compare(DISAGREE, Population(kind="nearest"), runs=30, budget=args.budget, params=params))
    print("| env | population | shaping | guesses | model | success learned / Q-OBS-P | mean λ learned / Q-OBS-P "
          "| 95 % CI of the difference | MWU p | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        population = "nearest-goal" if r["env"] == "disagree" else "design 1.5 / 0.05"
        print(
            f"| {r['env']} | {population} | {r['shaping']} | {r['guesses']} | {r['family']} "
            f"| {r['learned_success']:.2f} / {r['q_obs_p_success']:.2f} | {r['learned_mean']:.3f} / {r['q_obs_p_mean']:.3f} "
            f"| [{r['diff_low']:+.3f}, {r['diff_high']:+.3f}] | {r['p']:.2g} | {r['seconds']:.1f} |"
        )


if __name__ == "__main__":
    main()
