"""The optimal move on a second-order velocity loop: rest on the simulator, velocity and
acceleration within their bands of rest (docs/design.md §3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.config import reference_rig
from feedvib.control.moves import model_plant, simulate_commands
from feedvib.control.optimal import REST_VELOCITY_MM_S, OptimalPlanner
from feedvib.control.robust_optimal import RobustOptimalPlanner
from feedvib.plant.model import mode_deflection


def second_order(tau_accel_s: float, **axis):
    cfg = reference_rig()
    return cfg.replace(axis=dataclasses.replace(cfg.axis, tau_accel_s=tau_accel_s, **axis))


def assert_rest_at(cfg, commands, distance, tol_mm=1e-3):
    """At the target and at rest within the planner's bands of rest (|v| and |τ_a·a| at most
    REST_VELOCITY_MM_S): what is left rings below 1 µm, 50× below the vibration tolerance."""
    states = simulate_commands(model_plant(cfg), commands, tail_steps=50)[0]
    tail = states[len(commands):]
    band = REST_VELOCITY_MM_S * 1.01  # the solver meets a bound to ~1e-8 of it
    assert abs(tail[0, 1]) <= band
    assert abs(cfg.axis.tau_accel_s * tail[0, -1]) <= band
    assert np.abs(tail[:, 0] - distance).max() < tol_mm
    assert np.abs(mode_deflection(tail, cfg.max_modes)).max() < tol_mm < cfg.task.vibration_tol_mm


@pytest.mark.parametrize("tau_accel_s", [0.002, 0.004])
@pytest.mark.parametrize("distance", [20.0, -150.0, 310.0])
def test_second_order_model_comes_to_rest_at_the_target(tau_accel_s, distance):
    cfg = second_order(tau_accel_s)
    move = OptimalPlanner(cfg).solve(distance)
    assert np.all(np.abs(move.commands_mm_s) <= cfg.limits.velocity_mm_s + 1e-9)
    assert move.verify_error < 1e-5
    assert_rest_at(cfg, move.commands_mm_s, distance)
    # It brakes with a reverse command, as on a first-order loop.
    assert np.sign(distance) * move.commands_mm_s[-1] < 0


@pytest.mark.parametrize("distance", [20.0, 150.0])
def test_the_extra_lag_costs_a_step_or_two_and_never_saves_any(distance):
    first = OptimalPlanner(reference_rig()).solve(distance).n_steps
    for lag in (0.0005, 0.001, 0.002, 0.004):
        assert first <= OptimalPlanner(second_order(lag)).solve(distance).n_steps <= first + 2


def test_frictionless_second_order_loop_is_planned_too():
    cfg = second_order(0.004, coulomb_mm_s2=0.0)
    move = OptimalPlanner(cfg).solve(63.0)
    assert_rest_at(cfg, move.commands_mm_s, 63.0)


def test_robust_move_on_a_second_order_loop_is_calm_off_the_model():
    cfg = second_order(0.004)
    move = RobustOptimalPlanner(cfg, 0.1).solve(100.0)
    assert move.verify_error < 1e-5
    assert_rest_at(cfg, move.commands_mm_s, 100.0)
    shifted = cfg.replace(modes=(dataclasses.replace(cfg.modes[0],
                                                     freq_hz=cfg.modes[0].freq_hz * 1.1),))
    nominal = OptimalPlanner(cfg).solve(100.0)
    residual = {}
    for name, m in (("robust", move), ("nominal", nominal)):
        states = simulate_commands(model_plant(shifted), m.commands_mm_s, tail_steps=50)[0]
        residual[name] = np.abs(mode_deflection(states[m.n_steps:], 1)).max()
    assert residual["robust"] < 0.5 * residual["nominal"]
