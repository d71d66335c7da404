"""The real pyads client against the virtual PLC over TCP on loopback (free ports: port 0).

Every test starts its own :class:`VirtualPlc` (a real ADS server built on pyads.testserver, the
simulated rig running in real time at 1 ms cycles) and talks to it with :class:`PyadsAxis`
through the same envelope and loop that feedvib's commands use.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from feedvib.ads import ControlLoop, PyadsAxis, SafeAxis
from feedvib.config import reference_rig
from feedvib.errors import ConfigError, DeviceError
from feedvib.plc.program import PlcProgram
from feedvib.plc.settings import SETTINGS
from feedvib.plc.symbols import ERROR_WATCHDOG
from feedvib.rig.plc import VirtualPlc

# Real time against a PLC. The assertions are on what the client and PLC do, measured on the
# PLC's own clock (its cycle counter) or in loop steps, so a starved machine that runs the
# steps late does not fail them; the timing targets themselves are benchmarks/bench_ads.py's.
pytestmark = pytest.mark.realtime


REFERENCE = reference_rig()
CFG = REFERENCE.replace(limits=dataclasses.replace(REFERENCE.limits, watchdog_s=1.0))
"""The reference rig with a slack watchdog: on a loaded test machine a client stalled for
100 ms is what the reference watchdog stops; only the watchdog's own test wants that."""
STEP_S = CFG.timing.control_step_s
ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE = 0xF080, 0xF081
RT_PRIORITY = 20
LINK_LOSS_S = 0.5
"""Bound on the time from a lost link to the loop's DeviceError: the contract is "within two
steps" (counted in steps below); in wall time a loaded machine adds its delays, and the bound
only says the loop did not carry on for its remaining 2 s."""


@pytest.fixture
def plc() -> Iterator[VirtualPlc]:
    with VirtualPlc(CFG, port=0) as server:
        yield server


# An in-process PLC shares the test's GIL: on a loaded machine its answer can take longer than
# the default ADS timeout (one control step), which is meant for a PLC on its own machine.
IN_PROCESS_TIMEOUT_S = 0.25


def _open(plc: VirtualPlc, timeout_s: float | None = IN_PROCESS_TIMEOUT_S,
          **symbols: str) -> PyadsAxis:
    cfg = plc.client_config()
    if symbols:
        ads = dataclasses.replace(cfg.ads,
                                  symbols=dataclasses.replace(cfg.ads.symbols, **symbols))
        cfg = cfg.replace(ads=ads)
    return PyadsAxis(cfg, timeout_s=timeout_s).open()


