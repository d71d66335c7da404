"""Stage 1 of the grey-box identification: the drive, from command to measured velocity.

First a first-order velocity loop (:func:`fit_translator` from the ARX start), then, when the
data ask for it, a second-order one (:func:`fit_loop_order`). The other stages are
:mod:`feedvib.surrogate.greybox`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.optimize

from feedvib.config import MAX_ACCEL_LAG_RATIO
from feedvib.surrogate.data import FitData
from feedvib.surrogate.greybox_model import DriveEstimate
from feedvib.surrogate.greybox_problem import Problem, central_jacobian, drive_steps

#: A second-order velocity loop is fitted in place of the first-order one when it removes at
#: least this fraction of the velocity residual ...
MIN_LOOP_RSS_REDUCTION = 0.3
#: ... with an acceleration lag of at least this, s (a shorter one is below what a 1 ms cycle
#: resolves).
MIN_ACCEL_LAG_S = 3e-4
#: Starts of the second-order fit, as multiples of the first-order fit's τ: the velocity
#: loop's τ ...
SECOND_ORDER_TAU_FACTORS = (0.8, 1.2, 1.8, 2.5, 3.5)
#: ... and its acceleration lag; the best start of every command delay is refined.
SECOND_ORDER_LAG_FACTORS = (0.15, 0.3, 0.6, 1.0, 1.6)


def fit_translator(problem: Problem, guess: DriveEstimate, max_nfev: int = 100
                   ) -> tuple[DriveEstimate, dict[str, Any]]:
    """Stage 1: least squares of the simulated velocity, from ``guess``."""
    def residual(x: np.ndarray) -> np.ndarray:
        return problem.velocity_residual(problem.motion(DriveEstimate.from_coords(x)))

    sol = scipy.optimize.least_squares(
        residual, guess.coords(), jac=lambda x: central_jacobian(residual, x, drive_steps(x)),
        method="trf", x_scale="jac", xtol=1e-10, ftol=1e-10, max_nfev=max_nfev)
    return DriveEstimate.from_coords(sol.x), {"nfev": int(sol.nfev), "cost": float(sol.cost)}


def fit_loop_order(data: list[FitData], masks: list[np.ndarray], delay: int,
                   first: DriveEstimate, first_info: dict[str, Any],
                   loop_order: int | str = "auto"
                   ) -> tuple[DriveEstimate, int, dict[str, Any]]:
    """Stage 1b: a second-order velocity loop instead of the fitted first-order one?

    The first-order fit's τ is biased (it stands for both lags) and so is its command delay
    (the acceleration lag looks like a delay of a few cycles). So the second-order fit tries
    every delay from 0 to that one, from a grid of lags around the first-order τ ranked by one
    simulation each, and refines the best start of every delay. With ``"auto"`` it
    is taken only when it removes at least :data:`MIN_LOOP_RSS_REDUCTION` of the velocity
    residual with a lag of at least :data:`MIN_ACCEL_LAG_S`: on a first-order drive the extra
    lag shrinks towards 0 and buys almost nothing. A loop damped below 0.71 (τ_a > τ/2) is
    not taken, whatever was asked: no rig file accepts it
    (:data:`feedvib.config.MAX_ACCEL_LAG_RATIO`); the report says why.

    :param delay: the command delay the first-order fit was made with, cycles.
    :param loop_order: 1, 2 or ``"auto"``.
    :returns: the chosen drive, its command delay and what was compared.
    """
    if loop_order == 1:
        return first, delay, {"chosen": 1, "requested": 1}
    delays = range(min(delay, 0), max(delay, 0) + 1)
    problems = {trial: Problem(data, masks, command_delay=trial) for trial in delays}
    def simulation_error(problem: Problem, start: DriveEstimate) -> float:
        r = problem.velocity_residual(problem.motion(start))
        return float(r @ r)

    starts = [dataclasses.replace(first, tau_v_s=first.tau_v_s * tau_factor,
                                  tau_accel_s=first.tau_v_s * lag_factor)
              for tau_factor in SECOND_ORDER_TAU_FACTORS
              for lag_factor in SECOND_ORDER_LAG_FACTORS]
    tries = []
    for trial, problem in problems.items():
        # The first of equals, as a sort would keep it.
        start = min(starts, key=lambda s, p=problem: simulation_error(p, s))
        second, info = fit_translator(problem, start)
        tries.append((info["cost"], trial, second, info))
    cost, second_delay, second, _ = min(tries, key=lambda t: t[0])
    reduction = 1.0 - cost / max(first_info["cost"], 1e-300)
    report = {"requested": loop_order, "rss_reduction": float(reduction),
              "tau_accel_s": second.tau_accel_s, "command_delay_cycles": second_delay,
              "nfev": int(sum(t[3]["nfev"] for t in tries))}
    take = loop_order == 2 or (reduction >= MIN_LOOP_RSS_REDUCTION
                               and second.tau_accel_s >= MIN_ACCEL_LAG_S)
    if take and second.tau_accel_s > MAX_ACCEL_LAG_RATIO * second.tau_v_s:
        # A rig file refuses such a loop (the safety envelope does not cover it): say so.
        take = False
        report["rejected"] = (f"the loop is damped below 0.71 (τ_a {1e3 * second.tau_accel_s:.3g}"
                              f" ms > τ/2 = {500 * second.tau_v_s:.3g} ms): retune the drive")
    report["chosen"] = 2 if take else 1
    return (second, second_delay, report) if take else (first, delay, report)
