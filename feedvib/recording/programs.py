"""Excitation programs for identification: what the axis does while it is recorded.

Each program turns (time, measured position) into a velocity command once per control step
and reports the events worth logging. Every command still goes through the safety envelope
(``SafeAxis`` on hardware, :func:`feedvib.safety.clamp_velocity` in simulation); the programs
themselves also stay inside the soft limits with a margin, so the envelope rarely has to act.

=========  =================================================================================
moves      random point-to-point moves across the stroke at several speeds, each followed
           by a dwell so the ringing decays on record (the step responses identification needs)
chirp      a logarithmic velocity sweep through the expected vibration band around the middle
           of the stroke, amplitude limited by speed, acceleration and travel
prbs       a pseudo-random binary velocity signal (PRBS-9, ±speed), steered back to the middle
           when it drifts (broadband excitation)
manual     zero command: the axis holds while the structure is excited by hand
=========  =================================================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError

Event = tuple[str, dict[str, Any]]

PROGRAMS = ("moves", "chirp", "prbs", "manual")


@dataclass
class Program:
    """Base: the rig's geometry and limits, and the step interface."""

    config: RigConfig
    rng: np.random.Generator
    margin_mm: float = 10.0
    name: str = "manual"

    @property
    def lo_mm(self) -> float:
        return self.config.limits.soft_min_mm + self.margin_mm

    @property
    def hi_mm(self) -> float:
        return self.config.limits.soft_max_mm - self.margin_mm

    @property
    def center_mm(self) -> float:
        return 0.5 * (self.lo_mm + self.hi_mm)

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Event]]:
        """The velocity command for the coming control step, and events to log."""
        return 0.0, []

    def describe(self) -> dict[str, Any]:
        """Parameters of the program (stored in the ``recording`` metadata)."""
        return {"program": self.name}


@dataclass
class RandomMoves(Program):
    """Random point-to-point moves at several speeds, each followed by a dwell.

    The velocity profile is the time-optimal one for a deceleration of ``decel_fraction`` of
    the drive's limit (``v = min(speed, √(2·a·|e|))`` towards the target), so a move ends
    without overshoot but with the abrupt stop that excites the structure.
    """

    speeds_frac: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    dwell_s: tuple[float, float] = (0.6, 1.5)
    decel_fraction: float = 0.5
    name: str = "moves"
    _target: float | None = field(default=None, repr=False)
    _speed: float = field(default=0.0, repr=False)
    _hold_until: float = field(default=0.0, repr=False)
    _arrived: bool = field(default=False, repr=False)

    def _new_move(self, time_s: float, position_mm: float) -> Event:
        task = self.config.task
        for _ in range(100):
            target = float(self.rng.uniform(self.lo_mm, self.hi_mm))
            if abs(target - position_mm) >= max(task.min_move_mm, 1.0):
                break
        self._target = round(target, 3)
        self._speed = float(self.rng.choice(self.speeds_frac)) * self.config.limits.velocity_mm_s
        self._arrived = False
        return "move_start", {"from_mm": round(position_mm, 3), "target_mm": self._target,
                              "speed_mm_s": self._speed}

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Event]]:
        events: list[Event] = []
        if self._target is None or (self._arrived and time_s >= self._hold_until):
            events.append(self._new_move(time_s, position_mm))
        error = self._target - position_mm
        tol = max(self.config.task.position_tol_min_mm, 0.05)
        if not self._arrived and abs(error) <= tol:
            self._arrived = True
            self._hold_until = time_s + float(self.rng.uniform(*self.dwell_s))
            events.append(("target", {"target_mm": self._target,
                                      "position_mm": round(position_mm, 4)}))
        a = self.decel_fraction * self.config.axis.accel_limit_mm_s2
        # √(2·a·|e|): the speed from which braking at a stops at the target. Close to it a
        # proportional term (gain 1/(4τ), well inside the stability bound of a loop that
        # acts once per control step) takes over, so that a small overshoot is corrected.
        gain_1_s = 0.25 / max(self.config.axis.tau_v_s, self.config.timing.control_step_s)
        speed = min(self._speed, math.sqrt(2.0 * a * abs(error)), gain_1_s * abs(error))
        return math.copysign(speed, error), events

    def describe(self) -> dict[str, Any]:
        return {"program": self.name, "speeds_mm_s": [s * self.config.limits.velocity_mm_s
                                                      for s in self.speeds_frac],
                "dwell_s": list(self.dwell_s), "decel_fraction": self.decel_fraction}


def vibration_band_hz(config: RigConfig) -> tuple[float, float]:
    """The band a chirp should cover: around every configured and randomised frequency."""
    freqs = [m.freq_hz for m in config.modes]
    if config.randomize.freq_hz is not None:
        freqs += list(config.randomize.freq_hz)
    nyquist = 0.5 / config.timing.control_step_s
    return max(0.5 * min(freqs), 0.5), min(2.0 * max(freqs), 0.8 * nyquist)


