"""Physics of the reference rig against closed forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.config import reference_rig
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import static_deflection_mm
from feedvib.plant.params import nominal_params, sample_params


def frictionless(accel_limit_mm_s2: float = 10_000.0):
    cfg = reference_rig()
    axis = dataclasses.replace(cfg.axis, coulomb_mm_s2=0.0, viscous_1_s=0.0,
                               accel_limit_mm_s2=accel_limit_mm_s2)
    return cfg.replace(axis=axis)


def mode_response_exponential_accel(t, a0, tau, omega, zeta, gain):
    """q of q̈ + 2ζωq̇ + ω²q = −γ a0 e^{−t/τ}, q(0) = q̇(0) = 0 (closed form)."""
    lam = -1.0 / tau
    c = -gain * a0 / (lam**2 + 2 * zeta * omega * lam + omega**2)
    wd = omega * np.sqrt(1 - zeta**2)
    sigma = zeta * omega
    # Homogeneous part cancels the particular solution's initial value and slope.
    a = -c
    b = (sigma * a - c * lam) / wd
    return c * np.exp(lam * t) + np.exp(-sigma * t) * (a * np.cos(wd * t) + b * np.sin(wd * t))


def mode_response_constant_accel(t, accel, omega, zeta, gain):
    """q under a constant acceleration step, from rest (closed form)."""
    wd = omega * np.sqrt(1 - zeta**2)
    static = -gain * accel / omega**2
    return static * (1 - np.exp(-zeta * omega * t) * (np.cos(wd * t)
                                                      + zeta / np.sqrt(1 - zeta**2)
                                                      * np.sin(wd * t)))


def test_velocity_step_in_lag_regime_matches_closed_form():
    cfg = frictionless(accel_limit_mm_s2=1e9)
    plant = BatchPlant.from_config(cfg)
    plant.reset(100.0)
    v_step, tau = 50.0, cfg.axis.tau_v_s
    omega, zeta = 2 * np.pi * 12.0, 0.02
    t, y, v = [], [], []
    for k in range(10):
        out = plant.step(np.array([v_step]), np.arange(1, 21))[0]
        t.append((k * 20 + np.arange(1, 21)) * 1e-3)
        y.append(out[:, 2])
        v.append(out[:, 1])
    t, y, v = map(np.concatenate, (t, y, v))
    np.testing.assert_allclose(v, v_step * (1 - np.exp(-t / tau)), atol=1e-9)
    expected = mode_response_exponential_accel(t, v_step / tau, tau, omega, zeta, 1.0)
    np.testing.assert_allclose(y, expected, atol=1e-9)


def test_saturated_acceleration_matches_closed_form():
    cfg = frictionless()
    plant = BatchPlant.from_config(cfg)
    plant.reset(100.0)
    out = plant.step(np.array([400.0]), np.arange(21))[0]
    t = np.arange(21) * 1e-3
    # |400 − v| > a·τ = 80 mm/s for the first 32 ms: constant acceleration throughout.
    np.testing.assert_allclose(out[:, 1], 10_000.0 * t, atol=1e-9)
    np.testing.assert_allclose(out[:, 0], 100.0 + 0.5 * 10_000.0 * t**2, atol=1e-9)
    expected = mode_response_constant_accel(t, 10_000.0, 2 * np.pi * 12.0, 0.02, 1.0)
    np.testing.assert_allclose(out[:, 2], expected, atol=1e-9)


def test_step_equals_cycle_by_cycle_stepping():
    cfg = reference_rig()
    rng = np.random.default_rng(3)
    params = sample_params(cfg.replace(randomize=dataclasses.replace(
        cfg.randomize, freq_hz=(4.0, 30.0), damping=(0.005, 0.1), second_mode_prob=0.5)),
        rng, 8)
    fast = BatchPlant(params, 0.001, 20)
    slow = BatchPlant(params, 0.001, 1)
    fast.reset(250.0)
    slow.reset(250.0)
    for step in range(60):
        cmd = rng.uniform(-400, 400, 8) * (1.0 if step % 5 == 0 else 0.2)
        samples = fast.step(cmd, np.arange(21))
        trace = [slow.state[:, [0, 1]].copy()]
        ys = [slow.deflection_mm.copy()]
        for _ in range(20):
            slow.step(cmd)
            trace.append(slow.state[:, [0, 1]].copy())
            ys.append(slow.deflection_mm.copy())
        np.testing.assert_allclose(fast.state, slow.state, atol=1e-8)
        np.testing.assert_allclose(samples[:, :, 2], np.stack(ys, 1), atol=1e-8)
        np.testing.assert_allclose(samples[:, :, :2], np.stack(trace, 1), atol=1e-8)


def test_steady_acceleration_gives_static_deflection():
    cfg = frictionless(accel_limit_mm_s2=2_000.0)
    cfg = cfg.replace(modes=(dataclasses.replace(cfg.modes[0], damping=0.5),))
    plant = BatchPlant.from_config(cfg, params=nominal_params(cfg))
    plant.reset(10.0)
    # A large command keeps the drive saturated at 2000 mm/s² for 0.19 s; a well-damped mode
    # has settled to its static deflection −γa/ω² after 0.18 s (e^{−ζωt} ≈ 0.1 %).
    for _ in range(9):
        plant.step(np.array([400.0]))
    static = static_deflection_mm(plant.params, np.array([2000.0]))[0]
    assert plant.deflection_mm[0] == pytest.approx(static, rel=2e-3)


def test_end_stop_stops_the_carriage():
    plant = BatchPlant.from_config(reference_rig())
    plant.reset(499.0)
    for _ in range(5):
        plant.step(np.array([400.0]))
    assert plant.position_mm[0] == pytest.approx(500.0)
    assert plant.velocity_mm_s[0] == 0.0


@pytest.mark.parametrize("command_mm_s", [-0.1, 0.05, 0.15])
def test_friction_never_drives_the_axis_against_a_small_command(command_mm_s):
    plant = BatchPlant.from_config(reference_rig())
    plant.reset(250.0)
    for _ in range(20):
        plant.step(np.array([command_mm_s]))
    moved = plant.position_mm[0] - 250.0
    # Commands below τ·coulomb = 0.16 mm/s are held by friction; none move backwards.
    assert moved * command_mm_s >= 0.0
    assert abs(moved) < 1e-9
