"""The PLC's UDINT cycle counter wraps after 2³² cycles; the PC unwraps it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from feedvib.ads.axis_io import sample_rows
from feedvib.ads.cycles import UDINT_WRAP, CycleCounter, unwrap_cycle, unwrap_cycles
from feedvib.errors import DeviceError
from feedvib.plc.symbols import SAMPLE_COLUMNS, SAMPLE_SLOTS


def test_unwrap_across_the_wrap() -> None:
    near = UDINT_WRAP - 5  # 4294967291, the raw value too
    assert unwrap_cycle(3, near) == UDINT_WRAP + 3  # wrapped: 8 cycles later
    assert unwrap_cycle(UDINT_WRAP - 10, near) == UDINT_WRAP - 10  # 5 cycles earlier
    assert unwrap_cycle(UDINT_WRAP - 10, UDINT_WRAP + 2) == UDINT_WRAP - 10  # read after it
    counter = CycleCounter()
    raws = [UDINT_WRAP - 40, UDINT_WRAP - 20, 0, 20, 40]
    assert [counter.unwrap(r) for r in raws] == [UDINT_WRAP - 40, UDINT_WRAP - 20, UDINT_WRAP,
                                                UDINT_WRAP + 20, UDINT_WRAP + 40]


def test_a_counter_that_goes_back_is_a_restarted_plc_said_once() -> None:
    counter = CycleCounter()
    # A wrap counts on, and the same cycle read twice (two reads within 1 ms) stands.
    raws = (UDINT_WRAP - 3, 2, 2)
    assert [counter.unwrap(r) for r in raws] == [UDINT_WRAP - 3, UDINT_WRAP + 2, UDINT_WRAP + 2]
    with pytest.raises(DeviceError, match="went back from 2 to 0: its task restarted"):
        counter.unwrap(0)
    assert counter.unwrap(7) == UDINT_WRAP + 7  # counting on from the new start


@given(near=st.integers(0, 1 << 45), delta=st.integers(-(1 << 31) + 1, (1 << 31) - 1))
def test_unwrap_recovers_any_cycle_within_half_the_range(near: int, delta: int) -> None:
    true = max(0, near + delta)
    assert unwrap_cycle(true % UDINT_WRAP, near) == true
    assert unwrap_cycles(np.array([float(true % UDINT_WRAP)]), near)[0] == true


def test_sample_buffer_rows_sort_across_the_wrap() -> None:
    """Ring rows of cycles 2³²−60 … 2³²+67 (raw 0 … 67 after the wrap) come out in time order."""
    cycles = np.arange(UDINT_WRAP - 60, UDINT_WRAP + SAMPLE_SLOTS - 60)
    ring = np.full((SAMPLE_SLOTS, len(SAMPLE_COLUMNS)), np.nan)
    for c in cycles:
        ring[c % SAMPLE_SLOTS, :2] = (c % UDINT_WRAP, float(c - cycles[0]))
        ring[c % SAMPLE_SLOTS, 2:] = 0.0
    rows = sample_rows(ring.ravel(), near_cycle=int(cycles[-1]))
    np.testing.assert_array_equal(rows[:, 0], cycles)
    np.testing.assert_array_equal(rows[:, 1], np.arange(SAMPLE_SLOTS))
    # Without unwrapping the raw counter sorts the wrapped rows first: the bug this prevents.
    raw = sample_rows(ring.ravel())
    assert raw[0, 0] == 0 and raw[-1, 0] == UDINT_WRAP - 1


def test_command_schedule_keeps_a_step_grid_while_every_command_can_last_one_step() -> None:
    from feedvib.ads.cycles import CommandSchedule

    schedule = CommandSchedule(step_cycles=20, lead_cycles=10)
    # Reads jitter by up to ±3 cycles around a 20-cycle grid: the commands stay on it.
    reads = 1000 + 20 * np.arange(8) + np.array([0, 2, -3, 1, 3, -2, 0, 1])
    cycles = [schedule.next(int(r)) for r in reads]
    assert cycles == [1010 + 20 * k for k in range(8)] and schedule.anchors == 1
    # A missed step (the next read 40 cycles on) anchors anew.
    last = int(reads[-1]) + 40
    assert schedule.next(last) == last + 10 and schedule.anchors == 2
    # A PLC that paused 8 cycles, or a read 8 cycles late, keeps the grid: every command still
    # drives one step (8 late leaves the write 2 cycles, a fifth of the lead).
    assert schedule.lag_cycles(last + 12) == 8 and schedule.next(last + 12) == last + 30
    assert schedule.lag_cycles(last + 48) == -8 and schedule.next(last + 48) == last + 50
    # 11 cycles paused: the last command has not taken over yet; 9 late: no time to write.
    assert schedule.next(last + 49) == last + 59
    assert schedule.next(last + 78) == last + 88 and schedule.anchors == 4
    schedule.reset()
    assert schedule.next(5000) == 5010 and schedule.anchors == 5
    # The counter wraps; 0 ("at once") is never a schedule.
    wrap = CommandSchedule(step_cycles=20, lead_cycles=10)
    assert wrap.next(2**32 - 15) == 2**32 - 5
    assert wrap.next(2**32 + 5) == 15
    assert CommandSchedule(20, 10).next(2**32 - 10) == 1
