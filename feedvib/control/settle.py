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
position error. For the same reason it waits after the plan's end until every sample it
reads was taken after that end (:func:`settle_quiet_steps`): a sample of the braking carries
the frame phase's error, which the first command would turn into a kick.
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

ADAPT_SCALES = tuple(round(0.75 + 0.05 * i, 2) for i in range(11))
"""The factors on the model's frequencies an adaptive regulator chooses among, 0.75–1.25:
the ±20 % the benchmarks detune and the ±25 % training randomises."""

LEAD_FRACTIONS = (1.0, 0.5)
"""Shares of :func:`loop_delay_s` the choice lets the lead predict over. The whole delay is
the right phase at the model's frequency. Half of it is what family axis 22 (4.9 Hz,
ζ 0.011, a 9.6 + 3.8 ms loop) needed with the PLC's half-step command delay: there, ζ 0.2,
4/s settled 91 % of the model's −20 % moves with the whole delay and 100 % with half of
it (median 2.47 s and 1.64 s), every shift of ±20 % with half; without a lead none of the
+20 % moves."""

MIN_LEAD_CONDITION = 0.4
"""The lead's prediction divides by ``sin ωh``: below 0.4 (a mode outside 3.3–21.7 Hz at 20 ms
steps) it would amplify the camera's noise more than 2.5 times. The floor was 0.5 until family
axis 102 (4.1 Hz, ζ 0.006, a 10 + 4.2 ms loop, sin ωh ≈ 0.49) showed that the delay matters
there too: without a lead no regulator settled every ±20 % shift on its model, and the robust
move took 1.37× the limit; with the half lead ζ 0.3, 4/s settled every shift at 0.82 s nominal.
The family's modes start at 4 Hz; a slower one gets no lead and relies on the robust move."""


