"""Input shapers: impulse sequences that cancel the vibration of a known mode.

Convolving a command with a shaper's impulses (amplitudes summing to 1, so the distance is
kept) makes the vibration each impulse excites cancel the others' at the design frequency.
Formulas, with ``K = exp(−ζπ/√(1−ζ²))`` and the damped period ``T_d = 1/(f√(1−ζ²))``:

=====  ==============================================  ===========================
type   amplitudes (before normalising to sum 1)        times
=====  ==============================================  ===========================
ZV     1, K                                            0, T_d/2
ZVD    1, 2K, K²                                       0, T_d/2, T_d
MZV    1−1/√2, (√2−1)K', (1−1/√2)K'²,                  0, 3T_d/8, 3T_d/4
       K' = exp(−0.75ζπ/√(1−ζ²))
EI     (1+V)/4, (1−V)/2·K, (1+V)/4·K²   (V = 0.05)     0, T_d/2, T_d
=====  ==============================================  ===========================

ZV and ZVD are Singer & Seering (1990); MZV and EI are Singhose's (EI: Singhose, Seering &
Singer 1994, exact for ζ = 0, with the impulses weighted by the mode's decay between them as
for ZV/ZVD, which keeps the vibration at the design point at V for light damping).

:func:`residual_vibration_ratio` is the closed form of Singer & Seering: the amplitude of the
vibration left after the last impulse relative to that of a single unit impulse,

    V(ω, ζ) = e^{−ζω t_N} √[(Σ Aᵢ e^{ζω tᵢ} cos ω_d tᵢ)² + (Σ Aᵢ e^{ζω tᵢ} sin ω_d tᵢ)²].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from feedvib.errors import ConfigError

SHAPER_TYPES = ("zv", "zvd", "mzv", "ei")
"""The shaper types :func:`design_shaper` knows."""

EI_VIBRATION_TOL = 0.05
"""Residual vibration the EI shaper tolerates at its design frequency (5 %)."""


@dataclass(frozen=True)
class Shaper:
    """An impulse sequence: amplitudes summing to 1 at non-decreasing times from 0."""

    amplitudes: tuple[float, ...]
    """Impulse amplitudes (dimensionless, sum 1)."""
    times_s: tuple[float, ...]
    """Impulse times, s; the first is 0."""
    kind: str = "custom"
    """Which design produced it (``zv``, ``zvd``, ``mzv``, ``ei`` or ``custom``)."""
    freq_hz: float = math.nan
    """Design (undamped natural) frequency, Hz."""
    damping: float = math.nan
    """Design damping ratio."""

    def __post_init__(self) -> None:
        if len(self.amplitudes) != len(self.times_s) or not self.amplitudes:
            raise ConfigError("a shaper needs as many impulse times as amplitudes (at least one)")
        if abs(sum(self.amplitudes) - 1.0) > 1e-9:
            raise ConfigError(f"shaper amplitudes must sum to 1, got {sum(self.amplitudes)}")
        times = self.times_s
        if any(b < a for a, b in zip(times, times[1:], strict=False)) or times[0] != 0:
            raise ConfigError("shaper impulse times must start at 0 and not decrease")

    @property
    def duration_s(self) -> float:
        """Time of the last impulse, s: the delay the shaper adds to a move."""
        return self.times_s[-1]

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form, ``{"amplitudes": [...], "times_s": [...], ...}``."""
        return {"type": self.kind, "freq_hz": self.freq_hz, "damping": self.damping,
                "amplitudes": list(self.amplitudes), "times_s": list(self.times_s)}


