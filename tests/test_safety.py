"""The safety envelope: no command sequence drives the axis past a soft limit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.safety import clamp_velocity, clamp_velocity_one

CFG = reference_rig()


def test_nan_and_inf_become_stop_and_limits_hold():
    cmd = clamp_velocity(np.array([np.nan, np.inf, -np.inf, 1e6, -1e6, 100.0]), 250.0,
                         CFG.limits, 10_000.0, 0.008, 0.02)
    np.testing.assert_array_equal(cmd, [0.0, 0.0, 0.0, 400.0, -400.0, 100.0])


def test_no_motion_allowed_beyond_a_soft_limit():
    lim = CFG.limits
    assert clamp_velocity(50.0, lim.soft_max_mm + 1.0, lim, 10_000.0, 0.008, 0.02) == 0.0
    assert clamp_velocity(-50.0, lim.soft_min_mm - 1.0, lim, 10_000.0, 0.008, 0.02) == 0.0
    # Moving back inside is allowed.
    assert clamp_velocity(-50.0, lim.soft_max_mm + 1.0, lim, 10_000.0, 0.008, 0.02) == -50.0


@settings(max_examples=60, deadline=None)
@given(
    start=st.floats(min_value=5.0, max_value=495.0),
    commands=st.lists(st.one_of(st.floats(min_value=-1e6, max_value=1e6),
                                st.sampled_from([np.nan, np.inf, -np.inf])),
                      min_size=1, max_size=40),
)
def test_any_command_sequence_stays_inside_the_soft_limits(start, commands):
    lim, axis = CFG.limits, CFG.axis
    plant = BatchPlant.from_config(CFG)
    plant.reset(start)
    for request in commands + [commands[-1]] * 40:
        cmd = clamp_velocity(request, plant.position_mm, lim, axis.accel_limit_mm_s2,
                             axis.tau_v_s, CFG.timing.control_step_s, plant.velocity_mm_s)
        plant.step(cmd)
        assert lim.soft_min_mm - 1e-6 <= plant.position_mm[0] <= lim.soft_max_mm + 1e-6



@settings(max_examples=40, deadline=None)
@given(
    start=st.floats(min_value=5.0, max_value=495.0),
    requests=st.lists(st.floats(min_value=-400.0, max_value=400.0), min_size=1, max_size=10),
    tau_v_s=st.floats(min_value=0.004, max_value=0.012),
    zeta_v=st.floats(min_value=0.71, max_value=1.0),
    accel_limit_mm_s2=st.floats(min_value=5_000.0, max_value=20_000.0),
)
def test_second_order_loops_stay_inside_the_soft_limits(start, requests, tau_v_s, zeta_v,
                                                        accel_limit_mm_s2):
    # The envelope counts τ + τ_a for a second-order loop (AxisParams.stopping_lag_s); each
    # request is held for 15 steps, long enough to reach a limit at full speed.
    axis = dataclasses.replace(CFG.axis, tau_v_s=tau_v_s,
                               tau_accel_s=tau_v_s / (4 * zeta_v**2) * (1 - 1e-9),
                               accel_limit_mm_s2=accel_limit_mm_s2)
    cfg = CFG.replace(axis=axis).validate()
    lim = cfg.limits
    plant = BatchPlant.from_config(cfg)
    plant.reset(start)
    for request in requests:
        for _ in range(15):
            cmd = clamp_velocity(request, plant.position_mm, lim, axis.accel_limit_mm_s2,
                                 axis.stopping_lag_s, cfg.timing.control_step_s,
                                 plant.velocity_mm_s)
            plant.step(cmd)
            assert lim.soft_min_mm - 1e-3 <= plant.position_mm[0] <= lim.soft_max_mm + 1e-3


def test_a_loop_the_envelope_does_not_cover_is_refused():
    axis = dataclasses.replace(CFG.axis, tau_v_s=0.008, tau_accel_s=0.005)
    with pytest.raises(ConfigError, match="damped below 0.71"):
        CFG.replace(axis=axis).validate()


@settings(max_examples=200, deadline=None)
@given(cmd=st.one_of(st.floats(min_value=-1e6, max_value=1e6),
                     st.sampled_from([np.nan, np.inf, -np.inf])),
       position=st.floats(min_value=-10.0, max_value=510.0),
       velocity=st.floats(min_value=-400.0, max_value=400.0))
def test_scalar_clamp_equals_the_array_clamp(cmd, position, velocity):
    lim = CFG.limits
    args = (lim, 10_000.0, 0.008, 0.02)
    expected = float(clamp_velocity(cmd, position, *args, velocity_mm_s=velocity))
    assert clamp_velocity_one(cmd, position, *args, velocity_mm_s=velocity) == \
        pytest.approx(expected, abs=1e-9)
