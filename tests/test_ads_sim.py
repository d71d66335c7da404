"""The virtual PLC's task, SimAxis, the safety envelope and the control loop, on simulated time.

Closed forms where there are some (first-order velocity loop with friction), the contract of
docs/design.md §5 (watchdog, faults, clamps) everywhere else. No ADS here: see test_ads_pyads.py.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.ads import AxisIO, ControlLoop, SafeAxis, SimAxis
from feedvib.ads.loop import WallClock
from feedvib.config import reference_rig
from feedvib.errors import ConfigError, SafetyError
from feedvib.plc.program import PlcProgram
from feedvib.plc.symbols import (
    ERROR_BAD_COMMAND,
    ERROR_NONE,
    ERROR_SOFT_LIMIT,
    ERROR_WATCHDOG,
    describe_error,
)
from feedvib.safety import Braking, clamp_velocity

CFG = reference_rig()
LIMITS = CFG.limits
STEP_S = CFG.timing.control_step_s


def test_sim_axis_is_an_axis_io() -> None:
    assert isinstance(SimAxis(CFG), AxisIO)


def test_constant_command_follows_first_order_lag_with_friction() -> None:
    # 50 mm/s stays inside the lag regime (|Δv| < a·τ = 80 mm/s), so the closed form is
    # v̇ = (v_cmd − v)/τ − c·v − f  ⇒  v = v_ss (1 − e^{−t/τ'}),  1/τ' = 1/τ + c.
    axis_p = CFG.axis
    v_cmd = 50.0
    inv_tau = 1.0 / axis_p.tau_v_s + axis_p.viscous_1_s
    v_ss = (v_cmd / axis_p.tau_v_s - axis_p.coulomb_mm_s2) / inv_tau
    tau_eff = 1.0 / inv_tau
    sim = SimAxis(CFG, position_mm=100.0)
    sim.enable()
    sim.command(v_cmd)
    for t in (0.005, 0.02, 0.1):  # the heartbeat of the command keeps the watchdog quiet
        sim.advance(t - sim.time_s)
        state = sim.read_state()
        x = 100.0 + v_ss * (t - tau_eff * (1.0 - math.exp(-t / tau_eff)))
        v = v_ss * (1.0 - math.exp(-t / tau_eff))
        assert state.position_mm == pytest.approx(x, abs=CFG.sensors.encoder_resolution_mm)
        assert state.velocity_mm_s == pytest.approx(v, rel=1e-9)
        assert state.plc_cycle == round(t / CFG.timing.plc_cycle_s)
        assert not state.error


def test_watchdog_trips_after_heartbeat_stalls_and_ramps_to_stop() -> None:
    sim = SimAxis(CFG, position_mm=100.0)
    sim.enable()
    for _ in range(10):  # 200 ms of regular heartbeats
        last_beat_cycle = sim.read_state().plc_cycle
        sim.command(100.0)
        sim.advance(STEP_S)
    assert not sim.read_state().error
    trip = None
    for _ in range(200):
        sim.advance_cycles(1)
        state = sim.read_state()
        if state.error:
            trip = state.plc_cycle - last_beat_cycle
            break
    assert state.error_id == ERROR_WATCHDOG
    # The next cycle sees the last heartbeat (age 0); the first cycle whose age exceeds the
    # watchdog time trips: 1 + (watchdog cycles + 1) cycles after the command.
    assert trip == round(LIMITS.watchdog_s / CFG.timing.plc_cycle_s) + 2
    sim.advance(0.2)
    state = sim.read_state()
    assert abs(state.velocity_mm_s) < 1e-6
    assert state.error  # latched while enabled
    sim.command(100.0)  # a fresh heartbeat does not restart a halted axis
    sim.advance(0.05)
    assert abs(sim.read_state().velocity_mm_s) < 1e-6
    sim.enable()  # re-enabling acknowledges the fault
    state = sim.read_state()
    assert not state.error and state.error_id == ERROR_NONE
    sim.command(50.0)
    sim.advance(0.05)
    assert sim.read_state().velocity_mm_s > 40.0


def test_watchdog_ignores_a_disabled_drive() -> None:
    sim = SimAxis(CFG)
    sim.advance(1.0)
    assert not sim.read_state().error


def test_soft_limit_violation_raises_error_and_inward_motion_is_allowed() -> None:
    outside = LIMITS.soft_max_mm + 2.0
    sim = SimAxis(CFG, position_mm=outside)
    sim.enable()
    sim.command(-30.0)  # back toward the stroke: allowed
    sim.advance(0.05)
    state = sim.read_state()
    assert not state.error and state.position_mm < outside
    sim.command(30.0)  # further out: a violation
    sim.advance(0.02)
    state = sim.read_state()
    assert state.error and state.error_id == ERROR_SOFT_LIMIT
    assert "soft" in describe_error(state.error_id)


def test_plc_clamps_what_it_receives_and_faults_on_nan() -> None:
    sim = SimAxis(CFG, position_mm=250.0)
    sim.enable()
    sim.command(1e6)  # SimAxis itself does not clamp: the PLC must
    sim.advance(0.001)
    assert sim.program.clamped_command_mm_s == LIMITS.velocity_mm_s
    sim.command(math.nan)
    sim.advance(0.001)
    state = sim.read_state()
    assert state.error and state.error_id == ERROR_BAD_COMMAND
    assert sim.program.clamped_command_mm_s == 0.0


@settings(max_examples=12, deadline=None)
@given(start=st.floats(LIMITS.soft_min_mm + 1.0, LIMITS.soft_max_mm - 1.0),
       commands=st.lists(st.sampled_from([400.0, -400.0, 1e6, -1e6, 0.0, 250.0, -250.0]),
                         min_size=5, max_size=25))
def test_plc_alone_never_leaves_the_soft_limits(start: float, commands: list[float]) -> None:
    program = PlcProgram(CFG, position_mm=start)
    program.inputs.enable = True
    for k, cmd in enumerate(commands):
        program.inputs.set_velo_mm_s = cmd
        program.inputs.heartbeat = k + 1
        for _ in range(CFG.timing.cycles_per_step):
            program.cycle()
            assert LIMITS.soft_min_mm <= program.true_position_mm <= LIMITS.soft_max_mm
    assert not program.outputs.error


@settings(max_examples=50, deadline=None)
@given(position=st.floats(0.0, 1.0), velocity=st.floats(-1.0, 1.0), cmd=st.floats(-1.0, 1.0))
def test_plc_shortcut_only_where_the_clamp_is_the_identity(position: float, velocity: float,
                                                           cmd: float) -> None:
    program = PlcProgram(CFG)
    free = program._free_mm
    pos = LIMITS.soft_min_mm + free + position * (LIMITS.soft_max_mm - LIMITS.soft_min_mm
                                                  - 2 * free)
    vmax = LIMITS.velocity_mm_s
    braking = Braking.of_axis(CFG.axis, CFG.timing.plc_cycle_s)
    clamped = float(clamp_velocity(cmd * vmax, pos, LIMITS, braking, velocity * vmax, None))
    assert clamped == cmd * vmax


@pytest.mark.parametrize("hostile", [math.nan, math.inf, -math.inf, 1e6, -1e6, "fast", None])
def test_envelope_never_passes_hostile_commands(hostile: object) -> None:
    sim = SimAxis(CFG, position_mm=480.0)
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        for _ in range(10):
            safe.read_state()
            safe.command(hostile)
            sent = sim.program.inputs.set_velo_mm_s
            assert math.isfinite(sent) and abs(sent) <= LIMITS.velocity_mm_s
            sim.advance(STEP_S)
        assert not sim.read_state().error  # nothing unclamped reached the PLC
        refused = not (isinstance(hostile, float) and math.isfinite(hostile))
        assert len(safe.faults) == (10 if refused else 0)
    assert sim.program.inputs.enable is False
    assert sim.program.inputs.set_velo_mm_s == 0.0


def test_envelope_stops_before_the_soft_limit_at_full_speed() -> None:
    sim = SimAxis(CFG, position_mm=300.0)
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        loop = ControlLoop(safe, lambda s, k: 400.0, STEP_S, clock=sim.clock)
        loop.run(duration_s=1.5)
        state = safe.read_state()
    assert not state.error
    assert state.position_mm <= LIMITS.soft_max_mm
    assert state.position_mm > LIMITS.soft_max_mm - 1.0  # it does get there


def test_loop_on_simulated_time_runs_every_step_and_exits_stopped() -> None:
    sim = SimAxis(CFG, position_mm=100.0)
    seen: list[int] = []
    with SafeAxis(sim, CFG) as safe:
        safe.enable()

        def callback(state, k):
            seen.append(state.plc_cycle)
            return 100.0

        stats = ControlLoop(safe, callback, STEP_S, clock=sim.clock).run(duration_s=1.0)
    assert stats.steps == 50 and stats.missed_steps == 0 and stats.late_steps == 0
    assert np.all(np.diff(seen) == CFG.timing.cycles_per_step)
    assert sim.program.inputs.enable is False and sim.program.inputs.set_velo_mm_s == 0.0


def test_loop_raises_on_plc_fault() -> None:
    sim = SimAxis(CFG, position_mm=LIMITS.soft_max_mm + 1.0)
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        sim.command(50.0)  # bypass the envelope to provoke the PLC
        sim.advance(0.002)
        with pytest.raises(SafetyError, match="soft position limit"):
            ControlLoop(safe, lambda s, k: 0.0, STEP_S, clock=sim.clock).run(steps=3)


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_exception_or_ctrl_c_in_callback_leaves_axis_stopped(exc: type) -> None:
    sim = SimAxis(CFG, position_mm=100.0)

    def callback(state, k):
        if k == 10:
            raise exc("boom")
        return 300.0

    with pytest.raises(exc), SafeAxis(sim, CFG) as safe:
        safe.enable()
        ControlLoop(safe, callback, STEP_S, clock=sim.clock).run(steps=100)
    assert sim.program.inputs.enable is False and sim.program.inputs.set_velo_mm_s == 0.0
    sim.advance(0.3)
    assert abs(sim.read_state().velocity_mm_s) < 1e-6


def test_loop_skips_missed_deadlines_and_counts_late_steps() -> None:
    sim = SimAxis(CFG)

    def callback(state, k):
        if k == 3:
            sim.advance(2.5 * STEP_S)  # a callback that takes 2.5 steps of (simulated) time
        return 0.0

    with SafeAxis(sim, CFG) as safe:
        stats = ControlLoop(safe, callback, STEP_S, clock=sim.clock).run(steps=8)
    # Step 3 ends 2.5 steps late: the next deadline is lost, the one after runs half a step late.
    assert stats.steps == 8
    assert stats.missed_steps == 1
    assert stats.late_steps == 1
    assert stats.jitter_max_ms == pytest.approx(0.5 * 1000 * STEP_S)


def test_wall_clock_sleeps_until_the_deadline() -> None:
    clock = WallClock()
    lags = []
    for _ in range(20):
        target = clock.now() + 0.003
        clock.sleep_until(target)
        lags.append(clock.now() - target)
    assert min(lags) >= 0.0  # never early: the behaviour
    # ...and it wakes at the deadline, not a scheduler tick or a whole period later. Generous
    # for a loaded machine; the sub-millisecond precision on a quiet one is the jitter target
    # of benchmarks/bench_ads.py.
    assert float(np.median(lags)) < 0.01


def test_bad_inputs_are_config_errors() -> None:
    sim = SimAxis(CFG)
    with pytest.raises(ConfigError):
        sim.advance(-1.0)
    with pytest.raises(ConfigError):
        ControlLoop(sim, lambda s, k: 0.0, 0.0)
    with pytest.raises(ConfigError):
        SimAxis(CFG, realtime=True).advance(0.1)
    with pytest.raises(ConfigError):
        ControlLoop(sim, lambda s, k: 0.0, STEP_S).run(duration_s=math.nan)


def test_ads_deflection_source_reports_the_sensor() -> None:
    ads = dataclasses.replace(CFG.ads, deflection_source="MAIN.fDeflection")
    cfg = CFG.replace(ads=ads)
    assert math.isnan(SimAxis(CFG).read_state().deflection_mm)
    sim = SimAxis(cfg, position_mm=100.0)
    sim.enable()
    peak = 0.0
    for _ in range(20):
        sim.command(300.0)
        sim.advance(STEP_S)
        peak = max(peak, abs(sim.read_state().deflection_mm))
    # Accelerating at 10 m/s² bends a 12 Hz mode by up to ~2·a/ω² ≈ 3.5 mm.
    static = CFG.axis.accel_limit_mm_s2 / (2 * math.pi * CFG.modes[0].freq_hz) ** 2
    assert 0.5 * static < peak < 2.5 * static


def test_real_time_sim_axis_follows_the_wall_clock_and_trips_its_watchdog() -> None:
    sim = SimAxis(CFG, realtime=True)
    # Each call catches up to the wall clock as of its start (the simulation then takes
    # its time to compute the cycles), so the clock is read just before each call.
    # The wall-clock times bracket each read, so the check holds however a loaded machine
    # delays the calls.
    t0 = time.perf_counter()
    c0 = sim.read_state().plc_cycle
    t0_after = time.perf_counter()
    sim.enable()
    sim.command(50.0)
    time.sleep(0.25)  # the caller stalls: no heartbeat for longer than the watchdog
    t1 = time.perf_counter()
    state = sim.read_state()
    t1_after = time.perf_counter()
    # 1 ms per cycle: between the shortest and the longest span the two reads can have seen
    # (±1 for the cycle boundaries).
    cycles = state.plc_cycle - c0
    assert 1000.0 * (t1 - t0_after) - 1 <= cycles <= 1000.0 * (t1_after - t0) + 1
    assert state.error and state.error_id == ERROR_WATCHDOG


@settings(max_examples=15, deadline=None)
@given(start=st.floats(LIMITS.soft_min_mm + 1.0, LIMITS.soft_max_mm - 1.0),
       steps=st.lists(st.tuples(st.sampled_from([400.0, -400.0, 120.0, -35.0, 0.0, 1e6,
                                                 math.nan]),
                                st.booleans(),  # send a heartbeat with it
                                st.sampled_from([1, 7, 20, 33])),  # cycles to run
                      min_size=3, max_size=30))
def test_batched_cycles_equal_cycle_by_cycle(start: float,
                                            steps: list[tuple[float, bool, int]]) -> None:
    programs = [PlcProgram(CFG, position_mm=start, seed=5, batch_cycles=b)
                for b in (False, True)]
    for program in programs:
        program.inputs.enable = True
    for cmd, beat, cycles in steps:
        outs = []
        for program in programs:
            program.inputs.set_velo_mm_s = cmd
            program.inputs.heartbeat += int(beat)
            program.run(cycles)
            out = program.outputs
            outs.append((out.cycle, out.error, out.error_id, program.true_position_mm,
                         float(program.plant.velocity_mm_s[0]), out.deflection_mm,
                         program.true_deflection_mm))
        slow, fast = outs
        assert slow[:3] == fast[:3]
        np.testing.assert_allclose(fast[3:], slow[3:], rtol=0, atol=1e-8)


def test_safe_axis_reads_the_drive_s_acceleration_from_the_sample_buffer() -> None:
    # A second-order loop accelerating: the buffer's newest velocities give the drive's
    # acceleration state; without a buffer the envelope assumes the worst (None).
    from feedvib.ads.safety import measured_acceleration_mm_s2

    cfg = CFG.replace(axis=dataclasses.replace(CFG.axis, tau_accel_s=0.003))
    sim = SimAxis(cfg, position_mm=100.0)
    sim.enable()
    sim.command(60.0)
    sim.advance(0.006)
    state = sim.read_state()
    truth = float(sim.program.plant.loop_acceleration_mm_s2[0])
    measured = measured_acceleration_mm_s2(state, cfg.timing.plc_cycle_s)
    assert truth > 1_000.0
    # The mean over the last two cycles of an acceleration that changes within τ_a.
    assert measured == pytest.approx(truth, rel=0.25)
    blind = SimAxis(cfg, position_mm=100.0, sample_buffer=False)
    assert measured_acceleration_mm_s2(blind.read_state(), cfg.timing.plc_cycle_s) is None


@pytest.mark.parametrize("sample_buffer", [True, False])
def test_safe_axis_passes_a_plan_next_to_a_limit_when_it_reads_the_acceleration(
        sample_buffer: bool) -> None:
    # A laggy second-order loop (family axis 19's): the optimal move told its room ends 1 mm
    # inside the soft limit. With the buffer's acceleration the envelope passes every command;
    # assuming the acceleration limit it clamps the arrival (safe, and short of the target).
    from feedvib.ads.safety import SafeAxis
    from feedvib.control.optimal import OptimalPlanner
    from feedvib.safety import room_ahead_mm

    axis = dataclasses.replace(CFG.axis, tau_v_s=0.0107, tau_accel_s=0.00442,
                               accel_limit_mm_s2=15_690.0)
    cfg = CFG.replace(axis=axis)
    start, target = 100.0, LIMITS.soft_max_mm - 1.0
    move = OptimalPlanner(cfg).solve(target - start,
                                     room_mm=room_ahead_mm(LIMITS, start, target - start))
    sim = SimAxis(cfg, position_mm=start, sample_buffer=sample_buffer, command_cycle=False)
    with SafeAxis(sim, cfg) as safe:
        safe.enable()
        for command in [*move.commands_mm_s, *[0.0] * 30]:
            safe.read_state()
            safe.command(command)
            sim.advance(STEP_S)
        end_mm = safe.read_state().position_mm
    if sample_buffer:
        assert safe.n_clamped == 0
        assert end_mm == pytest.approx(target, abs=0.02)
    else:
        assert safe.n_clamped > 0
        assert end_mm < target - 0.05