@dataclass(frozen=True)
class SettleGains:
    """The regulator's gains in physical units."""

    deflection_gain_per_s: float
    """``c_q``: mm/s of command per mm of measured deflection (1/s)."""
    position_gain_per_s: float
    """``c_x``: mm/s of command per mm of position error (1/s)."""
    limit_mm_s: float
    """Largest |command| the regulator gives, mm/s."""
    omega_rad_s: float = 0.0
    """The damped mode's angular frequency on the model, rad/s (for the lead)."""
    lead_s: float = 0.0
    """How far ahead the deflection is predicted, s (0: the newest sample as it is)."""
    quiet_steps: int = 0
    """Control steps after the plan's end before the regulator acts
    (:func:`settle_quiet_steps`)."""
    frequency_scales: tuple[float, ...] = ()
    """Factors on the model's frequencies among which each move's regulator acts for the one
    that matched the measured deflection best during the plan
    (:mod:`feedvib.control.frequency_match`); empty: always the model's."""

    @classmethod
    def for_model(cls, config: RigConfig, added_damping: float,
                  position_bandwidth_per_s: float, lead: bool = False,
                  lead_fraction: float = 1.0, adapt: bool = False) -> SettleGains:
        """The gains that add ``added_damping`` (ζ) to ``config``'s slowest mode.

        :param config: the model (rig or surrogate) the plan was made for.
        :param added_damping: damping ratio to add (≥ 0).
        :param position_bandwidth_per_s: ``c_x`` (≥ 0, 1/s).
        :param lead: predict the deflection ahead (see :meth:`SettleRegulator.command_mm_s`).
        :param lead_fraction: with a lead, the share of :func:`loop_delay_s` it predicts over
            (in (0, 1]; the command's own delay on a PLC is added in full by
            :meth:`~feedvib.control.feedforward.MovePlanner.with_command_lead`).
        :param adapt: act, per move, for the frequency the plan's ringing showed
            (:data:`ADAPT_SCALES`; with a lead, those at which it stays well conditioned).
        :raises ConfigError: a negative or non-finite gain, a lead fraction outside (0, 1],
            a model without modes, or a lead the model's sampling can not give
            (:func:`lead_is_usable`).
        """
        for name, value in (("settle_damping", added_damping),
                            ("settle_bandwidth_per_s", position_bandwidth_per_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number ≥ 0, got {value}")
        if not 0.0 < lead_fraction <= 1.0:
            raise ConfigError(f"settle_lead_fraction must be in (0, 1], got {lead_fraction}")
        if not config.modes:
            raise ConfigError("the settle regulator needs a model with a vibration mode")
        slowest = min(config.modes, key=lambda mode: mode.freq_hz)
        omega = 2 * math.pi * slowest.freq_hz
        if lead and not lead_is_usable(config):
            raise ConfigError(f"a settle lead needs two deflection samples per step and a mode "
                              f"well below the control rate's Nyquist frequency "
                              f"(|sin ωh| ≥ {MIN_LEAD_CONDITION}); the model's "
                              f"{slowest.freq_hz:g} Hz is not")
        h = config.timing.control_step_s
        scales = tuple(scale for scale in ADAPT_SCALES if not lead
                       or _lead_conditioned(omega * scale * h)) if adapt else ()
        return cls(2 * added_damping * omega / slowest.gain, float(position_bandwidth_per_s),
                   LIMIT_FRACTION * config.limits.velocity_mm_s, omega,
                   lead_fraction * loop_delay_s(config) if lead else 0.0,
                   settle_quiet_steps(config, lead), scales if len(scales) > 1 else ())


def _lead_conditioned(omega_h: float) -> bool:
    return omega_h < math.pi and math.sin(omega_h) >= MIN_LEAD_CONDITION


def lead_is_usable(config: RigConfig) -> bool:
    """Whether the two-sample prediction is well conditioned for ``config``'s slowest mode:
    ``|sin ωh| ≥`` :data:`MIN_LEAD_CONDITION` (it divides by it), and two samples observed."""
    slowest = min(config.modes, key=lambda mode: mode.freq_hz)
    omega_h = 2 * math.pi * slowest.freq_hz * config.timing.control_step_s
    return config.task.deflection_history >= 2 and _lead_conditioned(omega_h)


def settle_quiet_steps(config: RigConfig, lead: bool) -> int:
    """Control steps after a plan's end until every deflection sample the regulator reads
    was taken after that end: the newest sample seen at a step is up to the camera's latency
    and a frame old, and a lead also reads the step before's.

    Why: while the plan brakes, the deflection changes by up to ~60 mm/s (family axis 0,
    5.6 Hz), and the frame phase, which the plan can not know, puts a sample that many
    milliseconds off: 0.1–0.5 mm of mismatch on axis 0. Read as ringing, it made the first
    command a kick of 4 mm/s that left the attachment above the tolerance; starting at the
    plan's end, the regulator settled 37 of 50 nominal moves 0.1–0.2 s after the plan alone
    (median 0.85 against 0.78 s), starting 2 steps later none of them (0.78 s).
    """
    age_s = config.sensors.camera_latency_s + 1.0 / config.sensors.camera_fps
    steps = math.ceil(age_s / config.timing.control_step_s - 1e-9)
    return steps + (1 if lead else 0)


def loop_delay_s(config: RigConfig) -> float:
    """How old the deflection is when the command it causes acts, on average, s: the
    camera's latency and half a frame (the sample's age at the step's start), half a control
    step (the command holds for a whole one) and the velocity loop's time constant."""
    sensors = config.sensors
    return (sensors.camera_latency_s + 0.5 / sensors.camera_fps
            + 0.5 * config.timing.control_step_s + config.axis.tau_v_s)


class SettleRegulator:
    """:class:`SettleGains` as a batched control law.

    :param gains: the gains.
    """

    def __init__(self, gains: SettleGains) -> None:
        self.gains = gains

    def command_mm_s(self, deflection_mm: np.ndarray, position_error_mm: np.ndarray,
                     previous_deflection_mm: np.ndarray | None = None,
                     step_s: float = 0.02, frequency_scale: np.ndarray | float = 1.0
                     ) -> np.ndarray:
        """(B,) velocity commands, mm/s, for the newest deflection samples and position
        errors (position − target) of a batch. NaN stays NaN (the envelope stops it).

        With a lead, the deflection is predicted ``T = lead_s`` ahead from the last two
        samples ``y₀, y₋₁`` (``h = step_s`` apart) as a sinusoid at the model's ω would
        continue: ``y(T) = (sin ω(T+h) · y₀ − sin ωT · y₋₁) / sin ωh``, which turns the delay's
        phase lag ``ωT`` into none at the model's frequency.

        :param deflection_mm: (B,) newest measured deflection, mm.
        :param position_error_mm: (B,) encoder position − target, mm.
        :param previous_deflection_mm: (B,) the sample before, mm (needed with a lead).
        :param step_s: time between the two samples, s.
        :param frequency_scale: (B,) or one factor on the model's frequency to act for (the
            gain ``c_q`` and the lead's ω scale with it; :attr:`SettleGains.frequency_scales`).
        """
        g = self.gains
        scale = np.asarray(frequency_scale, dtype=np.float64)
        deflection = np.asarray(deflection_mm, dtype=np.float64)
        if g.lead_s > 0:
            if previous_deflection_mm is None:
                raise ValueError("a regulator with a lead needs the previous deflection sample")
            w, lead = g.omega_rad_s * scale, g.lead_s
            deflection = ((np.sin(w * (lead + step_s)) * deflection
                           - np.sin(w * lead) * np.asarray(previous_deflection_mm))
                          / np.sin(w * step_s))
        command = (g.deflection_gain_per_s * scale * deflection
                   - g.position_gain_per_s * np.asarray(position_error_mm, dtype=np.float64))
        return np.clip(command, -g.limit_mm_s, g.limit_mm_s)
