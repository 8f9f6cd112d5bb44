"""The models of people's goal inference, as a reviewer checks them: profile intervals that
end where the profile crosses (and cover), identifiable logit weights, and the planner's
every-step strategy under the snippet rules. (Written by an independent review of issue 10;
each failed before its fix.)"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from legibility.environment import Environment, get_preset
from legibility.human_model import (
    LOGIT_FEATURES,
    MAX_LAPSE,
    MAX_RATIONALITY,
    Guesses,
    _design_utilities,
    boltzmann_table,
    fit_boltzmann,
    fit_logit,
    goal_features,
    identifiable_features,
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


def _design_readers(seed: int, n: int = 300, env_name: str = "env2") -> tuple[Environment, Guesses]:
    """n guesses of goal-inference readers (rationality 1.5, lapse 0.05) at random non-goal cells."""
    env = get_preset(env_name)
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


def test_the_logit_fits_only_the_weights_an_environment_can_tell_apart() -> None:
    """A multinomial logit only sees differences between goals. In env1 the two goals are
    equally far (straight line) from the start, so ``straight_progress`` = ``proximity`` +
    a constant common to both goals: the same regressor. The fit leaves it out (weight 0)
    instead of reporting two equal weights with two wide intervals for one parameter; the
    weights it keeps are identifiable (their contrasts have full rank)."""
    env = get_preset("env1")
    kept = identifiable_features(env)
    features = goal_features(env)[:, :, list(kept)]
    moves = [i for i in range(env.n_cells) if env.goal_distances[i].min() >= 0]
    contrasts = (features[moves, 1:, :] - features[moves, :1, :]).reshape(-1, len(kept))
    assert np.linalg.matrix_rank(contrasts) == len(kept) == len(LOGIT_FEATURES) - 1
    assert "straight_progress" not in [LOGIT_FEATURES[k] for k in kept]
    _, guesses = _design_readers(0, env_name="env1")
    model = fit_logit(env, guesses)
    assert list(model.parameters) == [LOGIT_FEATURES[k] for k in kept] == list(model.intervals)
    for low, high in model.intervals.values():
        assert high - low < 5  # identified: no flat direction left
    # every goal of env2 is at its own distance from the start: all four weights are kept
    assert identifiable_features(get_preset("env2")) == tuple(range(len(LOGIT_FEATURES)))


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


def test_the_lapse_has_its_profile_interval_too() -> None:
    """Issue 10 item 7 shows every parameter with its interval: the lapse's 95 % profile
    interval (rationality maximised out) ends where the profile crosses, and covers the true
    0.05 about 95 % of the time."""
    covered = 0
    for seed in range(20):
        env, guesses = _design_readers(seed)
        model = fit_boltzmann(env, guesses)
        low, high = model.intervals["lapse"]
        assert 0.0 <= low <= model.parameters["lapse"] <= high <= MAX_LAPSE
        covered += low <= 0.05 <= high
        if seed < 3 and low > 0:
            counts = guesses.counts(env.n_cells, env.n_goals)
            progress, log_prior = _design_utilities(env)
            p = special.softmax(
                np.linspace(0, MAX_RATIONALITY, 20001)[:, None, None] * progress[None] + log_prior[None, None, :], axis=2
            )
            table = (1 - low) * p + low / env.n_goals
            with np.errstate(divide="ignore"):
                profile = float((-(counts[None] * np.log(table)).sum(axis=(1, 2))).min())
            assert profile + model.log_likelihood == pytest.approx(CHI2_95, abs=0.1)
    assert covered >= 17, covered
