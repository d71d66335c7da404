"""The single-rig scalar fast path against the batch path it shortcuts, piece by piece.

Every ``*_one`` function must give the batch function's numbers (the env's scalar path and
the VecEnv must step the same physics and draw the same random numbers).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.envs import FeedDriveEnv
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION
from feedvib.plant.params import sample_params
from feedvib.plant.sensors import FrameSensor
from feedvib.task import make_observation, make_observation_one

CFG = reference_rig()


def _plant_pair(seed: int) -> tuple[BatchPlant, BatchPlant]:
    params = sample_params(CFG, np.random.default_rng(seed), 1)
    scalar, batch = BatchPlant.from_config(CFG, params), BatchPlant.from_config(CFG, params)
    scalar.reset(250.0)
    batch.reset(250.0)
    return scalar, batch


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_plant_step_one_equals_step_saturated_or_not(seed: int) -> None:
    scalar, batch = _plant_pair(seed)
    rng = np.random.default_rng(seed)
    k = CFG.timing.cycles_per_step
    regimes = set()
    for i in range(120):
        # Big jumps saturate the drive, small changes stay in the lag regime.
        cmd = rng.uniform(-450.0, 450.0) if i % 4 == 0 else batch.velocity_mm_s[0] + \
            rng.uniform(-5.0, 5.0)
        # Any cycles in any order, sometimes none (the camera gives ascending ones).
        cycles = rng.choice(k + 1, size=rng.integers(0, 5), replace=False).astype(np.intp)
        regimes.add(bool(abs(cmd - batch.velocity_mm_s[0]) > batch._tables[-1][0]))
        want = batch.step(np.array([cmd]), cycles)[0]
        if i % 2:
            got = scalar.step_one(cmd, cycles)
        else:  # the env's way: deflection samples only, plain floats
            state, deflection = scalar.advance_one(cmd, cycles, OUT_DEFLECTION)
            assert state == scalar.state[0].tolist()
            got, want = np.array(deflection), want[:, OUT_DEFLECTION]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(scalar.state, batch.state, rtol=0, atol=1e-9)
    assert regimes == {True, False}


def test_plant_step_one_sees_resets_end_stops_and_a_replaced_state() -> None:
    scalar, batch = _plant_pair(3)
    for plant in (scalar, batch):
        plant.reset(3.0)  # in place, through the view step_one keeps
    hits = []
    for cmd in (-400.0, -400.0, -400.0, 0.0, 100.0):
        scalar.step_one(cmd, None)
        batch.step(np.array([cmd]))
        np.testing.assert_allclose(scalar.state, batch.state, rtol=0, atol=1e-9)
        assert scalar.end_stop_hit[0] == batch.end_stop_hit[0]
        hits.append(bool(batch.end_stop_hit[0]))
    assert any(hits)
    state = np.array([[300.0, 50.0] + [0.01, 0.0] * scalar.n_modes])
    scalar.state, batch.state = state.copy(), state.copy()  # replaced, not written in place
    scalar.step_one(20.0, None)
    batch.step(np.array([20.0]))
    np.testing.assert_allclose(scalar.state, batch.state, rtol=0, atol=1e-9)
    scalar.step(np.array([-30.0]))  # the batch path replaces the state too
    batch.step(np.array([-30.0]))
    scalar.step_one(0.0, None)
    batch.step(np.array([0.0]))
    np.testing.assert_allclose(scalar.state, batch.state, rtol=0, atol=1e-9)


@pytest.mark.parametrize("drop_prob", [0.0, 0.3])
def test_sensor_push_one_equals_push_with_the_same_draws(drop_prob: float) -> None:
    params = dataclasses.replace(CFG.sensors, camera_drop_prob=drop_prob)
    timing = CFG.timing
    scalar = FrameSensor(params, timing.plc_cycle_s, timing.cycles_per_step, 1)
    batch = FrameSensor(params, timing.plc_cycle_s, timing.cycles_per_step, 1)
    rng_scalar, rng_batch = np.random.default_rng(7), np.random.default_rng(7)
    truth = np.random.default_rng(8)
    for _episode in range(3):
        for _ in range(40):
            cycles = scalar.request()
            np.testing.assert_array_equal(cycles, batch.request())
            values = truth.normal(size=len(cycles))
            got = scalar.push_one(values.tolist(), rng_scalar)
            assert got == batch.push(values[None, :], rng_batch)[0]
        scalar.reset()
        batch.reset()
    # Both consumed exactly the same random numbers.
    assert rng_scalar.random() == rng_batch.random()


def test_cached_camera_requests_equal_the_computed_ones() -> None:
    timing = CFG.timing
    sensor = FrameSensor(CFG.sensors, timing.plc_cycle_s, timing.cycles_per_step, 1)
    frame_cycles = []
    for _episode in range(3):  # the 2nd and 3rd episode are served from the cache
        cycles = []
        for step in range(30):
            cycles += (sensor.request() + step * timing.cycles_per_step).tolist()
            sensor.push(np.zeros((1, len(sensor._last_request))), np.random.default_rng(0))
        frame_cycles.append(cycles)
        sensor.reset()
    # Frames every 1/fps, rounded to the PLC cycle, frame 0 at cycle 0.
    period = 1.0 / CFG.sensors.camera_fps / timing.plc_cycle_s
    last = 30 * timing.cycles_per_step
    expected = [round(n * period) for n in range(int(last / period) + 2)
                if round(n * period) <= last]
    assert frame_cycles == [expected] * 3


@settings(max_examples=200, deadline=None)
@given(error=st.floats(-2000.0, 2000.0), velocity=st.floats(-500.0, 500.0),
       window=st.lists(st.floats(-20.0, 20.0), min_size=5, max_size=5),
       tolerance=st.floats(0.1, 10.0), command=st.floats(-400.0, 400.0))
def test_scalar_observation_equals_the_array_observation(error: float, velocity: float,
                                                         window: list[float], tolerance: float,
                                                         command: float) -> None:
    want = make_observation(np.array([error]), np.array([velocity]), np.array([window]),
                            400.0, np.array([tolerance]), np.array([command]))[0]
    got = make_observation_one(error, velocity, window, 400.0, tolerance, command)
    # Scalar against vectorised arithmetic, both rounded to float32 at the end: the same
    # formulas, equal to float32 rounding (one ulp: 1.2e-7 relative; 1e-7 absolute near 0).
    np.testing.assert_allclose(got, want, rtol=2.4e-7, atol=1e-7)
    # The fine channel is the error over the tolerance, the last one the command's fraction
    # (the closed forms, in float64: float32 rounding apart).
    assert got[7] == pytest.approx(np.clip(error / tolerance, -10.0, 10.0), rel=1.2e-7,
                                   abs=1e-7)
    assert got[8] == pytest.approx(command / 400.0, rel=1.2e-7, abs=1e-7)


def test_env_info_matches_the_batch_state() -> None:
    env = FeedDriveEnv(CFG)
    env.reset(seed=4)
    b = env.batch
    for i in range(60):
        _, _, _, _, info = env.step(np.array([1.0 if i < 10 else -0.2], dtype=np.float32))
        assert info["position_mm"] == b.plant.position_mm[0]
        assert info["velocity_mm_s"] == b.plant.velocity_mm_s[0]
        assert info["deflection_mm"] == pytest.approx(b.plant.deflection_mm[0], abs=1e-12)
        assert info["measured_deflection_mm"] == b.history_mm[0, -1]
        assert (info["start_mm"], info["target_mm"]) == (b.start_mm[0], b.target_mm[0])
        assert all(type(v) in (float, bool) for v in info.values())
