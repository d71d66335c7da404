"""The control loop keeps the PLC's time, not the PC's.

On a PLC with the command cycle every command applies on a grid of whole control steps, so an
open-loop move (a shaper, the optimal move) ends where the sum of its commands says only if
each command drives the axis for exactly one step of PLC time. The PC's clock and the PLC's
drift apart (two crystals; a virtual PLC that a loaded host stalls pauses its time), and
commands read off the wrong clock last a few cycles more or less: 400 mm/s for 5 cycles too
long is 2 mm. These tests run a manual :class:`SimAxis` under a PC clock that the PLC does
not follow (it pauses, or runs fast) and check that every command still lasts one step.
"""

from __future__ import annotations

import numpy as np
import pytest

from feedvib.ads import ControlLoop, SafeAxis, SimAxis
from feedvib.ads.loop import FROZEN_PLC_S, LoopStats
from feedvib.ads.sim_axis import DriftingPlcClock
from feedvib.config import reference_rig

CFG = reference_rig()
STEP_S = CFG.timing.control_step_s
START_MM = 100.0


def _trapezoid_mm_s() -> np.ndarray:
    """An open-loop move: 10 steps of ramp to 400 mm/s, 20 at it, 10 down, 20 at rest."""
    ramp = np.linspace(40.0, 400.0, 10)
    return np.concatenate([ramp, np.full(20, 400.0), ramp[::-1], np.zeros(20)])


def _play(clock_kwargs: dict | None) -> tuple[float, SimAxis, LoopStats]:
    """Play the trapezoid through the loop: the final position, the axis, the loop's stats."""
    commands = _trapezoid_mm_s()
    sim = SimAxis(CFG, position_mm=START_MM)
    clock = DriftingPlcClock(sim, **clock_kwargs) if clock_kwargs is not None else sim.clock
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        loop = ControlLoop(safe, lambda state, k: float(commands[k]), STEP_S, clock=clock)
        stats = loop.run(steps=len(commands))
        clock.sleep_until(clock.now() + 0.2)  # the last command runs out, the axis rests
        final_mm = safe.read_state().position_mm
    return final_mm, sim, stats


@pytest.mark.parametrize(("clock_kwargs", "retimes", "waits"), [
    pytest.param({"pauses": ((0.31, 28),)}, True, True, id="PLC task paused 28 cycles mid-cruise"),
    pytest.param({"pauses": ((0.31, 7), (0.55, 45))}, True, True, id="paused 7, then 45 cycles"),
    pytest.param({"rate": 1.004}, True, False, id="PLC clock 0.4 % fast"),
    pytest.param({"rate": 0.996}, True, False, id="PLC clock 0.4 % slow"),
    pytest.param({"late": {0.3: 0.007}}, False, False, id="PC wakes 7 ms late once"),
    # Each hiccup catches a read 2 cycles behind, sent 1 ms late: the PLC looks 3 ms behind,
    # past the loop's tolerance, for one step only.
    pytest.param({"hiccups": tuple((0.198 + 0.2 * i, 5) for i in range(4)),
                  "late": {0.2 + 0.2 * i - 1e-9: 0.001 for i in range(4)}}, False, False,
                 id="PLC task catches up after a few cycles, four times"),
])
def test_every_command_lasts_one_step_of_plc_time(clock_kwargs: dict, retimes: bool,
                                                  waits: bool) -> None:
    undisturbed_mm, _, calm = _play(None)
    final_mm, sim, stats = _play(clock_kwargs)
    travel_mm = float(np.sum(_trapezoid_mm_s())) * STEP_S
    assert undisturbed_mm - START_MM == pytest.approx(travel_mm, rel=0.02)  # friction's share
    # The same commands for the same PLC time: the same place, to the encoder's resolution.
    assert final_mm == pytest.approx(undisturbed_mm, abs=CFG.sensors.encoder_resolution_mm)
    assert sim.program.command_slip_cycles == 0 and sim.program.late_commands == 0
    assert sim.schedule is not None and sim.schedule.anchors == 1
    assert (calm.retimed_steps, calm.plc_waits) == (0, 0) and stats.steps == calm.steps
    # The loop moved its deadlines to the PLC's time where the PLC's clock went its own way
    # (not for the PC's own lateness): a drifting clock before any read came 2 ms off the
    # grid; a paused task's reads were repeated until the PLC had caught up.
    assert (stats.retimed_steps > 0, stats.plc_waits > 0) == (retimes, waits)


