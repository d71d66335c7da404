"""Units used throughout feedvib: mm, mm/s, mm/s², s, Hz. Names carry the unit where ambiguous."""

from __future__ import annotations

import math

MM_PER_M = 1000.0
UM_PER_MM = 1000.0
MS_PER_S = 1000.0


def hz_to_rad_s(freq_hz: float) -> float:
    """Angular frequency in rad/s of a frequency in Hz."""
    return 2.0 * math.pi * freq_hz


def rad_s_to_hz(omega_rad_s: float) -> float:
    """Frequency in Hz of an angular frequency in rad/s."""
    return omega_rad_s / (2.0 * math.pi)
