"""The pure parts of the optimal planner's search over move lengths and regime patterns.

:class:`~feedvib.control.optimal.OptimalPlanner` asks an LP whether a pattern of N steps can
reach rest at the target. Around that oracle it searches for the fewest steps
(:func:`fewest_feasible`, started at :func:`bracketed_guess`) and shortens saturating
patterns (:func:`drop_cruise`); none of them needs the plant.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np


def fewest_feasible(feasible: Callable[[int], bool], guess: int, limit: int) -> int | None:
    """The smallest ``n`` in ``1..limit`` with ``feasible(n)``, for a ``feasible`` that is
    monotone (once true, true for every larger ``n``); None if ``feasible(limit)`` is false.

    Gallops from ``guess`` (down while feasible, or up until feasible, doubling the stride)
    and bisects the last stride: about ``2·log₂|answer − guess|`` calls, 2 when the guess is
    right.

    :param feasible: the oracle (``n ≥ 1``).
    :param guess: where to start, clipped to ``1..limit``.
    :param limit: the largest ``n`` tried (≥ 1).
    """
    guess = min(max(guess, 1), limit)
    stride = 1
    if feasible(guess):
        lo, hi = guess - 1, guess  # lo: the next to try below a feasible hi (0: none)
        while lo > 0 and feasible(lo):
            hi, stride = lo, 2 * stride
            lo = max(hi - stride, 0)
    else:
        lo = guess
        while True:
            if lo == limit:
                return None
            hi = min(lo + stride, limit)
            if feasible(hi):
                break
            lo, stride = hi, 2 * stride
    while hi - lo > 1:  # lo infeasible (or 0), hi feasible
        mid = (lo + hi) // 2
        if feasible(mid):
            hi = mid
        else:
            lo = mid
    return hi


def bracketed_guess(estimate: int, known: Mapping[float, int], distance_mm: float) -> int:
    """``estimate`` kept within the lengths ``known`` for the nearest shorter and longer
    distances (a longer move needs at least as many steps); :func:`fewest_feasible` clips it
    to its own range.

    :param estimate: the first guess, steps.
    :param known: distance (mm) → fewest steps found for it.
    :param distance_mm: the distance searched now.
    """
    shorter = [n for solved, n in known.items() if solved <= distance_mm]
    longer = [n for solved, n in known.items() if solved >= distance_mm]
    guess = max(estimate, max(shorter, default=1))
    return min(guess, min(longer, default=guess))


def drop_cruise(pattern: np.ndarray, length: int) -> np.ndarray | None:
    """``pattern`` shortened to ``length`` by dropping lag steps (0) from the cruise, the
    middle of the longest run of lag steps, one at a time; None if it has too few."""
    pattern = np.asarray(pattern)
    while len(pattern) > length:
        zero = np.flatnonzero(pattern == 0)
        if zero.size == 0:
            return None
        runs = np.split(zero, np.flatnonzero(np.diff(zero) != 1) + 1)
        run = max(runs, key=len)
        pattern = np.delete(pattern, run[len(run) // 2])
    return pattern
