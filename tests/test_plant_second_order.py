"""A second-order velocity loop (``axis.tau_accel_s`` > 0) against closed forms and an ODE
solver."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.integrate

from feedvib.config import reference_rig
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import continuous_model, coulomb_deceleration
from feedvib.plant.params import nominal_params, sample_params


def second_order_rig(tau_accel_s: float = 0.003, accel_limit_mm_s2: float = 10_000.0,
                     coulomb_mm_s2: float = 0.0, viscous_1_s: float = 0.0):
    cfg = reference_rig()
    axis = dataclasses.replace(cfg.axis, tau_accel_s=tau_accel_s, coulomb_mm_s2=coulomb_mm_s2,
                               viscous_1_s=viscous_1_s, accel_limit_mm_s2=accel_limit_mm_s2)
    # Not validated: the plant also simulates loops damped below what a rig file accepts
    # (the overshooting case below).
    return dataclasses.replace(cfg, axis=axis)


def test_lag_regime_step_response_is_the_second_order_closed_form():
    # 1/(τ τ_a s² + τ s + 1) with τ = 8 ms, τ_a = 3 ms: ω_v = 204 rad/s, ζ_v = 0.816.
    cfg = second_order_rig(tau_accel_s=0.003, accel_limit_mm_s2=1e9)
    plant = BatchPlant.from_config(cfg)
    plant.reset(100.0)
    v_step = 50.0
    out = np.concatenate([plant.step(np.array([v_step]), np.arange(1, 21))[0]
                          for _ in range(5)])
    t = np.arange(1, 101) * 1e-3
    tau, tau_a = cfg.axis.tau_v_s, cfg.axis.tau_accel_s
    omega = 1.0 / np.sqrt(tau * tau_a)
    zeta = 0.5 * np.sqrt(tau / tau_a)
    omega_d = omega * np.sqrt(1.0 - zeta**2)
    expected = v_step * (1 - np.exp(-zeta * omega * t) * (
        np.cos(omega_d * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(omega_d * t)))
    np.testing.assert_allclose(out[:, 1], expected, atol=1e-9)


def test_saturated_acceleration_rises_with_the_current_loop_lag():
    cfg = second_order_rig(tau_accel_s=0.004)
    plant = BatchPlant.from_config(cfg)
    plant.reset(100.0)
    out = plant.step(np.array([400.0]), np.arange(21))[0]
    t = np.arange(21) * 1e-3
    # |400 − v| stays above a·τ = 80 mm/s: a(t) = a_max (1 − e^{−t/τ_a}).
    tau_a = 0.004
    expected_v = 10_000.0 * (t - tau_a * (1 - np.exp(-t / tau_a)))
    np.testing.assert_allclose(out[:, 1], expected_v, atol=1e-9)


def ode_reference(cfg, commands_mm_s, cycles_per_step):
    """The plant's rule integrated by an ODE solver, regime fixed at each cycle's start."""
    params = nominal_params(cfg)
    a_lag, b_lag = (m[0] for m in continuous_model(params, saturated=False))
    a_sat, b_sat = (m[0] for m in continuous_model(params, saturated=True))
    axis, dt = cfg.axis, cfg.timing.plc_cycle_s
    band = axis.accel_limit_mm_s2 * axis.tau_v_s
    state = np.zeros(a_lag.shape[0])
    state[0] = 250.0
    trace = [state]
    for cmd in commands_mm_s:
        friction = np.sign(cmd) * min(axis.coulomb_mm_s2, abs(cmd) / axis.tau_v_s)
        for _ in range(cycles_per_step):
            error = cmd - state[1]
            if abs(error) > band:
                a, b, u = a_sat, b_sat, np.array([np.sign(error) * axis.accel_limit_mm_s2,
                                                  friction])
            else:
                a, b, u = a_lag, b_lag, np.array([cmd, friction])
            sol = scipy.integrate.solve_ivp(lambda _, s, a=a, b=b, u=u: a @ s + b @ u,
                                            (0.0, dt), state, rtol=1e-11, atol=1e-11)
            state = sol.y[:, -1]
            trace.append(state)
    return np.array(trace)


def test_overshooting_loop_saturates_again_as_an_ode_solver_says():
    # ζ_v = ½√(8/40) = 0.22 and a 16 mm/s saturation band: after a saturated start the
    # lagging acceleration carries the velocity past the command by more than the band, so a
    # step lags and then saturates the other way.
    cfg = second_order_rig(tau_accel_s=0.04, accel_limit_mm_s2=2_000.0, coulomb_mm_s2=20.0,
                           viscous_1_s=0.2)
    cfg = dataclasses.replace(cfg, modes=(
        dataclasses.replace(cfg.modes[0], freq_hz=9.0, damping=0.01),
        dataclasses.replace(cfg.modes[0], freq_hz=33.0, damping=0.03, gain=0.3)))
    commands = np.array([100.0] * 8 + [0.0] * 4 + [-60.0] * 4)
    expected = ode_reference(cfg, commands, 20)
    plant = BatchPlant.from_config(cfg)
    plant.reset(250.0)
    states = [plant.state[0].copy()]
    samples = []
    for cmd in commands:
        samples.append(plant.step(np.array([cmd]), np.arange(1, 21))[0])
        states.append(plant.state[0].copy())
    np.testing.assert_allclose(np.array(states), expected[::20], atol=1e-6)
    deflection = expected[1:, 2] + expected[1:, 4]
    np.testing.assert_allclose(np.concatenate(samples)[:, 2], deflection, atol=1e-7)
    velocity_error = np.repeat(commands, 20) - expected[:-1, 1]
    band = cfg.axis.accel_limit_mm_s2 * cfg.axis.tau_v_s
    saturated = np.abs(velocity_error) > band
    # The case this test is for: a step whose cycles go lag → saturated after lag.
    per_step = saturated.reshape(-1, 20)
    assert any(np.any(row[1:] & ~row[:-1]) for row in per_step)


def test_two_product_step_equals_stepping_every_cycle():
    # A batch of loops from well damped (ζ_v 1.0) to overshooting (0.22), driven by random
    # commands: the tabulated step and the cycle-by-cycle rule take the same regimes.
    cfg = second_order_rig(coulomb_mm_s2=20.0, viscous_1_s=0.2, accel_limit_mm_s2=4_000.0)
    params = nominal_params(cfg, 6)
    params.tau_accel_s = cfg.axis.tau_v_s / (4 * np.array([1.0, 0.9, 0.7, 0.5, 0.3, 0.22])**2)
    plant = BatchPlant.from_config(cfg, params)
    plant.reset(250.0)
    rng = np.random.default_rng(11)
    cycles = np.arange(21)
    fell_back = kept = 0
    for _ in range(60):
        cmd = rng.uniform(-400.0, 400.0, 6) * rng.integers(0, 2, 6)
        friction = coulomb_deceleration(cmd, params.coulomb_mm_s2, params.tau_v_s)
        expected_state, expected_samples = plant._step_each_cycle(np.arange(6), cmd, friction,
                                                                  cycles)
        band = params.accel_limit_mm_s2 * params.tau_v_s
        error = cmd[:, None] - expected_samples[:, :-1, 1]
        sat = np.abs(error) > band[:, None]
        # Lag → saturation inside a step is what the cycle-by-cycle fallback is for.
        back = (sat[:, 1:] & ~sat[:, :-1]).any(axis=1)
        fell_back += int(back.sum())
        kept += int((~back).sum())
        samples = plant.step(cmd, cycles)
        np.testing.assert_allclose(plant.state, expected_state, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(samples, expected_samples, rtol=1e-9, atol=1e-9)
    assert fell_back > 0 and kept > fell_back


def test_tiny_current_lag_tends_to_the_first_order_loop():
    first = reference_rig()
    second = second_order_rig(tau_accel_s=1e-6, coulomb_mm_s2=first.axis.coulomb_mm_s2,
                              viscous_1_s=first.axis.viscous_1_s)
    plants = [BatchPlant.from_config(cfg) for cfg in (first, second)]
    rng = np.random.default_rng(5)
    for plant in plants:
        plant.reset(250.0)
    for _ in range(40):
        cmd = np.array([rng.uniform(-400.0, 400.0)])
        for plant in plants:
            plant.step(cmd)
        # The lag shifts the drive by about τ_a = 1 µs: position within 1 µm, velocity
        # within 0.5 mm/s (a·τ_a at 10,000 mm/s² is 0.01 mm/s; regime switches are a cycle
        # apart at worst).
        assert abs(plants[1].position_mm[0] - plants[0].position_mm[0]) < 1e-3
        assert abs(plants[1].velocity_mm_s[0] - plants[0].velocity_mm_s[0]) < 0.5
        assert plants[1].deflection_mm[0] == pytest.approx(plants[0].deflection_mm[0], rel=2e-3)


def test_single_rig_path_equals_the_batch_path():
    cfg = second_order_rig(tau_accel_s=0.005, coulomb_mm_s2=20.0, viscous_1_s=0.2)
    one, batch = BatchPlant.from_config(cfg), BatchPlant.from_config(cfg)
    one.reset(250.0)
    batch.reset(250.0)
    for cmd in (400.0, 400.0, 120.0, -300.0, 0.0):
        state, samples = one.advance_one(cmd, np.arange(21))
        expected = batch.step(np.array([cmd]), np.arange(21))[0]
        np.testing.assert_allclose(state, batch.state[0], atol=1e-12)
        np.testing.assert_allclose(np.array(samples).reshape(-1, 3), expected, atol=1e-12)


def test_end_stop_also_stops_the_drive_acceleration():
    plant = BatchPlant.from_config(second_order_rig())
    plant.reset(499.0)
    for _ in range(5):
        plant.step(np.array([400.0]))
    assert plant.position_mm[0] == pytest.approx(500.0)
    assert plant.state[0, 1] == 0.0 and plant.state[0, -1] == 0.0


def test_randomised_current_lag_is_drawn_in_its_range():
    cfg = second_order_rig(tau_accel_s=0.003)
    cfg = cfg.replace(randomize=dataclasses.replace(cfg.randomize, tau_accel_s=(0.002, 0.006)))
    params = sample_params(cfg.validate(), np.random.default_rng(0), 64)
    assert params.second_order
    assert 0.002 <= params.tau_accel_s.min() and params.tau_accel_s.max() <= 0.006


def test_a_batch_never_mixes_loop_orders():
    params = nominal_params(second_order_rig(), batch_size=2)
    params.tau_accel_s[1] = 0.0
    with pytest.raises(ConfigError, match="mixes first- and second-order"):
        BatchPlant(params, 0.001, 20)
    cfg = reference_rig()
    with pytest.raises(ConfigError, match="axis.tau_accel_s above 0"):
        cfg.replace(randomize=dataclasses.replace(cfg.randomize,
                                                  tau_accel_s=(0.002, 0.004))).validate()
