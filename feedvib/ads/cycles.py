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
        """The unwrapped value of the next read (the first read is taken as is)."""
        self.last = int(raw) if self.last is None else unwrap_cycle(raw, self.last)
        return self.last


class CommandSchedule:
    """The PLC cycles from which successive commands apply (the optional command cycle,
    docs/design.md §5): a whole control step apart, so the drive sees every command change on
    an even grid whatever the jitter of the PC's writes.

    Each command is due ``lead_cycles`` after the cycle of the state it answers; the schedule
    keeps one step on from the last command's cycle and anchors anew at that due cycle when
    the two drift apart by more than a quarter step (the first command, a missed step, a PLC
    task that paused).

    :param step_cycles: PLC cycles per control step.
    :param lead_cycles: PLC cycles from a read to its command.
    """

    def __init__(self, step_cycles: int, lead_cycles: int) -> None:
        self.step_cycles, self.lead_cycles = step_cycles, lead_cycles
        self.last: int | None = None
        """The unwrapped cycle of the last scheduled command (None: none since a reset)."""
        self.anchors = 0
        """Commands that anchored the grid anew (the first after a reset included)."""

    def next(self, read_cycle: int) -> int:
        """The command cycle (a UDINT, never the "at once" 0) for a command answering the
        state read at the unwrapped ``read_cycle``."""
        due = read_cycle + self.lead_cycles
        cycle = None if self.last is None else self.last + self.step_cycles
        if cycle is None or abs(cycle - due) > self.step_cycles // 4:
            cycle = due
            self.anchors += 1
        self.last = cycle
        return (cycle % UDINT_WRAP) or 1

    def reset(self) -> None:
        """Forget the grid (a command applied at once: stop, enable, a new session)."""
        self.last = None
