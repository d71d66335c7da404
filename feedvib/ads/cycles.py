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
