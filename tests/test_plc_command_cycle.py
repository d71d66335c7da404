"""The PLC's optional command cycle (docs/design.md §5): a written command drives the axis from
the first cycle whose counter reaches its command cycle, on the virtual PLC's task itself.

The drive's command of every cycle is read back from the sample buffer's last column (what
``feedvib record`` logs), so these tests see what the drive got, cycle by cycle.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import TimingParams, reference_rig
from feedvib.errors import ConfigError
from feedvib.plc.program import PlcProgram
from feedvib.plc.symbols import ERROR_BAD_COMMAND, SAMPLE_SLOTS, cycle_reached

CFG = reference_rig()
WATCHDOG_CYCLES = round(CFG.limits.watchdog_s / CFG.timing.plc_cycle_s)


def _enabled(batch_cycles: bool = False, start_cycle: int = 0) -> PlcProgram:
    """A PLC task at rest, enabled with a zero command, its counter at ``start_cycle``."""
    program = PlcProgram(CFG, batch_cycles=batch_cycles)
    program.outputs.cycle = start_cycle
    program.inputs = dataclasses.replace(program.inputs, enable=True, heartbeat=1)
    program.cycle()
    return program


def _write(program: PlcProgram, velocity_mm_s: float, command_cycle: int) -> None:
    inp = program.inputs
    program.inputs = dataclasses.replace(inp, set_velo_mm_s=velocity_mm_s,
                                         command_cycle=command_cycle,
                                         heartbeat=inp.heartbeat + 1)


def _commands(program: PlcProgram, first: int, n: int) -> np.ndarray:
    """The drive's command over the cycles that published ``first`` … ``first + n − 1``."""
    cycles = (first + np.arange(n)) & 0xFFFFFFFF
    rows = program.samples[cycles % SAMPLE_SLOTS]
    np.testing.assert_array_equal(rows[:, 0], cycles)
    return rows[:, 4]


def test_a_scheduled_command_drives_the_axis_from_its_cycle_on() -> None:
    program = _enabled()
    now = program.outputs.cycle
    _write(program, 100.0, now + 5)
    program.run(12)
    # Cycles now+1 … now+4 still drive the old command (0), now+5 on the new one.
    np.testing.assert_array_equal(_commands(program, now + 1, 12), [0.0] * 4 + [100.0] * 8)
    assert program.late_commands == 0 and not program.outputs.error


def test_command_cycle_zero_applies_at_once_and_a_late_one_on_arrival() -> None:
    program = _enabled()
    now = program.outputs.cycle
    _write(program, 50.0, 0)
    program.run(3)
    np.testing.assert_array_equal(_commands(program, now + 1, 3), [50.0] * 3)
    now = program.outputs.cycle
    _write(program, 80.0, now - 2)  # its cycle has passed: the write came too late
    program.run(3)
    np.testing.assert_array_equal(_commands(program, now + 1, 3), [80.0] * 3)
    assert program.late_commands == 1


@pytest.mark.parametrize("batch_cycles", [False, True])
def test_slip_counts_the_cycles_commands_took_over_off_the_step_grid(batch_cycles: bool
                                                                    ) -> None:
    """On the grid nothing slips; a write 3 cycles late, then one 2 cycles early (a schedule
    anchored anew) add 3 and 2; a whole missed step is a missed step, not a slip."""
    program = _enabled(batch_cycles=batch_cycles)
    step = CFG.timing.cycles_per_step
    due = program.outputs.cycle + 5
    for k in range(4):  # on the grid
        _write(program, 10.0 * (k + 1), due)
        program.run(due - program.outputs.cycle)
        due += step
    assert program.command_slip_cycles == 0
    program.run(step + 2)
    _write(program, 60.0, due)  # 3 cycles after its cycle: applies on arrival
    program.run(1)
    assert (program.late_commands, program.command_slip_cycles) == (1, 3)
    due += step + 3 - 2  # the next one due a step after the late one, less 2: re-anchored
    _write(program, 70.0, due)
    program.run(due - program.outputs.cycle)
    assert program.command_slip_cycles == 5
    due += 2 * step  # a missed step
    _write(program, 80.0, due)
    program.run(due - program.outputs.cycle)
    assert program.command_slip_cycles == 5
    _write(program, 0.0, 0)  # immediate (a stop): the grid starts anew
    program.run(7)
    _write(program, 90.0, program.outputs.cycle + 1)
    program.run(2)
    assert program.command_slip_cycles == 5


def test_a_command_scheduled_past_the_watchdog_is_a_fault_and_halts_the_axis() -> None:
    program = _enabled()
    _write(program, 100.0, 0)
    program.run(40)
    assert program.plant.velocity_mm_s[0] > 50.0
    _write(program, 100.0, program.outputs.cycle + WATCHDOG_CYCLES + 5)
    program.run(1)
    assert program.outputs.error and program.outputs.error_id == ERROR_BAD_COMMAND
    program.run(100)
    assert abs(program.plant.velocity_mm_s[0]) < 1.0  # halted (ramped down)


def test_a_disabled_drive_forgets_a_pending_command() -> None:
    program = _enabled()
    now = program.outputs.cycle
    _write(program, 100.0, now + 10)
    program.inputs = dataclasses.replace(program.inputs, enable=False)
    program.run(5)
    # Enabled again before the command cycle: the old command is gone, the new one (written
    # with the enable) still waits for its cycle.
    program.inputs = dataclasses.replace(program.inputs, enable=True)
    program.run(10)
    commands = _commands(program, now + 6, 10)
    np.testing.assert_array_equal(commands[:4], 0.0)
    np.testing.assert_array_equal(commands[4:], 100.0)


@settings(max_examples=40, deadline=None)
@given(start=st.sampled_from([0, 1_000, 2**32 - 7, 2**32 - 40]),
       lead=st.integers(1, 30), span=st.integers(1, 25))
def test_batched_cycles_switch_on_the_same_cycle_as_single_ones_across_the_wrap(
        start: int, lead: int, span: int) -> None:
    """The multi-cycle fast path and cycle-by-cycle stepping give the same drive commands,
    the switch on the scheduled cycle, also where the 32-bit counter wraps."""
    programs = [_enabled(batch_cycles=b, start_cycle=start) for b in (False, True)]
    scheduled = (programs[0].outputs.cycle + lead) & 0xFFFFFFFF
    for program in programs:
        _write(program, 120.0, scheduled or 1)
        left = 45
        while left:
            program.run(min(span, left))
            left -= min(span, left)
    first = (programs[0].outputs.cycle - 44) & 0xFFFFFFFF
    got = [_commands(p, first, 45) for p in programs]
    np.testing.assert_array_equal(got[0], got[1])
    switch = int(np.flatnonzero(got[0] == 120.0)[0])
    assert (first + switch) & 0xFFFFFFFF == (scheduled or 1)


def test_cycle_reached_is_modulo_the_counter() -> None:
    assert cycle_reached(5, 5) and cycle_reached(6, 5) and not cycle_reached(4, 5)
    assert cycle_reached(3, 2**32 - 2) and not cycle_reached(2**32 - 3, 2**32 - 2)


def test_the_lead_is_a_whole_number_of_cycles_shorter_than_a_step() -> None:
    assert TimingParams().command_lead_cycles == 10  # half the 20 ms step by default
    assert TimingParams(command_lead_s=0.004).command_lead_cycles == 4
    for bad in (0.0205, 0.020, -0.001, 0.0015):
        with pytest.raises(ConfigError, match="command_lead_s"):
            TimingParams(command_lead_s=bad).validate()
