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


def test_robust_move_on_a_slow_second_order_axis_is_as_short_as_feasible():
    """A 4.1 Hz, ζ 0.006 mode on a 10.3 + 4.2 ms loop (family axis 102): HiGHS's interior
    point gave up on some of these LPs ("numerical difficulties"), which counted as
    infeasible, so feasibility was not monotone in N and the search returned 143 steps where
    68 are feasible. The dual simplex decides those now."""
    cfg = second_order(0.00416, tau_v_s=0.0103, accel_limit_mm_s2=9300.0)
    cfg = cfg.replace(modes=(dataclasses.replace(cfg.modes[0], freq_hz=4.138,
                                                 damping=0.0057),))
    planner = RobustOptimalPlanner(cfg, detune=0.2)
    move = planner.solve(363.7, room_mm=364.7)
    assert move.n_steps <= 72
    assert planner._solve(363.7, np.zeros(move.n_steps - 4, dtype=int), False, 364.7) is None
    assert_rest_at(cfg, move.commands_mm_s, 363.7, tol_mm=2e-3)


def test_the_dual_simplex_decides_where_the_interior_point_gives_up(monkeypatch):
    import scipy.optimize

    from feedvib.control import lp

    calls = []
    real = scipy.optimize.linprog

    def linprog(cost, method, **problem):
        calls.append(method)
        if method == "highs-ipm":
            return scipy.optimize.OptimizeResult(status=4, x=None)
        return real(cost, method=method, **problem)

    monkeypatch.setattr(scipy.optimize, "linprog", linprog)
    # min x0 + x1 with x0 + x1 ≥ 1, x0 = 0.25, 0 ≤ x ≤ 1: x = (0.25, 0.75).
    result = lp.solve_lp(np.ones(2), -np.ones((1, 2)), np.array([-1.0]),
                         np.array([[1.0, 0.0]]), np.array([0.25]), [(0, 1), (0, 1)])
    assert calls == ["highs-ipm", "highs-ds"]
    assert result.status == 0 and np.allclose(result.x, [0.25, 0.75])
