"""Policy shaping's C estimated from people's guesses, and a snippet's labels."""

from __future__ import annotations

import numpy as np

from legibility.environment import get_preset
from legibility.human_model import (
    Guesses,
    boltzmann_table,
    guess_consistency,
    snippet_label,
    target_guesses_of,
)

ENV = get_preset("env1")


def test_the_share_of_guesses_naming_the_most_likely_goal_leaves_ties_out():
    table = boltzmann_table(ENV, 1.0, 0.0)
    start = ENV.start_index
    assert np.isclose(table[start, 0], table[start, 1])  # env1's start: both goals equally likely
    near_target = ENV.index((3, 7))
    assert int(np.argmax(table[near_target])) == ENV.target
    guesses = Guesses.of([start, start, near_target, near_target, near_target], [0, 1, ENV.target, ENV.target, 1])
    estimate = guess_consistency(ENV, guesses)
    assert estimate.guesses == 3 and estimate.consistency == 2 / 3
    assert guess_consistency(ENV, Guesses.of([start], [0])).consistency is None
    assert guess_consistency(ENV, Guesses.of([], [])).guesses == 0


def test_each_guess_labels_the_step_and_the_share_gives_the_count_back():
    assert snippet_label(target_guesses=3, guesses=4) == 2
    assert snippet_label(target_guesses=0, guesses=1) == -1
    for n in range(1, 30):
        for k in range(n + 1):
            assert target_guesses_of(k / n, n) == k