def check_mode(freq_hz: float, damping: float) -> None:
    """Raise :class:`ConfigError` unless ``freq_hz > 0`` and ``0 ≤ damping < 1``."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ConfigError(f"shaper frequency must be a positive number of Hz, got {freq_hz}")
    if not (math.isfinite(damping) and 0.0 <= damping < 1.0):
        raise ConfigError(f"damping ratio must be in [0, 1), got {damping}")


def design_shaper(kind: str, freq_hz: float, damping: float) -> Shaper:
    """The ZV, ZVD, MZV or EI shaper for a mode.

    :param kind: ``zv``, ``zvd``, ``mzv`` or ``ei`` (case-insensitive).
    :param freq_hz: undamped natural frequency of the mode, Hz (> 0).
    :param damping: damping ratio ζ of the mode, 0 ≤ ζ < 1.
    :raises ConfigError: unknown type or a frequency/damping out of range.
    """
    kind = kind.lower()
    if kind not in SHAPER_TYPES:
        raise ConfigError(f"unknown shaper type {kind!r}; choose one of {', '.join(SHAPER_TYPES)}")
    check_mode(freq_hz, damping)
    root = math.sqrt(1.0 - damping * damping)
    period_s = 1.0 / (freq_hz * root)  # damped period T_d
    k = math.exp(-damping * math.pi / root)  # decay over half a damped period
    if kind == "zv":
        raw, times = [1.0, k], [0.0, period_s / 2]
    elif kind == "zvd":
        raw, times = [1.0, 2 * k, k * k], [0.0, period_s / 2, period_s]
    elif kind == "mzv":
        # Impulses 135° apart in damped phase: 1 : √2 : 1 sums to zero as vectors.
        k3 = math.exp(-0.75 * damping * math.pi / root)
        a1 = 1.0 - 1.0 / math.sqrt(2.0)
        raw, times = [a1, (math.sqrt(2.0) - 1.0) * k3, a1 * k3 * k3], [
            0.0, 0.375 * period_s, 0.75 * period_s]
    else:
        v = EI_VIBRATION_TOL
        raw, times = [(1 + v) / 4, (1 - v) / 2 * k, (1 + v) / 4 * k * k], [
            0.0, period_s / 2, period_s]
    total = sum(raw)
    return Shaper(tuple(a / total for a in raw), tuple(times), kind, float(freq_hz),
                  float(damping))


def residual_vibration_ratio(shaper: Shaper, freq_hz: float | np.ndarray, damping: float
                             ) -> float | np.ndarray:
    """Singer & Seering's V(ω, ζ): residual vibration relative to an unshaped impulse.

    :param shaper: the impulse sequence.
    :param freq_hz: the TRUE mode's undamped natural frequency (scalar or array), Hz.
    :param damping: the true mode's damping ratio.
    :returns: V ≥ 0 (0 = no residual vibration, 1 = as much as without shaping), same shape
        as ``freq_hz``.
    """
    if not 0.0 <= damping < 1.0:
        raise ConfigError(f"damping ratio must be in [0, 1), got {damping}")
    omega = 2.0 * np.pi * np.asarray(freq_hz, dtype=np.float64)
    omega_d = omega * math.sqrt(1.0 - damping * damping)
    amps = np.asarray(shaper.amplitudes)
    times = np.asarray(shaper.times_s)
    # Exponents relative to the last impulse: e^{−ζω(t_N − tᵢ)} ≤ 1, no overflow.
    decay = amps * np.exp(-damping * omega[..., None] * (times[-1] - times))
    phase = omega_d[..., None] * times
    value = np.hypot((decay * np.cos(phase)).sum(-1), (decay * np.sin(phase)).sum(-1))
    return float(value) if np.ndim(freq_hz) == 0 else value


def residual_vibration_curve(shaper: Shaper, damping: float, freq_hz: np.ndarray | None = None,
                             n_points: int = 401) -> tuple[np.ndarray, np.ndarray]:
    """V over a frequency range, by default 0–2× the design frequency.

    :returns: ``(freq_hz, V)`` arrays.
    """
    if freq_hz is None:
        if not math.isfinite(shaper.freq_hz):
            raise ConfigError("give freq_hz for a shaper without a design frequency")
        freq_hz = np.linspace(0.0, 2.0 * shaper.freq_hz, n_points)
    freq_hz = np.asarray(freq_hz, dtype=np.float64)
    return freq_hz, np.asarray(residual_vibration_ratio(shaper, freq_hz, damping))
