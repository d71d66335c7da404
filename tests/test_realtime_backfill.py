"""Zero dropped axis samples despite missed control steps: the PLC's sample buffer
(``ads.symbols.samples``), read in the same sum-read over real ADS on loopback, gives every PLC
cycle, also those of the steps a stalled PC missed; a PLC without the buffer still works (one
sample per step) and shows the gap. (Ports 49160–49169.)
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import pytest

from feedvib.ads import PyadsAxis
from feedvib.ads.symbols import SAMPLE_SLOTS
from feedvib.config import reference_rig
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording.inspect import inspect_recording
from feedvib.recording.programs import Program
from feedvib.recording.recorder import record_axis
from feedvib.rig.plc import VirtualPlc

pytestmark = [pytest.mark.realtime, pytest.mark.flaky(reruns=2, reruns_delay=1)]

CFG = reference_rig()
RIG = CFG.replace(limits=dataclasses.replace(CFG.limits, watchdog_s=0.5))
"""The rig of these tests: a watchdog long enough that the forced stall, plus whatever a
loaded machine adds to it, never trips it (the buffer is under test, not the watchdog)."""
SPEED_MM_S = 50.0
STALL_S = 0.07
"""One stall of the PC inside a step: 70 ms, two deadlines pass (well inside the 128 ms
buffer)."""


@dataclasses.dataclass
class StallingCruise(Program):
    """Constant speed; the PC stalls once (as a preempted or paused PC does)."""

    start_s: float = 0.0
    stall_at_s: float = 0.5
    stalled: bool = False
    name: str = "cruise"

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Any]]:
        if not self.stalled and time_s >= self.start_s + self.stall_at_s:
            self.stalled = True
            time.sleep(STALL_S)
        return SPEED_MM_S, []


def _record(tmp_path: Any, port: int, sample_buffer: bool,
            start_cycle: int = 0) -> tuple[dict, Any, dict]:
    path = tmp_path / f"rec-{port}.mcap"
    plc = VirtualPlc(RIG, port=port, position_mm=150.0, sample_buffer=sample_buffer,
                     rt_priority=30)
    plc.program.outputs.cycle = start_cycle  # a PLC that has run for a while
    with plc:
        client = plc.client_config()
        axis = PyadsAxis(client, timeout_s=0.2, rt_priority=20).open()
        assert axis.has_sample_buffer is sample_buffer
        program = StallingCruise(client, np.random.default_rng(0))
        program.start_s = axis.read_state().plc_cycle * CFG.timing.plc_cycle_s
        with RecordingWriter(path, client) as writer:
            result = record_axis(axis, client, program, 1.5, writer,
                                 deflection_symbol="MAIN.fDeflection", rt_priority=20)
    return result, load_recording(path), inspect_recording(path)


def test_missed_steps_are_filled_in_from_the_plc_sample_buffer(tmp_path) -> None:
    result, rec, report = _record(tmp_path, 49160, sample_buffer=True)
    loop = result["loop"]
    assert loop["missed_steps"] >= 2  # the stall really cost steps
    # ...and none of their samples: every PLC cycle is logged from the buffer, once.
    assert report["channels"]["/axis/state"]["dropped_samples"] == 0
    assert result["axis_sampling"] == "plc_cycle" and result["overrun_cycles"] == 0
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert len(rec.axis) == result["axis"] == cycles[-1] - cycles[0] + 1
    np.testing.assert_array_equal(np.diff(cycles), 1)
    # At constant speed the filled-in samples lie on the line through their neighbours
    # (encoder resolution 1 µm): real PLC samples of those cycles, not copies.
    t = rec.axis["time_s"].to_numpy()
    x = rec.axis["position_mm"].to_numpy()
    v = rec.axis["velocity_mm_s"].to_numpy()
    cruising = v > 0.99 * SPEED_MM_S
    assert cruising.sum() > 40
    fit = np.polyfit(t[cruising], x[cruising], 1)
    assert fit[0] == pytest.approx(SPEED_MM_S, rel=0.01)
    assert np.abs(x[cruising] - np.polyval(fit, t[cruising])).max() < 0.01
    # The deflection sensor (same sum-read) is filled in alike.
    assert len(rec.deflection) == len(rec.axis)
    assert rec.deflection["time_s"].tolist() == rec.axis["time_s"].tolist()
    assert SAMPLE_SLOTS * CFG.timing.plc_cycle_s > CFG.limits.watchdog_s


def test_a_recording_across_the_udint_wrap_of_the_cycle_counter(tmp_path) -> None:
    """A PLC 49.7 days up: its UDINT counter wraps to 0 during the recording. The log's
    cycles and times run on, and the samples of a stall right at the wrap are filled in."""
    from feedvib.ads.cycles import UDINT_WRAP

    # The program stalls 0.5 s after the first read; the counter wraps ~0.3 s after the PLC
    # starts, plus however long connecting takes: inside the 1.5 s, around the stall.
    result, rec, report = _record(tmp_path, 49162, sample_buffer=True,
                                  start_cycle=UDINT_WRAP - 800)
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert cycles[0] < UDINT_WRAP < cycles[-1]
    np.testing.assert_array_equal(np.diff(cycles), 1)
    t = rec.axis["time_s"].to_numpy()
    np.testing.assert_allclose(t, cycles * CFG.timing.plc_cycle_s, rtol=0, atol=1e-6)
    assert report["channels"]["/axis/state"]["dropped_samples"] == 0
    assert result["loop"]["missed_steps"] >= 2 and result["overrun_cycles"] == 0


def test_a_plc_without_the_buffer_still_records_and_shows_the_gap(tmp_path) -> None:
    result, rec, report = _record(tmp_path, 49161, sample_buffer=False)
    loop = result["loop"]
    assert loop["missed_steps"] >= 2
    assert result["axis_sampling"] == "control_step"
    assert len(rec.axis) == loop["steps"]
    # The gap shows: at least the stall's samples are missing (more when a loaded machine
    # stalls the PC again; fewer PLC cycles pass than deadlines when it stalls the PLC too).
    assert report["channels"]["/axis/state"]["dropped_samples"] >= 1
