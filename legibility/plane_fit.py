"""The observer rationality that explains people's guesses on a plane (docs/plane.md).

Each answer is a point Q (where the agent was when the person answered: the point reached on the
trajectory at the fraction shown) and the goal the person named. Under the plane observer at
rationality a the person names g with P_a(g | S -> Q) (``Plane.goal_logits``), so the
log-likelihood of the answers is

    LL(a) = sum_i log P_a(guess_i | S -> Q_i),

concave in a (the logits are linear in a). A participant of a study with ``shown_goals`` saw
some goals only: their answers are read by the observer who knows those goals (``Plane.known``),
P_a renormalised over the goals shown (the others' logits masked to -inf, ``Answers.shown``).
The estimate maximises LL over 0 <= a <= a_max (scipy's bounded scalar search); the
profile-likelihood interval at level 95 % is every a with 2 (LL(a_hat) - LL(a)) <= chi2_1(0.95)
= 3.841. A uniform guesser names each of the G goals with 1 / G (each of the goals shown, with
shown goals): LL_uniform = -n log G (-sum_i log |shown_i|), and the likelihood-ratio statistic
2 (LL(a_hat) - LL_uniform) says how much better the observer predicts people than chance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, special, stats

from legibility.plane import Plane

#: The rationality is searched on [0, MAX_RATIONALITY] (per unit of length: the grid analysis'
#: cap; a workspace measured in much smaller units may need a larger one, ``max_rationality``).
MAX_RATIONALITY = 50.0
#: The level of the profile-likelihood interval.
LEVEL = 0.95
#: The bounded search and the interval's ends are found to this.
RATIONALITY_TOLERANCE = 1e-7


@dataclass(frozen=True)
class Answers:
    """People's answers on one plane: the logits' ingredients, so LL(a) costs no geometry.

    ``values[i, g]`` is V_g(Q_i) - V_g(S) (how much closer answer i's point is to g than the start
    was, negated), ``guesses[i]`` the goal named, ``shown[i, g]`` whether answer i's participant saw
    goal g (None: everyone saw every goal)."""

    plane: Plane
    values: np.ndarray
    guesses: np.ndarray
    shown: np.ndarray | None = None

    @classmethod
    def at_points(
        cls, plane: Plane, points: np.ndarray, *, guesses: np.ndarray, shown: np.ndarray | None = None
    ) -> Answers:
        """Answers given at ``points`` (n, 2) naming ``guesses`` (n goal indices), each by a
        participant who saw the goals ``shown`` (n, G) marks (None: every goal)."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        guesses = np.asarray(guesses)
        if guesses.shape != (len(points),):
            raise ValueError(
                f"guesses: expected {len(points)} goal indices, one per point, got shape {guesses.shape}"
            )
        if len(guesses) and (
            not np.issubdtype(guesses.dtype, np.integer)
            or guesses.min() < 0
            or guesses.max() >= plane.n_goals
        ):
            raise ValueError(f"guesses: expected goal indices 0..{plane.n_goals - 1}")
        mask = None if shown is None else _shown_mask(shown, guesses=guesses, n_goals=plane.n_goals)
        return cls(
            plane=plane, values=plane.goal_values(points), guesses=guesses.astype(np.int64), shown=mask
        )

    @property
    def n(self) -> int:
        return len(self.guesses)

    def log_probabilities(self, rationality: float) -> np.ndarray:
        """log P_a(g | S -> Q_i), per answer (rows) and goal (columns)."""
        logits = self.plane.goal_logits(self.values, rationality=rationality)
        if self.shown is not None:  # a goal not shown has P = 0; the rest renormalise (Plane.known)
            logits = np.where(self.shown, logits, -np.inf)
        result: np.ndarray = special.log_softmax(logits, axis=1)
        return result

    def log_likelihoods(self, rationality: float) -> np.ndarray:
        """log P_a(guess_i | S -> Q_i), per answer."""
        if rationality < 0 or not math.isfinite(rationality):
            raise ValueError(f"rationality: expected a finite number >= 0, got {rationality!r}")
        if not self.n:
            return np.zeros(0)
        terms: np.ndarray = self.log_probabilities(rationality)[np.arange(self.n), self.guesses]
        return terms

    def log_likelihood(self, rationality: float) -> float:
        """LL(a) = sum_i log P_a(guess_i | S -> Q_i)."""
        return float(self.log_likelihoods(rationality).sum())

    def uniform_log_likelihood(self) -> float:
        """LL of a guesser who names each goal shown with 1 / (the goals shown)."""
        if self.shown is None:
            return -self.n * math.log(self.plane.n_goals)
        return -float(np.log(self.shown.sum(axis=1)).sum())


