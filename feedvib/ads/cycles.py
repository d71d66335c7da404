"""The PLC cycle counter is a UDINT: it wraps to 0 after 2³² cycles (49.7 days at 1 ms).

Logs need a time base that only grows, so the PC side unwraps every cycle it reads into a
plain integer, relative to a cycle it already knows: a counter's value is the known cycle
plus the *signed* 32-bit distance to it. That is exact as long as the two lie within 2³¹
cycles (24.9 days) of each other, which they do for every read of one session (each read is
unwrapped against the previous one) and for the sample buffer and camera stamps (a few
hundred cycles from the read they come with).
"""

from __future__ import annotations

import numpy as np

from feedvib.errors import DeviceError

UDINT_WRAP = 1 << 32
"""Values of a UDINT."""
_HALF = 1 << 31


def unwrap_cycle(raw: int, near: int) -> int:
    """The unwrapped cycle whose low 32 bits are ``raw``, closest to the unwrapped ``near``."""
    return near + ((int(raw) - near + _HALF) % UDINT_WRAP) - _HALF


def unwrap_cycles(raw: np.ndarray, near: int) -> np.ndarray:
    """:func:`unwrap_cycle` of an array of counter values (float64 or int; exact below 2⁵³)."""
    raw = np.asarray(raw, dtype=np.float64)
    return near + np.mod(raw - near + _HALF, UDINT_WRAP) - _HALF


class CycleCounter:
    """Unwraps the successive counter values of one session."""

    def __init__(self) -> None:
        self.last: int | None = None
        """The last unwrapped cycle (None before the first read)."""

    def unwrap(self, raw: int) -> int:
        """The unwrapped value of the next read (the first read is taken as is).

        :raises DeviceError: the counter went back: the PLC's task started anew (a cold
            reset, a new download). Its program state, watchdog and command grid are new,
            and a log's time base would run backwards. The next read goes on from the new
            count, so the session can stop the axis and be enabled again.
        """
        if self.last is None:
            self.last = int(raw)
            return self.last
        cycle = unwrap_cycle(raw, self.last)
        if cycle < self.last:
            before, self.last = self.last, cycle
            raise DeviceError(f"the PLC's cycle counter went back from {before % UDINT_WRAP} "
                              f"to {int(raw)}: its task restarted; enable the axis again")
        self.last = cycle
        return self.last


class CommandSchedule:
    """The PLC cycles from which successive commands apply (the optional command cycle,
    docs/design.md §5): a whole control step apart, so the drive sees every command change on
    an even grid whatever the jitter of the PC's writes.

    Each command is due ``lead_cycles`` after the cycle of the state it answers; the schedule
    keeps one step on from the last command's cycle, so that every command drives the axis
    for exactly one step, while that can hold: the write must reach the PLC before its
    command cycle (a read up to :attr:`late_tolerance_cycles` late leaves it a fifth of the
    lead) and after the last command took over (a read up to ``step − lead`` cycles early).
    Otherwise (the first command, a missed step, a long pause of the PLC's task) it anchors
    anew at the due cycle, and the command before lasts more or less than a step.

    :param step_cycles: PLC cycles per control step.
    :param lead_cycles: PLC cycles from a read to its command.
    """

    def __init__(self, step_cycles: int, lead_cycles: int) -> None:
        self.step_cycles, self.lead_cycles = step_cycles, lead_cycles
        self.last: int | None = None
        """The unwrapped cycle of the last scheduled command (None: none since a reset)."""
        self.anchors = 0
        """Commands that anchored the grid anew (the first after a reset included)."""
        self.late_tolerance_cycles = max(0, lead_cycles - max(1, lead_cycles // 5))
        """A read this many cycles late still keeps the grid (its write has a fifth of the lead,
        at least a cycle, to arrive before its command cycle)."""
        self.early_tolerance_cycles = max(1, step_cycles - lead_cycles)
        """A read this many cycles early still keeps the grid (the last command took over)."""

    def next(self, read_cycle: int) -> int:
        """The command cycle (a UDINT, never the "at once" 0) for a command answering the
        state read at the unwrapped ``read_cycle``."""
        lag = self.lag_cycles(read_cycle)
        if lag is None or not -self.late_tolerance_cycles <= lag <= self.early_tolerance_cycles:
            self.last = read_cycle + self.lead_cycles - self.step_cycles
            self.anchors += 1
        cycle = self.last + self.step_cycles
        self.last = cycle
        return (cycle % UDINT_WRAP) or 1

    def lag_cycles(self, read_cycle: int) -> int | None:
        """How many cycles earlier than the grid expects it the state was read at the
        unwrapped ``read_cycle`` (the next command is due ``lead_cycles`` after it): positive
        when the PLC is behind the PC (its task paused, or its clock runs slow), negative when
        the read came late; None before the first command of a grid."""
        if self.last is None:
            return None
        return self.last + self.step_cycles - self.lead_cycles - int(read_cycle)

    def reset(self) -> None:
        """Forget the grid (a command applied at once: stop, enable, a new session)."""
        self.last = None
