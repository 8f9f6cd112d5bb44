"""break10 (review of issue 10): problems found in the fitted models of people's goal inference.

Each test here fails on the branch as reviewed; it states the behaviour issue 10 asks for.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from legibility.environment import get_preset
from legibility.human_model import (
    MAX_LAPSE,
    MAX_RATIONALITY,
    Guesses,
    _design_utilities,
    boltzmann_table,
    fit_boltzmann,
    goal_features,
)

CHI2_95 = 0.5 * 3.841458820694124


def _profile_nll(env, guesses: Guesses, rationality: float) -> float:
    """The Boltzmann NLL minimised over the lapse by brute force (a fine grid on [0, MAX_LAPSE])."""
    counts = guesses.counts(env.n_cells, env.n_goals)
    progress, log_prior = _design_utilities(env)
    p = special.softmax(rationality * progress + log_prior[None, :], axis=1)
    lapses = np.linspace(0.0, MAX_LAPSE, 5001)
    tables = (1 - lapses)[:, None, None] * p[None] + lapses[:, None, None] / env.n_goals
    with np.errstate(divide="ignore"):
        nll = -(counts[None] * np.log(tables)).sum(axis=(1, 2))
    return float(nll.min())


def _design_readers(seed: int, n: int = 300) -> tuple[object, Guesses]:
    """n guesses of DESIGN readers (rationality 1.5, lapse 0.05) at random non-goal cells of env2."""
    env = get_preset("env2")
    cells = [i for i in range(env.n_cells) if env.cell(i) not in env.goals and i != env.start_index]
    table = boltzmann_table(env, 1.5, 0.05)
    rng = np.random.default_rng(seed)
    at = rng.choice(cells, size=n)
    chosen = [rng.choice(env.n_goals, p=table[c]) for c in at]
    return env, Guesses.of(at, chosen)


@pytest.mark.parametrize("seed", range(12))
def test_boltzmann_interval_ends_are_where_the_profile_likelihood_crosses(seed: int) -> None:
    """The rationality's 95 % profile-likelihood interval ends where the profile NLL is the
    minimum + chi2(1)/2. Found: the lapse's safeguarded Newton in ``best_lapse`` sometimes
    stops far from the optimum (e.g. rationality 1.7 -> lapse 0.28, NLL +45), so brentq finds a
    spurious "crossing" next to the estimate. Seed 10: rationality 1.379, interval
    [1.371, 1.564] where the true profile ends near 1.0; the true 1.5 is left out far more
    often than 5 %: over 100 replicates of the s2 study's 500 query cells, 21 of 100 intervals
    missed rationality 1.5 (coverage 0.79)."""
    env, guesses = _design_readers(seed)
    model = fit_boltzmann(env, guesses)
    nll = -model.log_likelihood
    low, high = model.intervals["rationality"]
    for end in (low, high):
        if end is None or (isinstance(end, float) and math.isnan(end)):
            # "runs into the bound": then the profile stays under the threshold up to it
            assert _profile_nll(env, guesses, MAX_RATIONALITY) - nll <= CHI2_95 + 0.05
        elif end > 0:
            assert _profile_nll(env, guesses, end) - nll == pytest.approx(CHI2_95, abs=0.1), (
                model.parameters,
                model.intervals,
            )


def test_logit_features_are_identifiable_in_env1() -> None:
    """A multinomial logit only sees differences between goals. In env1 the two goals are
    equally far (straight line) from the start, so ``straight_progress`` = ``proximity`` +
    a constant common to both goals: the two columns are the same regressor. The fit then
    reports two weights equal to 1e-14 (e.g. -0.2671164249965866 and -0.2671164249965934 in a
    study run over HTTP) with two wide Wald intervals, for what is one parameter."""
    env = get_preset("env1")
    features = goal_features(env)
    moves = [i for i in range(env.n_cells) if env.goal_distances[i].min() >= 0]
    contrasts = (features[moves, 1:, :] - features[moves, :1, :]).reshape(-1, features.shape[2])
    assert np.linalg.matrix_rank(contrasts) == features.shape[2]


def _every_step_curve(max_cells: int) -> list[dict]:
    from tests.factories import run_cli

    proc = run_cli("plan", "--env", "env1", "--runs", "3", "--episodes", "5", "--budget", "20",
                   "--every-step-budgets", "300", "--max-snippet-cells", str(max_cells), "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    import json

    plan = json.loads(proc.stdout)
    return next(s["curve"] for s in plan["strategies"] if s["strategy"] == "every-step")


def test_plan_every_step_strategy_asks_only_readable_snippets() -> None:
    """Issue 10 item 5: snippets shown are at most ``max_snippet_cells`` cells, show the agent
    moving and never end on a goal, "in both strategies" (the server's every-step loop applies
    ``is_readable_prefix``). ``legibility plan``'s every-step curve does not: its planner
    (``planning.plan_every_step``) charges one guess for each of a run's first budget/runs steps
    whatever the prefix, so ``--max-snippet-cells 2`` and ``20`` give the same curve (999 and
    4,741 guesses in the runs above), and the every-step curve the researcher compares against
    counts guesses about 100-cell prefixes, standing still, and prefixes on a goal."""
    assert _every_step_curve(2) != _every_step_curve(20)