def _shown_mask(shown: np.ndarray, *, guesses: np.ndarray, n_goals: int) -> np.ndarray:
    """``shown`` as a boolean (n, G) mask, or a ValueError: each answer saw its guess, and two goals
    at least (as a study's shown_goals)."""
    mask = np.asarray(shown)
    if mask.shape != (len(guesses), n_goals) or mask.dtype != np.bool_:
        raise ValueError(
            f"shown: expected a boolean array of shape ({len(guesses)}, {n_goals}), got {mask.shape}"
        )
    if len(guesses) and not mask[np.arange(len(guesses)), guesses].all():
        i = int(np.flatnonzero(~mask[np.arange(len(guesses)), guesses])[0])
        raise ValueError(f"shown[{i}]: the guess, goal {int(guesses[i])}, was not shown")
    return mask


@dataclass(frozen=True)
class RationalityFit:
    """The maximum-likelihood rationality with its profile interval, and the likelihoods."""

    n: int
    rationality: float
    low: float
    high: float
    """``inf`` when LL stays within the threshold up to the search cap: the data bound a from below only."""
    log_likelihood: float
    uniform_log_likelihood: float
    lr_statistic: float
    """2 (LL(a_hat) - LL_uniform)."""
    p_value: float
    """Of the likelihood-ratio test against the uniform guesser when that guesser is the model at
    a = 0 (a uniform prior): a on its boundary, so the statistic is distributed as
    0.5 chi2_0 + 0.5 chi2_1 (Self & Liang 1987); NaN under another prior (not nested)."""
    at_cap: bool
    """The estimate is the search cap: people are more certain than a = max_rationality says."""


def _maximise(answers: Answers, *, cap: float) -> tuple[float, float]:
    """a_hat and LL(a_hat) on [0, cap]; the bounded search never evaluates its ends, so they are
    compared too (LL is concave: its maximum may sit on either)."""
    result = optimize.minimize_scalar(
        lambda a: -answers.log_likelihood(a), bounds=(0.0, cap), method="bounded",
        options={"xatol": RATIONALITY_TOLERANCE},
    )  # fmt: skip
    candidates = [
        (float(result.x), float(-result.fun)),
        (0.0, answers.log_likelihood(0.0)),
        (cap, answers.log_likelihood(cap)),
    ]
    return max(candidates, key=lambda c: c[1])


def fit_rationality(
    answers: Answers, *, level: float = LEVEL, max_rationality: float = MAX_RATIONALITY
) -> RationalityFit:
    """The rationality a in [0, max_rationality] that maximises the likelihood of the answers,
    its profile-likelihood interval at ``level``, and the comparison with a uniform guesser."""
    if answers.n == 0:
        raise ValueError("answers: no answers to fit a rationality to")
    best_a, best = _maximise(answers, cap=max_rationality)
    threshold = best - stats.chi2.ppf(level, 1) / 2.0

    def crossing(lo: float, hi: float) -> float:
        return float(
            optimize.brentq(
                lambda a: answers.log_likelihood(a) - threshold, lo, hi, xtol=RATIONALITY_TOLERANCE
            )
        )

    low = 0.0 if answers.log_likelihood(0.0) >= threshold else crossing(0.0, best_a)
    high = (
        math.inf
        if answers.log_likelihood(max_rationality) >= threshold
        else crossing(best_a, max_rationality)
    )
    uniform = answers.uniform_log_likelihood()
    statistic = max(2.0 * (best - uniform), 0.0)
    nested = bool(np.allclose(answers.plane.prior_weights, 1.0 / answers.plane.n_goals, rtol=0, atol=1e-12))
    return RationalityFit(
        n=answers.n,
        rationality=best_a,
        low=low,
        high=high,
        log_likelihood=best,
        uniform_log_likelihood=uniform,
        lr_statistic=statistic,
        p_value=(0.5 * float(stats.chi2.sf(statistic, 1)) if statistic > 0 else 1.0) if nested else math.nan,
        at_cap=best_a >= max_rationality * (1.0 - 1e-9),
    )


def draw_guesses(
    plane: Plane,
    points: np.ndarray,
    *,
    rationality: float,
    rng: np.random.Generator,
    shown: np.ndarray | None = None,
) -> np.ndarray:
    """Guesses drawn from the observer at ``rationality`` at ``points`` (n, 2), each over the goals
    ``shown`` marks (None: every goal): a population that is the model, for power analyses and for
    checking that the fit recovers a."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    first = np.zeros(len(points), dtype=np.int64) if shown is None else np.argmax(shown, axis=1)
    answers = Answers.at_points(plane, points, guesses=first, shown=shown)
    p = np.exp(answers.log_probabilities(rationality))
    cumulative = np.cumsum(p, axis=1)
    cumulative /= cumulative[:, -1:]  # ends on 1 exactly: a draw never lands past the last goal shown
    draws = rng.random(len(p))[:, None]
    guesses: np.ndarray = np.minimum((draws > cumulative).sum(axis=1), plane.n_goals - 1)
    return guesses
