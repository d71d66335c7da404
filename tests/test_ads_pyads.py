"""The real pyads client against the virtual PLC over TCP on loopback (ports 48910–48939).

Every test starts its own :class:`VirtualPlc` (a real ADS server built on pyads.testserver, the
simulated rig running in real time at 1 ms cycles) and talks to it with :class:`PyadsAxis`
through the same envelope and loop that feedvib's commands use.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from feedvib.ads import ControlLoop, PyadsAxis, SafeAxis
from feedvib.ads.symbols import ERROR_WATCHDOG
from feedvib.config import reference_rig
from feedvib.errors import ConfigError, DeviceError
from feedvib.rig.plc import VirtualPlc

# Real time against a PLC process: a starved 2-core machine can miss a deadline, so a
# failure is retried (the assertions are the same on every run).
pytestmark = [pytest.mark.realtime, pytest.mark.flaky(reruns=2, reruns_delay=1)]


CFG = reference_rig()
STEP_S = CFG.timing.control_step_s
_PORTS = itertools.cycle(range(48910, 48936))
ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE = 0xF080, 0xF081
RT_PRIORITY = 20


@pytest.fixture
def plc() -> Iterator[VirtualPlc]:
    with VirtualPlc(CFG, port=next(_PORTS)) as server:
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


def _settle(plc: VirtualPlc, timeout_s: float = 1.0) -> float:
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
    first = axis.read_state()
    assert first.position_mm == pytest.approx(250.0)
    assert not first.enabled and not first.error and math.isnan(first.deflection_mm)
    t0 = time.perf_counter()
    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        stats = ControlLoop(safe, lambda s, k: 100.0, STEP_S).run(duration_s=0.5)
        moving = safe.read_state()
    elapsed_ms = 1000.0 * (time.perf_counter() - t0)
    assert stats.steps == 25
    # 0.5 s at 100 mm/s, less the drive's lag (τ·v ≈ 0.8 mm) and the last step's travel.
    assert 44.0 < moving.position_mm - first.position_mm < 51.0
    assert moving.velocity_mm_s == pytest.approx(100.0, abs=1.0)
    # The PLC's cycle counter is real time at 1 ms per count.
    assert moving.plc_cycle - first.plc_cycle == pytest.approx(elapsed_ms, abs=25)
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


def test_watchdog_stops_the_axis_when_the_heartbeat_stops(plc: VirtualPlc) -> None:
    axis = _open(plc)
    with SafeAxis(axis, CFG) as safe:
        safe.enable()
        ControlLoop(safe, lambda s, k: 200.0, STEP_S).run(duration_s=0.2)
        assert safe.read_state().velocity_mm_s > 150.0
        time.sleep(CFG.limits.watchdog_s + 0.25)  # no commands, so no heartbeat
        state = safe.read_state()
        assert state.error and state.error_id == ERROR_WATCHDOG
        assert abs(state.velocity_mm_s) < 1e-3
        time.sleep(0.05)
        assert safe.read_state().position_mm == state.position_mm  # it stays stopped
        # Re-enabling acknowledges the fault and the axis moves again.
        safe.enable()
        ControlLoop(safe, lambda s, k: -100.0, STEP_S).run(duration_s=0.2)
        state = safe.read_state()
        assert not state.error and state.velocity_mm_s < -50.0


@pytest.mark.parametrize("position_mm", [480.0, 20.0])
def test_hostile_callback_never_reaches_the_plc_unclamped(position_mm: float) -> None:
    hostile = [math.nan, math.inf, -math.inf, 1e6, -1e6, "fast", None, 1e300]
    with VirtualPlc(CFG, port=next(_PORTS), position_mm=position_mm) as plc:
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
    plc = VirtualPlc(CFG, port=next(_PORTS)).start()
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
    assert raised_at - stopped_at[0] < 2 * STEP_S + 0.02


def _serve(port: int) -> subprocess.Popen[str]:
    """``feedvib rig serve`` in its own process, like a PLC on another machine (and, like a
    PLC, real time when the OS allows it)."""
    server = subprocess.Popen([sys.executable, "-m", "feedvib.cli", "rig", "serve", "--port",
                               str(port), "--rt-priority", "30", "--json"],
                              stdout=subprocess.PIPE, text=True)
    json.loads(server.stdout.readline())  # printed once it listens
    return server


def test_loop_at_50_hz_keeps_time_against_a_plc_process() -> None:
    port = 48937
    server = _serve(port)
    try:
        cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip=f"127.0.0.1:{port}"))
        with SafeAxis(PyadsAxis(cfg, rt_priority=RT_PRIORITY).open(), CFG) as safe:
            safe.enable()
            stats = ControlLoop(safe, lambda s, k: 50.0 if (k // 50) % 2 else -50.0,
                                STEP_S, rt_priority=RT_PRIORITY).run(duration_s=3.0)
    finally:
        server.kill()
        server.wait(timeout=5)
    assert stats.steps == 150
    assert stats.missed_steps == 0
    assert stats.jitter_p99_ms <= 2.0
    assert stats.duration_s == pytest.approx(149 * STEP_S, abs=0.01)


def test_server_process_killed_mid_move_raises_within_two_steps() -> None:
    port = 48936
    server = _serve(port)
    try:
        cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip=f"127.0.0.1:{port}"))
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
        assert raised_at - killed_at[0] < 2 * STEP_S + 0.02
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


def test_plc_that_is_not_there_is_named_after_back_off() -> None:
    cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip="127.0.0.1:48949",
                                              connect_timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=r"no ADS answer from PLC 127.0.0.1.1.1:851 at "
                                          r"127.0.0.1:48949"):
        PyadsAxis(cfg).open()
    assert 0.1 < time.monotonic() - t0 < 1.5  # retried with back-off, then gave up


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
    port = next(_PORTS)
    plc = VirtualPlc(CFG, port=port).start()
    axis = _open(plc)
    plc.stop()
    with pytest.raises(DeviceError):
        axis.read_state()
    with VirtualPlc(CFG, port=port):
        axis.reconnect()
        assert axis.read_state().plc_cycle >= 0
        axis.close()


def test_every_symbol_name_is_configurable_and_deflection_comes_over_ads() -> None:
    renamed = {f.name: f"GVL_Axis.{f.name}" for f in dataclasses.fields(CFG.ads.symbols)}
    ads = dataclasses.replace(CFG.ads, symbols=dataclasses.replace(CFG.ads.symbols, **renamed),
                              deflection_source="GVL_Axis.fLaser")
    cfg = CFG.replace(ads=ads)
    with VirtualPlc(cfg, port=next(_PORTS)) as plc:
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
    assert served == set(renamed.values()) | {"GVL_Axis.fLaser"}
    # At rest the sensor reads its noise (5 µm); accelerating at 10 m/s² bends the 12 Hz mode
    # by about a/ω² ≈ 1.8 mm.
    assert abs(noise) < 0.05
    assert peak > 0.5
