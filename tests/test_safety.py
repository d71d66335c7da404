"""The safety envelope: no command sequence drives the axis past a soft limit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.bench_envelope import drive, worst_excursion_mm
from feedvib.config import reference_rig
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.safety import Braking, clamp_velocity, clamp_velocity_one, stopping_speed_mm_s

CFG = reference_rig()
BRAKING = Braking.of_axis(CFG.axis, CFG.timing.control_step_s)
INSIDE_MM = 1e-6
"""How far past a soft limit the tests allow (round-off)."""


def test_nan_and_inf_become_stop_and_limits_hold():
    cmd = clamp_velocity(np.array([np.nan, np.inf, -np.inf, 1e6, -1e6, 100.0]), 250.0,
                         CFG.limits, BRAKING, 0.0, 0.0)
    np.testing.assert_array_equal(cmd, [0.0, 0.0, 0.0, 400.0, -400.0, 100.0])


@pytest.mark.parametrize("state", [(np.nan, 0.0, 0.0), (250.0, np.nan, 0.0),
                                   (250.0, 0.0, np.nan), (250.0, np.inf, 0.0)])
def test_a_state_that_is_not_a_number_stops_the_axis(state):
    position, velocity, acceleration = state
    braking = Braking(10_000.0, 0.008, 0.002, 0.02)
    assert clamp_velocity(100.0, position, CFG.limits, braking, velocity, acceleration) == 0.0
    assert clamp_velocity_one(100.0, position, CFG.limits, braking, velocity,
                              acceleration) == 0.0


def test_no_motion_allowed_beyond_a_soft_limit():
    lim = CFG.limits
    assert clamp_velocity(50.0, lim.soft_max_mm + 1.0, lim, BRAKING, 0.0, 0.0) == 0.0
    assert clamp_velocity(-50.0, lim.soft_min_mm - 1.0, lim, BRAKING, 0.0, 0.0) == 0.0
    # Moving back inside is allowed.
    assert clamp_velocity(-50.0, lim.soft_max_mm + 1.0, lim, BRAKING, 0.0, 0.0) == -50.0


def _still_rig(tau_v_s: float, tau_accel_s: float, accel_limit_mm_s2: float):
    """The reference rig with another drive, no friction and no ringing (closed forms)."""
    axis = dataclasses.replace(CFG.axis, tau_v_s=tau_v_s, tau_accel_s=tau_accel_s,
                               accel_limit_mm_s2=accel_limit_mm_s2, coulomb_mm_s2=0.0,
                               viscous_1_s=0.0)
    modes = (dataclasses.replace(CFG.modes[0], gain=0.0),)
    return CFG.replace(axis=axis, modes=modes).validate()


def _travel_mm(cfg, v0: float, u: float, steps: int = 30) -> float:
    """Travel of the rig's plant from ``v0`` (at steady state), commanding ``u`` for one
    control step and 0 after."""
    plant = BatchPlant.from_config(cfg)
    plant.reset(100.0)
    for _ in range(60):
        plant.step(np.array([v0]))
    start = float(plant.position_mm[0])
    plant.step(np.array([u]))
    for _ in range(steps):
        plant.step(np.array([0.0]))
    return float(plant.position_mm[0]) - start


def test_the_travel_terms_are_the_first_order_closed_forms():
    # Linear lag (|u − v| below a·τ throughout): u·T + τ·v₀ exactly.
    cfg = _still_rig(0.008, 0.0, 10_000.0)
    t, tau = cfg.timing.control_step_s, 0.008
    assert _travel_mm(cfg, 60.0, 40.0) == pytest.approx(40.0 * t + tau * 60.0, abs=2e-4)
    # Catching up from 200 down to 40 mm/s saturates: (v₀ − u − a·τ)²/(2a) more (the band
    # is reached 8 ms into the step, and the stop from below a·τ is linear again).
    a = 10_000.0
    linear = 40.0 * t + tau * 200.0
    catch_up = (200.0 - 40.0 - a * tau) ** 2 / (2 * a)
    assert _travel_mm(cfg, 200.0, 40.0) == pytest.approx(linear + catch_up, abs=2e-3)
    # The stopping speed of that room is that command (the bound is tight there, up to
    # the braking term the envelope adds for the stop from u).
    braking = Braking.of_axis(cfg.axis, t)
    room = linear + catch_up + 40.0**2 / (2 * 0.8 * a)
    assert float(stopping_speed_mm_s(room, 200.0, 0.0, braking)) == pytest.approx(40.0, rel=1e-9)


def test_a_second_order_loop_accelerating_toward_the_limit_travels_further():
    # Linear: u·T + τ·v₀ + τ·τ_a·a₀; the envelope counts the acceleration as τ_a·a₀ more
    # velocity, so that an accelerating drive gets less room than one at speed.
    braking = Braking(10_000.0, 0.008, 0.002, 0.02)
    at_speed = float(stopping_speed_mm_s(10.0, 100.0, 0.0, braking))
    accelerating = float(stopping_speed_mm_s(10.0, 100.0, 5_000.0, braking))
    decelerating = float(stopping_speed_mm_s(10.0, 100.0, -5_000.0, braking))
    assert accelerating < at_speed == decelerating
    assert accelerating == pytest.approx(
        float(stopping_speed_mm_s(10.0, 100.0 + 0.002 * 5_000.0, 0.0, braking)))


def _stays_inside(cfg, seed: int, cycles_per_step: int, measured_acceleration: bool = True,
                  n_rigs: int = 256, n_steps: int = 120) -> None:
    """Random requests on a batch of the rig (:func:`benchmarks.bench_envelope.
    worst_excursion_mm`): no carriage ever passes a soft limit."""
    worst = worst_excursion_mm(cfg, cycles_per_step, n_rigs, n_steps, seed,
                               acceleration_known=measured_acceleration)
    assert worst <= INSIDE_MM, f"{worst * 1e3:.3f} µm past a soft limit"


SEEDS = st.integers(0, 2**32 - 1)


@settings(max_examples=5, deadline=None)
@given(seed=SEEDS)
def test_any_command_sequence_stays_inside_the_soft_limits(seed):
    _stays_inside(CFG, seed, CFG.timing.cycles_per_step)


@settings(max_examples=10, deadline=None)
@given(seed=SEEDS, tau_v_s=st.floats(min_value=0.004, max_value=0.012),
       accel_limit_mm_s2=st.floats(min_value=5_000.0, max_value=20_000.0))
def test_fast_first_order_loops_stay_inside_the_soft_limits(seed, tau_v_s, accel_limit_mm_s2):
    # τ = 4 ms against a 20 ms step: the envelope without its catch-up term let such a drive
    # 0.12 mm past a soft limit.
    _stays_inside(drive(tau_v_s, None, accel_limit_mm_s2), seed, CFG.timing.cycles_per_step)


SECOND_ORDER = dict(tau_v_s=st.floats(min_value=0.004, max_value=0.012),
                    zeta_v=st.floats(min_value=0.71, max_value=1.0),
                    accel_limit_mm_s2=st.floats(min_value=5_000.0, max_value=20_000.0))


@settings(max_examples=10, deadline=None)
@given(seed=SEEDS, **SECOND_ORDER)
def test_second_order_loops_stay_inside_the_soft_limits(seed, tau_v_s, zeta_v,
                                                        accel_limit_mm_s2):
    cfg = drive(tau_v_s, zeta_v, accel_limit_mm_s2)
    _stays_inside(cfg, seed, cfg.timing.cycles_per_step)


@settings(max_examples=6, deadline=None)
@given(seed=SEEDS, **SECOND_ORDER)
def test_second_order_loops_stay_inside_at_the_plc_s_reaction(seed, tau_v_s, zeta_v,
                                                              accel_limit_mm_s2):
    # The PLC clamps every 1 ms cycle: without the drive's acceleration the envelope let a
    # loop of damping 0.71 0.45 mm past a soft limit there.
    _stays_inside(drive(tau_v_s, zeta_v, accel_limit_mm_s2), seed, 1, n_steps=60)


@settings(max_examples=5, deadline=None)
@given(seed=SEEDS, **SECOND_ORDER)
def test_unmeasured_acceleration_assumed_at_its_limit_stays_inside(seed, tau_v_s, zeta_v,
                                                                   accel_limit_mm_s2):
    # What SafeAxis does over ADS, where the drive's acceleration is not read.
    cfg = drive(tau_v_s, zeta_v, accel_limit_mm_s2)
    _stays_inside(cfg, seed, cfg.timing.cycles_per_step, measured_acceleration=False)


def test_the_envelope_is_close_not_only_safe():
    # Full speed at a limit, the request held: the carriage stops within 0.1 mm of it.
    cfg = drive(0.008, 0.8, 10_000.0)
    lim = cfg.limits
    braking = Braking.of_axis(cfg.axis, cfg.timing.control_step_s)
    plant = BatchPlant.from_config(cfg)
    plant.reset(300.0)
    for _ in range(100):
        plant.step(clamp_velocity(400.0, plant.position_mm, lim, braking, plant.velocity_mm_s,
                                  plant.loop_acceleration_mm_s2))
    assert lim.soft_max_mm - 0.1 < plant.position_mm[0] <= lim.soft_max_mm + INSIDE_MM


def test_a_loop_the_envelope_does_not_cover_is_refused():
    axis = dataclasses.replace(CFG.axis, tau_v_s=0.008, tau_accel_s=0.005)
    with pytest.raises(ConfigError, match="damped below 0.71"):
        CFG.replace(axis=axis).validate()


@settings(max_examples=200, deadline=None)
@given(cmd=st.one_of(st.floats(min_value=-1e6, max_value=1e6),
                     st.sampled_from([np.nan, np.inf, -np.inf])),
       position=st.floats(min_value=-10.0, max_value=510.0),
       velocity=st.floats(min_value=-400.0, max_value=400.0),
       acceleration=st.floats(min_value=-20_000.0, max_value=20_000.0),
       tau_accel_s=st.sampled_from([0.0, 0.002]), measured=st.booleans())
def test_scalar_clamp_equals_the_array_clamp(cmd, position, velocity, acceleration,
                                             tau_accel_s, measured):
    lim = CFG.limits
    braking = Braking(10_000.0, 0.008, tau_accel_s, 0.02)
    acceleration = acceleration if measured else None
    expected = float(clamp_velocity(cmd, position, lim, braking, velocity, acceleration))
    assert clamp_velocity_one(cmd, position, lim, braking, velocity, acceleration) == \
        pytest.approx(expected, abs=1e-9)
