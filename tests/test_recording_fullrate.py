"""``record_axis`` from a PLC with the sample buffer logs every PLC cycle, once; a stall longer
than the buffer leaves a gap that the recording says; a PLC without the buffer still gives one
sample per control step. On the simulated PLC (:class:`~feedvib.ads.sim_axis.SimAxis`) with
its simulated clock: deterministic, no ports. (Over real ADS: tests/test_realtime_backfill.py,
tests/test_fit_fullrate.py.)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from feedvib.ads.sim_axis import SimAxis
from feedvib.config import reference_rig
from feedvib.plc.symbols import SAMPLE_SLOTS
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording.inspect import inspect_recording
from feedvib.recording.programs import Program, make_program
from feedvib.recording.recorder import record_axis

CFG = reference_rig()
STEP = CFG.timing.cycles_per_step


def _record(path: Any, axis: Any, program: Program, duration_s: float = 3.0,
            config: Any = CFG) -> tuple[dict, Any]:
    with RecordingWriter(path, config) as writer:
        result = record_axis(axis, config, program, duration_s, writer,
                             deflection_symbol="MAIN.fDeflection", clock=axis.clock)
    return result, load_recording(path)


def test_every_plc_cycle_once_and_equal_to_the_step_rate_log(tmp_path) -> None:
    # Commands on arrival (no command cycle), so that a read's cycle shows the command sent
    # before it (tests/test_command_lead.py times the scheduled ones).
    full, rec = _record(tmp_path / "full.mcap",
                        SimAxis(CFG, position_mm=250.0, deflection=True, command_cycle=False),
                        make_program("moves", CFG, np.random.default_rng(0)))
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert full["axis_sampling"] == "plc_cycle" and full["axis_rate_hz"] == 1000.0
    # From the read before the loop (the axis at rest, the PLC's cycle 0) to the last step:
    # every cycle once.
    np.testing.assert_array_equal(cycles, np.arange(cycles[0], cycles[-1] + 1))
    assert cycles[0] == 0 and rec.axis["velocity_mm_s"].iloc[0] == 0.0
    # (The loop's first step reads cycle 0 too, its last one 20 ms per step later.)
    assert len(cycles) == full["axis"] == (full["loop"]["steps"] - 1) * STEP + 1
    assert full["overrun_cycles"] == 0 and full["overrun_gaps"] == []
    assert rec.metadata["recording"]["axis_sampling"] == "plc_cycle"
    assert inspect_recording(tmp_path / "full.mcap")["channels"]["/axis/state"][
        "dropped_samples"] == 0
    np.testing.assert_array_equal(rec.deflection["time_s"], rec.axis["time_s"])
    # A real peer: the same run from a PLC without the buffer (one sample per step). The
    # simulation is deterministic and reads do not disturb it, so its samples are the full-rate
    # log's rows of the same cycles (tolerance: float round-trip through two JSON encodings).
    step, rec20 = _record(tmp_path / "step.mcap",
                          SimAxis(CFG, position_mm=250.0, deflection=True, sample_buffer=False,
                                  command_cycle=False),
                          make_program("moves", CFG, np.random.default_rng(0)))
    assert step["axis_sampling"] == "control_step" and "overrun_cycles" not in step
    c20 = rec20.axis["plc_cycle"].to_numpy()
    np.testing.assert_array_equal(np.diff(c20), STEP)
    at = np.searchsorted(cycles, c20)
    np.testing.assert_array_equal(cycles[at], c20)
    for column in ("position_mm", "velocity_mm_s", "command_mm_s"):
        np.testing.assert_allclose(rec.axis[column].to_numpy()[at], rec20.axis[column],
                                   rtol=0, atol=1e-9, err_msg=column)
    np.testing.assert_allclose(rec.deflection["deflection_mm"].to_numpy()[at],
                               rec20.deflection["deflection_mm"], rtol=0, atol=1e-12)
    # Between two reads every cycle carries the command sent after the earlier one (in force
    # from the next PLC cycle on: this SimAxis applies a command at once).
    u = rec.axis["command_mm_s"].to_numpy()
    for a, b in zip(at[:-1].tolist(), at[1:].tolist(), strict=True):
        assert np.all(u[a + 1:b + 1] == u[b])
    # The physics holds cycle by cycle: position steps are the trapezoid of the velocity
    # (the 1 µm encoder and the in-cycle curvature of v bound the difference).
    x, v = rec.axis["position_mm"].to_numpy(), rec.axis["velocity_mm_s"].to_numpy()
    trapezoid = 0.5 * (v[1:] + v[:-1]) * CFG.timing.plc_cycle_s
    np.testing.assert_allclose(np.diff(x), trapezoid, rtol=0, atol=0.005)


class Stall(Program):
    """Constant speed; at 0.5 s the PC stalls for ``stall_cycles`` PLC cycles."""

    def __init__(self, config: Any, axis: SimAxis, stall_cycles: int) -> None:
        super().__init__(config, np.random.default_rng(0))
        self.axis, self.stall_cycles, self.stalled_at = axis, stall_cycles, None
        self.name = "stall"

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Any]]:
        if self.stalled_at is None and time_s >= 0.5:
            self.stalled_at = self.axis.program.outputs.cycle
            self.axis.advance_cycles(self.stall_cycles)  # the PLC runs on, nobody reads
        return 50.0, []


def test_a_stall_longer_than_the_buffer_leaves_a_gap_said_in_an_event(tmp_path) -> None:
    # A watchdog longer than the stall: the buffer is under test, not the watchdog.
    rig = CFG.replace(limits=dataclasses.replace(CFG.limits, watchdog_s=1.0))
    axis = SimAxis(rig, position_mm=100.0, deflection=True)
    stall = 3 * SAMPLE_SLOTS
    program = Stall(rig, axis, stall)
    result, rec = _record(tmp_path / "stall.mcap", axis, program, 1.5, rig)
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert len(np.unique(cycles)) == len(cycles)  # no duplicates
    gaps = np.flatnonzero(np.diff(cycles) > 1)
    assert len(gaps) == 1
    first_lost, last_lost = int(cycles[gaps[0]]) + 1, int(cycles[gaps[0] + 1]) - 1
    # The stall's step was logged up to its own read; the next read is stall cycles later
    # (then the next deadline), and its buffer holds only the last SAMPLE_SLOTS cycles.
    assert first_lost == program.stalled_at + 1
    next_read = int(cycles[gaps[0] + 1]) + SAMPLE_SLOTS - 1
    assert next_read - program.stalled_at >= stall
    lost = last_lost - first_lost + 1
    assert result["overrun_cycles"] == lost == next_read - program.stalled_at - SAMPLE_SLOTS
    assert result["overrun_gaps"] == [[first_lost, last_lost]]
    assert rec.metadata["recording"]["overrun_cycles"] == lost
    events = rec.events[rec.events["kind"] == "sample_buffer_overrun"]
    assert len(events) == 1
    data = events["data"].iloc[0]
    assert (data["first_lost_cycle"], data["last_lost_cycle"], data["lost_cycles"]) == \
        (first_lost, last_lost, lost)
    assert inspect_recording(tmp_path / "stall.mcap")["channels"]["/axis/state"][
        "dropped_samples"] == lost


def test_a_deflection_symbol_outside_the_buffer_is_logged_once_per_step(tmp_path) -> None:
    """The buffer's deflection column is ``ads.symbols.deflection``; a sensor wired to another
    symbol is read in each step's sum-read, so it is logged once per step (axis still every
    cycle)."""
    axis = SimAxis(CFG, position_mm=250.0, deflection=True)
    with RecordingWriter(tmp_path / "laser.mcap", CFG) as writer:
        result = record_axis(axis, CFG, make_program("moves", CFG, np.random.default_rng(0)),
                             1.0, writer, deflection_symbol="MAIN.fLaser", clock=axis.clock)
    rec = load_recording(tmp_path / "laser.mcap")
    assert result["axis_sampling"] == "plc_cycle"
    assert len(rec.axis) == (result["loop"]["steps"] - 1) * STEP + 1
    assert len(rec.deflection) == result["deflection"] == result["loop"]["steps"]
    assert set(rec.deflection["source"]) == {"MAIN.fLaser"}
    np.testing.assert_array_equal(np.diff(rec.deflection["time_s"].to_numpy() * 1000).round(),
                                  STEP)
