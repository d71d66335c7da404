"""The settle regulator: active damping of the model's slowest mode once a planned move ends.

A plan made for the model leaves the true plant ringing when its frequencies are off. Once
the plan's commands have ended, :class:`SettleRegulator` commands, every control step::

    Δv = c_q · y − c_x · (x − target),      c_q = 2 ζ_add ω₁ / γ₁        (mm/s)

with ``y`` the newest measured deflection sample (mm), ``x − target`` the encoder's position
error (mm), ``ω₁, γ₁`` the model's slowest mode (rad/s, participation), clipped to
± :attr:`SettleGains.limit_mm_s`. Why this damps: the drive follows ``Δv`` within ``τ``, so
its acceleration is ``c_q · ẏ`` and the mode equation ``q̈ + 2ζωq̇ + ω²q = −γẍ`` gains the
damping ratio ``ζ_add``; the position term takes the carriage back to the target the damping
pushed it from, at ``c_x`` (1/s). The loop's delay (sensor latency, the camera frame, the
20 ms control step and ``τ``) turns the added damping into excitation as ``ω₁`` grows: on the
family of axes it helped up to about 10 Hz and destabilised the 13–23 Hz ones, so the gains
are chosen by simulating the model (:mod:`feedvib.train.settle_choice`), and 0 means off.

During the plan the regulator is silent: on the model the plan alone ends at rest, and the
camera's frame phase makes the measured deflection differ from the planned one by up to a
millimetre mid-move (a 4.1 Hz axis), which feedback during the plan would turn into
position error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError

LIMIT_FRACTION = 0.25
"""The regulator's command is clipped to this fraction of the velocity limit (a wrong gain or
a sensor glitch can not drive the axis at full speed; the envelope still applies on top)."""


@dataclass(frozen=True)
class SettleGains:
    """The regulator's gains in physical units."""

    deflection_gain_per_s: float
    """``c_q``: mm/s of command per mm of measured deflection (1/s)."""
    position_gain_per_s: float
    """``c_x``: mm/s of command per mm of position error (1/s)."""
    limit_mm_s: float
    """Largest |command| the regulator gives, mm/s."""

    @classmethod
    def for_model(cls, config: RigConfig, added_damping: float,
                  position_bandwidth_per_s: float) -> SettleGains:
        """The gains that add ``added_damping`` (ζ) to ``config``'s slowest mode.

        :param config: the model (rig or surrogate) the plan was made for.
        :param added_damping: damping ratio to add (≥ 0).
        :param position_bandwidth_per_s: ``c_x`` (≥ 0, 1/s).
        :raises ConfigError: a negative or non-finite gain, or a model without modes.
        """
        for name, value in (("settle_damping", added_damping),
                            ("settle_bandwidth_per_s", position_bandwidth_per_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number ≥ 0, got {value}")
        if not config.modes:
            raise ConfigError("the settle regulator needs a model with a vibration mode")
        slowest = min(config.modes, key=lambda mode: mode.freq_hz)
        omega = 2 * math.pi * slowest.freq_hz
        return cls(2 * added_damping * omega / slowest.gain, float(position_bandwidth_per_s),
                   LIMIT_FRACTION * config.limits.velocity_mm_s)


class SettleRegulator:
    """:class:`SettleGains` as a batched control law.

    :param gains: the gains.
    """

    def __init__(self, gains: SettleGains) -> None:
        self.gains = gains

    def command_mm_s(self, deflection_mm: np.ndarray, position_error_mm: np.ndarray
                     ) -> np.ndarray:
        """(B,) velocity commands, mm/s, for the newest deflection samples and position
        errors (position − target) of a batch. NaN stays NaN (the envelope stops it).

        :param deflection_mm: (B,) newest measured deflection, mm.
        :param position_error_mm: (B,) encoder position − target, mm.
        """
        g = self.gains
        command = (g.deflection_gain_per_s * np.asarray(deflection_mm, dtype=np.float64)
                   - g.position_gain_per_s * np.asarray(position_error_mm, dtype=np.float64))
        return np.clip(command, -g.limit_mm_s, g.limit_mm_s)
