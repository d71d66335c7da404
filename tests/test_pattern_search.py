"""The planner's search helpers against brute force on oracles whose answer is known."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from feedvib.control.pattern_search import bracketed_guess, drop_cruise, fewest_feasible


@given(answer=st.integers(1, 300), guess=st.integers(-5, 320), limit=st.integers(1, 300))
def test_fewest_feasible_is_the_threshold_of_a_monotone_oracle(answer, guess, limit):
    calls: list[int] = []

    def feasible(n: int) -> bool:
        assert 1 <= n <= limit, "asked outside 1..limit"
        calls.append(n)
        return n >= answer

    found = fewest_feasible(feasible, guess, limit)
    assert found == (answer if answer <= limit else None)
    start = min(max(guess, 1), limit)
    # Galloping: about two calls per doubling of the distance from the guess, plus the ends.
    assert len(calls) <= 2 * math.log2(abs(min(answer, limit) - start) + 1) + 3


def test_a_right_guess_costs_two_calls_and_the_first_step_one():
    calls: list[int] = []
    assert fewest_feasible(lambda n: calls.append(n) or n >= 12, 12, 100) == 12
    assert calls == [12, 11]
    calls.clear()
    assert fewest_feasible(lambda n: calls.append(n) or n >= 1, 1, 100) == 1
    assert calls == [1]  # nothing below one step to try


@given(known=st.dictionaries(st.floats(1.0, 500.0), st.integers(1, 60), max_size=6),
       distance=st.floats(1.0, 500.0), estimate=st.integers(1, 80))
def test_the_guess_stays_within_the_neighbours_lengths(known, distance, estimate):
    # Lengths of a monotone problem: a longer distance never needs fewer steps.
    ordered = dict(zip(sorted(known), sorted(known.values()), strict=True))
    guess = bracketed_guess(estimate, ordered, distance)
    below = [n for d, n in ordered.items() if d <= distance]
    above = [n for d, n in ordered.items() if d >= distance]
    assert max(below, default=1) <= guess <= min(above, default=200)
    if max(below, default=1) <= estimate <= min(above, default=200):
        assert guess == estimate


def test_drop_cruise_takes_lag_steps_from_the_middle_of_the_longest_run():
    pattern = np.array([3, 0, 0, 2, 0, 0, 0, 0, -4, 0, 1])
    np.testing.assert_array_equal(drop_cruise(pattern, 10), [3, 0, 0, 2, 0, 0, 0, -4, 0, 1])
    shortened = drop_cruise(pattern, 6)
    np.testing.assert_array_equal(shortened[shortened != 0], [3, 2, -4, 1])
    assert len(shortened) == 6
    assert drop_cruise(pattern, 3) is None  # four saturated steps can not fit in three