def test_shaped_moves_through_the_runner_end_where_they_would_on_a_punctual_plc() -> None:
    """The evaluation runner chains many loop runs per move (positioning, the move itself):
    with the PLC's clock running slow and its task pausing twice, every ZV move (open loop
    once started) stops where it stops with the clocks in step."""
    from feedvib.control.policies import make_policy
    from feedvib.evaluate.deflection import StateDeflection
    from feedvib.evaluate.records import Move, loop_timing
    from feedvib.evaluate.runner import Runner

    moves = [Move(0, 150.0, 330.0), Move(1, 330.0, 180.0), Move(2, 180.0, 395.0)]

    def final_errors_mm(clock_kwargs: dict | None) -> tuple[np.ndarray, dict]:
        sim = SimAxis(CFG, position_mm=moves[0].start_mm, deflection=True)
        clock = DriftingPlcClock(sim, **clock_kwargs) if clock_kwargs is not None else sim.clock
        with SafeAxis(sim, CFG) as safe:
            result = Runner(safe, CFG, StateDeflection(), clock=clock).run(
                {"zv": make_policy("zv", CFG)}, moves)
        records = result.records["zv"]
        assert all(r.fault is None for r in records)
        errors = np.array([r.position_mm[-1] - r.move.target_mm for r in records])
        return errors, loop_timing(records)

    punctual, calm = final_errors_mm(None)
    drifting, timing = final_errors_mm({"rate": 0.998, "pauses": ((1.5, 30), (4.0, 60))})
    np.testing.assert_allclose(drifting, punctual, atol=CFG.sensors.encoder_resolution_mm)
    assert calm["retimed_steps"] == calm["plc_waits"] == 0
    assert timing["retimed_steps"] > 0 and timing["plc_waits"] > 0


def test_the_recorder_keeps_the_plc_time_too(tmp_path) -> None:
    """``record_axis`` wraps the axis for its PLC-clock estimate; the loop still sees the
    grid through it: with the PLC's clock 0.4 % slow it moves to the PLC's time, and every
    PLC cycle is logged once."""
    from feedvib.recording import RecordingWriter, load_recording
    from feedvib.recording.programs import make_program
    from feedvib.recording.recorder import record_axis

    sim = SimAxis(CFG, position_mm=250.0, deflection=True)
    path = tmp_path / "drift.mcap"
    with RecordingWriter(path, CFG) as writer:
        result = record_axis(sim, CFG, make_program("moves", CFG, np.random.default_rng(0)),
                             3.0, writer, deflection_symbol="MAIN.fDeflection",
                             clock=DriftingPlcClock(sim, rate=0.996))
    assert result["loop"]["retimed_steps"] > 0
    cycles = load_recording(path).axis["plc_cycle"].to_numpy()
    np.testing.assert_array_equal(cycles, np.arange(cycles[0], cycles[-1] + 1))


class SlowAnswers(SimAxis):
    """A simulated PLC whose answer to some reads takes a while: the state it returns is of
    the moment the answer leaves, the round trip's end."""

    def __init__(self, *args, slow_reads: dict[int, float], **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.slow_reads, self.reads = slow_reads, 0
        self.pc_clock: DriftingPlcClock | None = None

    def read_state(self):  # noqa: ANN201
        self.reads += 1
        delay_s = self.slow_reads.get(self.reads, 0.0)
        if delay_s and self.pc_clock is not None:
            self.pc_clock.sleep_until(self.pc_clock.now() + delay_s)
        return super().read_state()


def test_one_slow_answer_does_not_move_the_loop_off_the_plcs_time() -> None:
    """A read answered 6 ms late looks as if the PLC ran 6 ms ahead, unless the loop allows
    for the round trip: the PLC may have answered at its end, and then it is on time."""
    commands = _trapezoid_mm_s()
    sim = SlowAnswers(CFG, position_mm=START_MM, slow_reads={20: 0.006, 41: 0.006})
    clock = sim.pc_clock = DriftingPlcClock(sim)
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        stats = ControlLoop(safe, lambda state, k: float(commands[k]), STEP_S,
                            clock=clock).run(steps=len(commands))
    assert stats.retimed_steps == 0 and stats.plc_waits == 0
    assert sim.schedule is not None and sim.schedule.anchors == 1
    assert sim.program.command_slip_cycles == 0


def test_a_plc_whose_task_stopped_ends_the_loop_with_a_clear_error() -> None:
    """A PLC that answers but whose cycle counter stands still has stopped its task, and its
    watchdog with it: the loop must not go on commanding into it (nor wait for it forever)."""
    from feedvib.errors import DeviceError

    sim = SimAxis(CFG, position_mm=START_MM)
    clock = DriftingPlcClock(sim, pauses=((0.3, 10**6),))
    with SafeAxis(sim, CFG) as safe:
        safe.enable()
        loop = ControlLoop(safe, lambda state, k: 100.0, STEP_S, clock=clock)
        with pytest.raises(DeviceError, match="cycle counter stood at 280"):
            loop.run(steps=100)
    # Its last cycle ran at 0.28 s; the loop gives up FROZEN_PLC_S later, within a step or two.
    assert 0.28 + FROZEN_PLC_S < clock.now() < 0.28 + FROZEN_PLC_S + 2 * STEP_S
    assert sim.program.inputs.enable is False  # the with block stopped the axis