def _settle(plc: VirtualPlc, timeout_s: float = 10.0) -> float:
    """Wait until the simulated axis is at rest; its velocity."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        velocity = plc.snapshot()[1].velocity_mm_s
        if abs(velocity) < 1e-3:
            break
        time.sleep(0.01)
    return velocity


def test_read_state_command_a_move_and_see_it_move(plc: VirtualPlc) -> None:
    axis = _open(plc)
    t0 = time.perf_counter()
    first = axis.read_state()
    assert first.position_mm == pytest.approx(250.0)
    assert not first.enabled and not first.error and math.isnan(first.deflection_mm)
    seen_cycles: list[int] = []

    def callback(state, k):
        seen_cycles.append(state.plc_cycle)
        return 100.0

    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        stats = ControlLoop(safe, callback, STEP_S).run(duration_s=0.5)
        moving = safe.read_state()
    elapsed_ms = 1000.0 * (time.perf_counter() - t0)
    assert stats.steps == 25
    # 100 mm/s from the first command (scheduled the command lead after the first step's
    # read) to the last read, timed by the PLC's 1 ms cycles, less the drive's lag
    # τ·v ≈ 0.8 mm; ±1 mm for a write that arrived after its cycle. (In wall time a loaded
    # machine stretches it.)
    lead = CFG.timing.command_lead_cycles
    moved_s = (moving.plc_cycle - seen_cycles[0] - lead) * CFG.timing.plc_cycle_s
    assert moving.position_mm - first.position_mm == pytest.approx(100.0 * moved_s - 0.8,
                                                                   abs=1.0)
    assert moving.velocity_mm_s == pytest.approx(100.0, abs=1.0)
    # The PLC's cycle counter is real time at 1 ms per count: never ahead of the wall clock;
    # behind it only while a loaded machine starves its task (it then catches up), so the
    # lower bound is generous.
    assert 0.5 * elapsed_ms < moving.plc_cycle - first.plc_cycle <= elapsed_ms + 1
    assert _settle(plc) == pytest.approx(0.0, abs=1e-3)
    inputs = plc.snapshot()[0]
    assert inputs.enable is False and inputs.set_velo_mm_s == 0.0


def test_state_is_one_sum_read_and_command_one_sum_write(plc: VirtualPlc) -> None:
    axis = _open(plc)
    try:
        history = plc._server.request_history
        history.clear()
        axis.read_state()
        axis.command(0.0)
        groups = [struct.unpack("<I", p.ams_header.data[:4])[0] for p in history]
    finally:
        axis.close()
    assert groups == [ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE]


def test_watchdog_stops_the_axis_when_the_heartbeat_stops() -> None:
    with VirtualPlc(REFERENCE, port=0) as plc, SafeAxis(_open(plc), REFERENCE) as safe:
        safe.enable()
        ControlLoop(safe, lambda s, k: 200.0, STEP_S).run(duration_s=0.2)
        moving = safe.read_state()
        assert moving.velocity_mm_s > 150.0
        # No commands, so no heartbeat: the PLC faults once its watchdog time has passed on
        # its own clock and ramps the axis to a stop (wait for both, however long a loaded
        # machine takes to get there).
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            state = safe.read_state()
            if state.error and abs(state.velocity_mm_s) < 1e-3:
                break
            time.sleep(0.02)
        assert state.error and state.error_id == ERROR_WATCHDOG
        assert abs(state.velocity_mm_s) < 1e-3
        watchdog_cycles = round(REFERENCE.limits.watchdog_s / REFERENCE.timing.plc_cycle_s)
        assert state.plc_cycle - moving.plc_cycle > watchdog_cycles
        time.sleep(0.05)
        assert safe.read_state().position_mm == state.position_mm  # it stays stopped
        # Re-enabling acknowledges the fault and the axis moves again.
        safe.enable()
        ControlLoop(safe, lambda s, k: -100.0, STEP_S).run(duration_s=0.2)
        state = safe.read_state()
        assert not state.error and state.velocity_mm_s < -50.0


def test_a_stalled_plc_task_pauses_its_clock_instead_of_tripping_its_watchdog() -> None:
    """A host stall of the PLC's task (here: its lock held for 300 ms, as the interpreter lock
    of a loaded machine holds it) while the PC feeds the heartbeat on time: the task resumes
    from now, its clock paused, and the watchdog does not halt the axis. (A task that caught
    up 300 cycles in one burst saw one heartbeat for all of them, a watchdog trip.)"""
    stall_s = 0.3
    with VirtualPlc(REFERENCE, port=0) as plc, \
            SafeAxis(_open(plc, timeout_s=2.0), REFERENCE) as safe:
        safe.enable()
        before = safe.read_state().plc_cycle
        stall = threading.Timer(0.2, lambda: (plc.lock.acquire(), time.sleep(stall_s),
                                              plc.lock.release()))
        stall.start()
        # The steps that wait for the held lock run late; then the loop goes on at 50 Hz.
        ControlLoop(safe, lambda s, k: 20.0, STEP_S).run(duration_s=1.0)
        stall.join()
        state = safe.read_state()
        assert not state.error, state.error_id
        assert plc.overruns >= 1
        # The stall's cycles never ran: the PLC's clock is behind the wall clock by about as
        # much as the stall took (less the few cycles a task catches up).
        stalled_cycles = stall_s / REFERENCE.timing.plc_cycle_s
        assert plc.paused_cycles >= 0.8 * stalled_cycles
        assert state.plc_cycle - before < 1.35 / REFERENCE.timing.plc_cycle_s - 0.8 * stalled_cycles


@pytest.mark.parametrize("position_mm", [480.0, 20.0])
def test_hostile_callback_never_reaches_the_plc_unclamped(position_mm: float) -> None:
    hostile = [math.nan, math.inf, -math.inf, 1e6, -1e6, "fast", None, 1e300]
    with VirtualPlc(CFG, port=0, position_mm=position_mm) as plc:
        axis = _open(plc)
        with SafeAxis(axis, CFG) as safe:
            safe.enable()
            stats = ControlLoop(safe, lambda s, k: hostile[k % len(hostile)],
                                STEP_S).run(duration_s=0.6)
            state = safe.read_state()
        received = list(plc.received_commands)
    assert stats.steps == 30
    assert len(received) >= 30
    assert all(math.isfinite(v) and abs(v) <= CFG.limits.velocity_mm_s for v in received)
    assert not state.error
    assert CFG.limits.soft_min_mm <= state.position_mm <= CFG.limits.soft_max_mm
    refused = {0, 1, 2, 5, 6}  # the indices of nan, inf, -inf, "fast", None
    assert len(safe.faults) == sum(1 for k in range(stats.steps) if k % len(hostile) in refused)


def test_ctrl_c_during_a_move_leaves_the_axis_at_zero_and_disabled(plc: VirtualPlc) -> None:
    axis = _open(plc)

    def callback(state, k):
        if k == 10:
            raise KeyboardInterrupt
        return 300.0

    with pytest.raises(KeyboardInterrupt), SafeAxis(axis, CFG) as safe:
        safe.enable()
        ControlLoop(safe, callback, STEP_S).run(duration_s=2.0)
    inputs, outputs, _, _ = plc.snapshot()
    assert inputs.enable is False and inputs.set_velo_mm_s == 0.0
    assert outputs.velocity_mm_s > 100.0  # it was moving when interrupted
    assert _settle(plc) == pytest.approx(0.0, abs=1e-3)


def test_server_gone_mid_move_raises_device_error_within_two_steps() -> None:
    plc = VirtualPlc(CFG, port=0).start()
    axis = _open(plc, timeout_s=None)  # the default timeout: the contract under test
    stopped_at: list[float] = []
    steps_after: list[int] = []

    def kill() -> None:
        stopped_at.append(time.perf_counter())
        plc.stop()

    def callback(state, k):
        if stopped_at:
            steps_after.append(k)
        return 100.0

    timer = threading.Timer(0.3, kill)
    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        timer.start()
        with pytest.raises(DeviceError, match="lost the ADS link to PLC 127.0.0.1.1.1"):
            ControlLoop(safe, callback, STEP_S).run(duration_s=2.0)
        raised_at = time.perf_counter()
    timer.join()
    assert len(steps_after) <= 2
    assert raised_at - stopped_at[0] < LINK_LOSS_S


def _serve() -> tuple[subprocess.Popen[str], str]:
    """``feedvib rig serve`` on a free port in its own process, like a PLC on another machine
    (and, like a PLC, real time when the OS allows it); it and its ADS address."""
    server = subprocess.Popen([sys.executable, "-m", "feedvib.cli", "rig", "serve", "--port",
                               "0", "--rt-priority", "30", "--json"],
                              stdout=subprocess.PIPE, text=True)
    return server, json.loads(server.stdout.readline())["ads"]  # printed once it listens


def test_loop_at_50_hz_keeps_its_deadline_grid_against_a_plc_process() -> None:
    """The loop runs every step on the absolute 20 ms grid (skipping, never shifting, the
    deadlines it missed). Jitter and missed steps on an idle machine are the benchmark's
    targets (benchmarks/bench_ads.py), not asserted here."""
    server, address = _serve()
    try:
        cfg = REFERENCE.replace(ads=dataclasses.replace(REFERENCE.ads, ip=address))
        with SafeAxis(PyadsAxis(cfg, rt_priority=RT_PRIORITY).open(), cfg) as safe:
            safe.enable()
            loop = ControlLoop(safe, lambda s, k: 50.0 if (k // 50) % 2 else -50.0,
                               STEP_S, rt_priority=RT_PRIORITY)
            stats = loop.run(duration_s=3.0)
            state = safe.read_state()
    finally:
        server.kill()
        server.wait(timeout=5)
    assert stats.steps == 150 and not state.error
    deadlines = loop.timeline[:, 0]
    # Deadlines on the grid t0 + k·step (float sums: 1e-9 s), strictly increasing.
    grid = np.round((deadlines - deadlines[0]) / STEP_S)
    np.testing.assert_allclose(deadlines - deadlines[0], grid * STEP_S, rtol=0, atol=1e-9)
    assert np.all(np.diff(grid) >= 1) and grid[-1] == 149 + stats.missed_steps
    # No step starts before its deadline, and the run lasts to the last one's.
    assert np.all(loop.timeline[:, 1] >= deadlines)
    assert stats.duration_s >= grid[-1] * STEP_S


def test_server_process_killed_mid_move_raises_within_two_steps() -> None:
    server, address = _serve()
    port = address.rsplit(":", 1)[1]
    try:
        cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip=address))
        killed_at: list[float] = []
        steps_after: list[int] = []

        def callback(state, k):
            if k == 15:
                server.kill()  # SIGKILL: no goodbye from the PLC
                killed_at.append(time.perf_counter())
            elif killed_at:
                steps_after.append(k)
            return 100.0

        with SafeAxis(PyadsAxis(cfg).open(), CFG) as safe:
            safe.enable()
            with pytest.raises(DeviceError, match=f"lost the ADS link .* 127.0.0.1:{port}"):
                ControlLoop(safe, callback, STEP_S).run(duration_s=2.0)
            raised_at = time.perf_counter()
        assert len(steps_after) <= 2
        assert raised_at - killed_at[0] < LINK_LOSS_S
    finally:
        server.kill()
        server.wait(timeout=5)


def test_unknown_symbol_is_named(plc: VirtualPlc) -> None:
    with pytest.raises(ConfigError, match=r"no symbol 'MAIN.fActPoz' \(ads.symbols.act_pos\)"):
        _open(plc, act_pos="MAIN.fActPoz")


def test_symbol_of_the_wrong_type_is_named(plc: VirtualPlc) -> None:
    with pytest.raises(ConfigError, match=r"'MAIN.bError' \(ads.symbols.act_velo\) is BOOL on "
                                          r"the PLC, the contract needs LREAL"):
        _open(plc, act_velo="MAIN.bError")


def test_plc_that_is_not_there_is_named_after_back_off(unserved_address: str) -> None:
    cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip=unserved_address,
                                              connect_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=rf"no ADS answer from PLC 127.0.0.1.1.1:851 at "
                                          rf"{unserved_address}"):
        PyadsAxis(cfg).open()
    # Retried with back-off for the 0.3 s connect timeout (sleeps never end early), then gave
    # up rather than retrying on; the upper bound leaves a loaded machine 5 s of delays.
    assert 0.1 < time.monotonic() - t0 < 5.0


def test_linux_set_up_gives_the_router_the_configured_local_net_id(plc: VirtualPlc) -> None:
    import pyads

    cfg = plc.client_config()
    cfg = cfg.replace(ads=dataclasses.replace(cfg.ads, local_net_id="10.11.12.13.1.1"))
    axis = PyadsAxis(cfg, timeout_s=IN_PROCESS_TIMEOUT_S).open()
    try:
        assert axis._conn.get_local_address().netid == "10.11.12.13.1.1"
        assert axis.read_state().plc_cycle > 0
    finally:
        axis.close()
    assert pyads.get_local_address().netid == "10.11.12.13.1.1"


def test_malformed_net_id_is_named() -> None:
    with pytest.raises(ConfigError, match=r"'5.12.34.56.1' is not an AMS Net ID"):
        PyadsAxis(CFG, net_id="5.12.34.56.1")


def test_reconnect_after_the_plc_comes_back() -> None:
    plc = VirtualPlc(CFG, port=0).start()
    axis = _open(plc)
    plc.stop()
    with pytest.raises(DeviceError):
        axis.read_state()
    with VirtualPlc(CFG, port=plc.port):  # the same address again, as a rebooted PLC
        axis.reconnect()
        assert axis.read_state().plc_cycle >= 0
        axis.close()


def test_every_symbol_name_is_configurable_and_deflection_comes_over_ads() -> None:
    renamed = {f.name: f"GVL_Axis.{f.name}" for f in dataclasses.fields(CFG.ads.symbols)}
    ads = dataclasses.replace(CFG.ads, symbols=dataclasses.replace(CFG.ads.symbols, **renamed),
                              deflection_source="GVL_Axis.fLaser")
    cfg = CFG.replace(ads=ads)
    with VirtualPlc(cfg, port=0) as plc:
        served = {var.name for var in plc._server.handler._data.values()}
        at_rest = PyadsAxis(plc.client_config(), timeout_s=IN_PROCESS_TIMEOUT_S)
        with SafeAxis(at_rest.open(), cfg) as safe:
            noise = safe.read_state().deflection_mm
            safe.enable()
            peak = 0.0
            for _ in range(10):
                peak = max(peak, abs(safe.read_state().deflection_mm))
                safe.command(300.0)
                time.sleep(STEP_S)
    # The contract's symbols, the sensor, and the configuration next to the velocity command.
    settings = {f"GVL_Axis.{spec.variable}" for spec in SETTINGS}
    assert served == set(renamed.values()) | {"GVL_Axis.fLaser"} | settings
    # At rest the sensor reads its noise (5 µm); accelerating at 10 m/s² bends the 12 Hz mode
    # by about a/ω² ≈ 1.8 mm.
    assert abs(noise) < 0.05
    assert peak > 0.5


def test_commands_reach_the_drive_a_whole_step_apart_on_the_command_cycle(
        plc: VirtualPlc) -> None:
    """Each step's command is scheduled on the PLC's step grid: the drive's command (the
    sample buffer's last column, every cycle) changes exactly 20 cycles after the last, the
    first one the lead after the cycle of the state it answered. Only a late write (counted by
    the PLC) or a new anchor (counted by the client) may break the grid, each for at most two
    intervals; stop applies at once."""
    axis = _open(plc)
    assert axis.has_command_cycle
    drive: dict[int, float] = {}
    read_cycles: list[int] = []

    def callback(state, k):
        read_cycles.append(state.plc_cycle)
        drive.update((int(row[0]), float(row[4])) for row in state.samples)
        return 5.0 * (k + 1)  # a new command every step

    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        ControlLoop(safe, callback, STEP_S).run(duration_s=1.0)
        safe.stop()
        assert plc.snapshot()[0].command_cycle == 0
    cycles = np.array(sorted(drive))
    commands = np.array([drive[c] for c in cycles])
    assert np.all(np.diff(cycles) == 1), "every cycle of the span was read"
    changes = cycles[1:][np.diff(commands) != 0]
    intervals = np.diff(changes)
    lead = CFG.timing.command_lead_cycles
    disturbed = plc.program.late_commands + axis.schedule.anchors - 1  # the first anchor is due
    assert len(changes) >= 40
    assert np.count_nonzero(intervals != CFG.timing.cycles_per_step) <= 2 * disturbed
    if disturbed == 0:
        assert changes[0] == read_cycles[0] + lead


def test_the_loop_waits_for_a_stalled_plc_instead_of_overwriting_its_command(
        plc: VirtualPlc) -> None:
    """A virtual PLC whose task the host stalls for 40 ms resumes where it stopped (its time
    paused, like a TwinCAT task that overran). Over ADS the loop sees the read fall behind
    the command grid and reads again at the PLC's time, so the command it then sends cannot
    overwrite one the PLC has not taken up yet."""
    axis = _open(plc)

    def stall() -> None:
        with plc.lock:  # the task's cycles and the ADS answers both wait
            time.sleep(0.04)

    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        timer = threading.Timer(0.4, stall)
        timer.start()
        stats = ControlLoop(safe, lambda state, k: 20.0, STEP_S).run(duration_s=1.0)
        timer.join()
    assert plc.paused_cycles >= 30
    assert stats.plc_waits >= 1  # (and it moves its deadlines once two steps agree)
    line = plc.timing_line()  # what the demo prints after its evaluation
    assert f"{plc.overruns} stalls of the task ({plc.paused_cycles} cycles lost)" in line
    assert plc.overruns >= 1 and "\n" not in line


def test_a_plc_that_restarts_mid_move_ends_the_loop_and_the_axis_stays_stopped() -> None:
    """The PLC's task starts anew mid-move (a cold reset: a fresh program, its cycle counter
    back at 0, while the PC's enable stays written). The loop's next read sees the counter go
    back and says so, and the session stops the axis: at most the command in flight reaches
    the new task."""
    commands_at_restart: list[int] = []

    def restart() -> None:
        with plc.lock:
            plc.program = PlcProgram(CFG, None, plc.program.true_position_mm, 1)
            commands_at_restart.append(len(plc.received_commands))

    with VirtualPlc(CFG, port=0) as plc:
        with SafeAxis(_open(plc), CFG) as safe, \
                pytest.raises(DeviceError, match="cycle counter went back .* task restarted"):
            safe.enable()
            timer = threading.Timer(0.3, restart)
            timer.start()
            ControlLoop(safe, lambda state, k: 20.0, STEP_S).run(duration_s=3.0)
        timer.join()
        inputs = plc.snapshot()[0]  # after the session's exit: it stops on any exception
        after = list(plc.received_commands)[commands_at_restart[0]:]
    assert inputs.set_velo_mm_s == 0.0 and not inputs.enable
    assert after[-1] == 0.0 and len([v for v in after if v != 0.0]) <= 1


def test_a_plc_without_the_command_cycle_gets_commands_applied_on_arrival() -> None:
    with VirtualPlc(CFG, port=0, command_cycle=False) as server:
        axis = _open(server)
        assert not axis.has_command_cycle
        with SafeAxis(axis, CFG) as safe:
            safe.enable()
            ControlLoop(safe, lambda state, k: 50.0, STEP_S).run(duration_s=0.2)
            assert server.snapshot()[0].set_velo_mm_s == 50.0
            assert server.snapshot()[1].velocity_mm_s > 20.0


def test_a_plc_braking_without_the_acceleration_lag_is_refused_on_a_second_order_axis(
) -> None:
    # The shipped program's default fTauAccel is 0 (first order); on a second-order loop its
    # envelope then brakes too late (feedvib.plc.settings).
    axis = dataclasses.replace(CFG.axis, tau_accel_s=0.002)
    cfg = CFG.replace(axis=axis)
    with VirtualPlc(cfg, port=0, plc_settings={"fTauAccel": 0.0}) as server:
        with pytest.raises(ConfigError, match=r"fTauAccel is 0, below axis.tau_accel_s is "
                                              r"0.002: .*brakes too late"):
            _open(server)
    with VirtualPlc(cfg, port=0) as server, _open(server) as opened:
        assert opened.read_state().plc_cycle > 0


def test_a_plc_program_older_than_the_acceleration_term_is_named_on_a_second_order_axis(
        caplog: pytest.LogCaptureFixture) -> None:
    # A program without fTauAccel has the envelope without the drive's acceleration.
    cfg = CFG.replace(axis=dataclasses.replace(CFG.axis, tau_accel_s=0.002))
    with VirtualPlc(cfg, port=0, plc_settings={"fTauAccel": None}) as server:
        with caplog.at_level("WARNING"), _open(server) as opened:
            assert opened.read_state().plc_cycle > 0
    assert any("has no MAIN.fTauAccel" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with VirtualPlc(CFG, port=0, plc_settings={"fTauAccel": None}) as server:
        with caplog.at_level("WARNING"), _open(server):
            pass
    assert not any("fTauAccel" in r.getMessage() for r in caplog.records)  # first order


def test_every_looser_plc_limit_is_named_on_one_line_and_tighter_ones_are_fine() -> None:
    looser = {"fVeloLimit": 500.0, "fSoftMax": CFG.limits.soft_max_mm + 5.0,
              "tWatchdog": 2000, "fAccelLimit": 2 * CFG.axis.accel_limit_mm_s2}
    with VirtualPlc(CFG, port=0, plc_settings=looser) as server:
        with pytest.raises(ConfigError) as raised:
            _open(server)
    message = str(raised.value)
    assert "\n" not in message
    for name in looser:
        assert f"{name} is " in message
    assert "fSoftMin" not in message and "fTauV" not in message
    tighter = {"fVeloLimit": 300.0, "fSoftMin": CFG.limits.soft_min_mm + 10.0,
               "fSoftMax": CFG.limits.soft_max_mm - 10.0, "tWatchdog": 100,
               "fAccelLimit": 0.5 * CFG.axis.accel_limit_mm_s2, "fTauV": 0.02}
    with VirtualPlc(CFG, port=0, plc_settings=tighter) as server, _open(server) as opened:
        assert opened.read_state().plc_cycle > 0