@dataclass
class Chirp(Program):
    """A logarithmic velocity sweep ``v = A(f) sin φ(t)`` from ``f0`` to ``f1`` Hz, repeated.

    The amplitude is the largest that keeps speed ≤ ``speed_frac``·limit, acceleration
    2πf·A ≤ ``accel_frac``·limit and travel A/(2πf) inside the stroke; a weak position loop
    keeps the sweep centred.
    """

    f0_hz: float = 2.0
    f1_hz: float = 20.0
    sweep_s: float = 20.0
    speed_frac: float = 0.6
    accel_frac: float = 0.1
    center_gain_1_s: float = 1.0
    name: str = "chirp"
    _phase: float = field(default=0.0, repr=False)
    _last_t: float | None = field(default=None, repr=False)
    _sweep: int = field(default=-1, repr=False)

    def frequency_hz(self, time_s: float) -> float:
        frac = (time_s % self.sweep_s) / self.sweep_s
        return self.f0_hz * (self.f1_hz / self.f0_hz) ** frac

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Event]]:
        events: list[Event] = []
        sweep = int(time_s // self.sweep_s)
        if sweep != self._sweep:
            self._sweep = sweep
            events.append(("move_start", {"chirp_f0_hz": self.f0_hz, "chirp_f1_hz": self.f1_hz,
                                          "sweep": sweep}))
        f = self.frequency_hz(time_s)
        if self._last_t is not None:
            self._phase += 2.0 * math.pi * f * (time_s - self._last_t)
        self._last_t = time_s
        w = 2.0 * math.pi * f
        lim = self.config.limits
        travel = 0.4 * (self.hi_mm - self.lo_mm)
        amplitude = min(self.speed_frac * lim.velocity_mm_s,
                        self.accel_frac * self.config.axis.accel_limit_mm_s2 / w, travel * w)
        v = amplitude * math.sin(self._phase)
        v += self.center_gain_1_s * (self.center_mm - position_mm)
        return v, events

    def describe(self) -> dict[str, Any]:
        return {"program": self.name, "f0_hz": self.f0_hz, "f1_hz": self.f1_hz,
                "sweep_s": self.sweep_s, "speed_frac": self.speed_frac,
                "accel_frac": self.accel_frac}


@dataclass
class Prbs(Program):
    """A PRBS-9 velocity signal of ±``speed_frac``·limit with a bit every ``bit_steps`` steps.

    The maximum-length sequence (x⁹ + x⁵ + 1) has a flat spectrum up to about
    1/(bit time); near a soft limit the sign is forced towards the middle, so the axis
    wanders inside the stroke.
    """

    speed_frac: float = 0.1
    bit_steps: int = 2
    drift_frac: float = 0.35
    name: str = "prbs"
    _register: int = field(default=0, repr=False)
    _count: int = field(default=0, repr=False)
    _level: float = field(default=1.0, repr=False)

    def __post_init__(self) -> None:
        self._register = int(self.rng.integers(1, 2**9))

    def _next_bit(self) -> int:
        bit = ((self._register >> 8) ^ (self._register >> 4)) & 1
        self._register = ((self._register << 1) | bit) & 0x1FF
        return bit

    def step(self, time_s: float, position_mm: float) -> tuple[float, list[Event]]:
        events: list[Event] = []
        if self._count % self.bit_steps == 0:
            self._level = 1.0 if self._next_bit() else -1.0
            offset = position_mm - self.center_mm
            if abs(offset) > self.drift_frac * (self.hi_mm - self.lo_mm):
                self._level = -math.copysign(1.0, offset)
        if self._count == 0:
            events.append(("move_start", {"prbs_speed_mm_s": self.speed_frac
                                          * self.config.limits.velocity_mm_s}))
        self._count += 1
        return self._level * self.speed_frac * self.config.limits.velocity_mm_s, events

    def describe(self) -> dict[str, Any]:
        return {"program": self.name, "speed_mm_s": self.speed_frac
                * self.config.limits.velocity_mm_s, "bit_s": self.bit_steps
                * self.config.timing.control_step_s, "order": 9}


def make_program(name: str, config: RigConfig, rng: np.random.Generator) -> Program:
    """The named program for a rig.

    :raises ConfigError: unknown program name.
    """
    if name == "moves":
        return RandomMoves(config, rng)
    if name == "chirp":
        f0, f1 = vibration_band_hz(config)
        return Chirp(config, rng, f0_hz=f0, f1_hz=f1)
    if name == "prbs":
        return Prbs(config, rng)
    if name == "manual":
        return Program(config, rng)
    raise ConfigError(f"--program must be one of {', '.join(PROGRAMS)}, got {name!r}")
