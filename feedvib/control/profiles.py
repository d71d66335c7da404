"""Shapers applied as practitioners apply them: to an acceleration-limited velocity profile.

A velocity STEP hits a lightly damped mode like an impulse: a ZV-shaped step cancels only if
its two half-steps land within a fraction of a millisecond of the design (ZV settled 0 of 20
moves on a 6 Hz, ζ = 0.008 axis). Printers (Klipper) and CNC controls shape a trapezoid
instead — the mode then sees acceleration changes of ``a`` instead of velocity jumps, whose
vibration is smaller by ``a/(ω·v)`` (≈ 0.2 for 4 m/s² at 6 Hz and 400 mm/s) before any
shaping, and the residual after shaping scales with that.

* :func:`trapezoid_commands`: the trapezoid (triangle when short) sampled at the control
  step as the AVERAGE velocity over each step, so ``Σ cmd·Δ`` is the distance exactly.
* :func:`scurve_commands`: the jerk-limited S-curve, the trapezoid convolved with a moving
  average of ``jerk_steps`` steps (acceleration ramps over ``jerk_steps·Δ``).
* :func:`profile_move`: trapezoid (or S-curve) ⊛ the shaper's taps at the control step
  (:func:`feedvib.control.moves.discrete_shaper`, ``matched`` by default: exact cancellation
  of the design mode in the drive's linear regime), trimmed on the model to end exactly at
  the target.
* :func:`choose_accel`: the profile's acceleration, like Klipper's ``max_accel``: a few
  accelerations are tried on the MODEL plant for moves from short to long; those whose
  moves saturate the drive (``|v_cmd − v| > a_max·τ`` at a step start, where the drive
  leaves its linear regime — see :mod:`feedvib.plant.model` — and no linear shaper holds) or
  do not settle are dropped, and the fastest of the rest (least total settling time) wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.moves import (
    model_plant,
    shape_commands,
    simulate_commands,
    trim_to_distance,
)
from feedvib.errors import ConfigError
from feedvib.metrics import move_metrics
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import mode_deflection

ACCEL_FRACTIONS = (1.0, 0.7, 0.5, 0.4, 0.3, 0.2, 0.14, 0.1, 0.07, 0.05)
"""Accelerations tried by :func:`choose_accel`, as fractions of the drive's limit."""
PROBE_MOVES = 7
"""Distances each candidate acceleration is tried on (:func:`probe_distances`)."""
SATURATION_MARGIN = 0.98
"""A move counts as saturating when ``|v_cmd − v|`` reaches this fraction of a_max·τ."""


def trapezoid_position_mm(t_s: np.ndarray, distance_mm: float, velocity_mm_s: float,
                          accel_mm_s2: float) -> np.ndarray:
    """Position along the trapezoidal (or triangular) profile at times ``t_s`` (≥ 0), mm.

    :param distance_mm: the (positive) distance.
    :param velocity_mm_s: cruise speed (> 0).
    :param accel_mm_s2: acceleration and deceleration (> 0).
    """
    v, a, d = velocity_mm_s, accel_mm_s2, distance_mm
    if d * a < v * v:  # no cruise: a triangle peaking at √(a·d)
        v = math.sqrt(a * d)
    t_a = v / a
    t_total = d / v + t_a
    t = np.clip(np.asarray(t_s, dtype=np.float64), 0.0, t_total)
    accel = 0.5 * a * np.minimum(t, t_a) ** 2
    cruise = v * np.clip(t - t_a, 0.0, None)
    decel_t = np.clip(t - (t_total - t_a), 0.0, None)
    return accel + cruise - 0.5 * a * decel_t**2


def _check(distance_mm: float, velocity_mm_s: float, accel_mm_s2: float, step_s: float) -> None:
    if not (math.isfinite(distance_mm) and velocity_mm_s > 0 and accel_mm_s2 > 0
            and step_s > 0):
        raise ConfigError("a profile needs a finite distance and positive velocity, "
                          f"acceleration and step (got {distance_mm}, {velocity_mm_s}, "
                          f"{accel_mm_s2}, {step_s})")


def trapezoid_commands(distance_mm: float, velocity_mm_s: float, accel_mm_s2: float,
                       step_s: float) -> np.ndarray:
    """The trapezoid as commands held for a control step each: the average velocity per step.

    :param distance_mm: signed distance, mm.
    :param velocity_mm_s: cruise speed limit (> 0), mm/s.
    :param accel_mm_s2: acceleration (> 0), mm/s².
    :param step_s: control step, s.
    :returns: (N,) commands with ``Σ commands · step_s == distance_mm``.
    """
    _check(distance_mm, velocity_mm_s, accel_mm_s2, step_s)
    d = abs(distance_mm)
    if d == 0:
        return np.zeros(0)
    v = min(velocity_mm_s, math.sqrt(accel_mm_s2 * d))
    t_total = d / v + v / accel_mm_s2
    n = int(math.ceil(t_total / step_s - 1e-9))
    p = trapezoid_position_mm(np.arange(n + 1) * step_s, d, velocity_mm_s, accel_mm_s2)
    p[-1] = d  # the end of the last step is past the profile's end
    return math.copysign(1.0, distance_mm) * np.diff(p) / step_s


def scurve_commands(distance_mm: float, velocity_mm_s: float, accel_mm_s2: float,
                    step_s: float, jerk_steps: int) -> np.ndarray:
    """The jerk-limited S-curve: the trapezoid averaged over ``jerk_steps`` control steps.

    A moving average of duration T_j turns each acceleration step into a ramp of T_j (jerk
    ``a/T_j``) and keeps the distance; ``jerk_steps = 1`` is the trapezoid itself.
    """
    if jerk_steps < 1:
        raise ConfigError(f"jerk_steps must be ≥ 1, got {jerk_steps}")
    return np.convolve(trapezoid_commands(distance_mm, velocity_mm_s, accel_mm_s2, step_s),
                       np.full(jerk_steps, 1.0 / jerk_steps))


def profile_move(config: RigConfig, distance_mm: float, accel_mm_s2: float, taps: np.ndarray,
                 plant: BatchPlant | None = None, jerk_steps: int = 1) -> np.ndarray:
    """The shaped trapezoid (S-curve for ``jerk_steps > 1``), ending exactly at the target.

    With negative taps (UM shapers) the shaped command may overshoot the cruise speed; the
    cruise speed is then lowered until the velocity limit holds.

    :param config: the model (velocity limit, control step).
    :param distance_mm: signed distance, mm.
    :param accel_mm_s2: the profile's acceleration, mm/s².
    :param taps: discrete shaper taps at the control step (``[1.0]``: unshaped).
    :param plant: the one-rig model to trim on (default :func:`model_plant`).
    """
    v_max, dt = config.limits.velocity_mm_s, config.timing.control_step_s
    taps = np.asarray(taps, dtype=np.float64)
    # The largest partial sum of the taps bounds the overshoot of a monotone ramp.
    overshoot = max(1.0, float(np.cumsum(taps).max()))
    cruise = v_max / overshoot

    def build(d: float) -> np.ndarray:
        return shape_commands(scurve_commands(d, cruise, accel_mm_s2, dt, jerk_steps), taps)

    plant = plant if plant is not None else model_plant(config)
    return trim_to_distance(build, distance_mm, plant)


@dataclass(frozen=True)
class ModelCheck:
    """How a command sequence does on the model plant."""

    settling_time_s: float
    """§7 settling time on the model (inf: not settled within the horizon)."""
    saturation: float
    """Peak ``|v_cmd − v|`` at a step start ÷ a_max·τ (≥ 1: the drive saturated)."""


def check_on_model(config: RigConfig, commands_mm_s: np.ndarray, distance_mm: float,
                   plant: BatchPlant) -> ModelCheck:
    """Settling time and saturation of a move on the model, over the task's horizon."""
    horizon = config.task.horizon_steps
    tail = max(horizon - len(commands_mm_s), 0)
    states = simulate_commands(plant, commands_mm_s, tail_steps=tail)[0]
    dt = config.timing.control_step_s
    time_s = np.arange(len(states)) * dt
    deflection = mode_deflection(states, plant.n_modes)
    metrics = move_metrics(time_s, states[:, 0], deflection, 0.0, distance_mm, config.task)
    cmd = np.concatenate([commands_mm_s, np.zeros(tail)])
    gap = np.abs(cmd - states[:-1, 1]).max() if len(cmd) else 0.0
    limit = config.axis.accel_limit_mm_s2 * config.axis.tau_v_s
    return ModelCheck(metrics.settling_time_s, float(gap / limit))


def probe_distances(config: RigConfig, n: int = PROBE_MOVES) -> tuple[float, ...]:
    """Distances the choice is tried on: geometric from the task's shortest to its longest.

    A shaper that leaves some vibration at its design point (EI: 5 %) settles or not
    depending on how the profile's acceleration changes line up with the mode, which varies
    with the distance; several distances catch most of the unlucky ones.
    """
    lim, task = config.limits, config.task
    longest = min(task.max_move_mm, lim.soft_max_mm - lim.soft_min_mm - 2.0)
    shortest = min(task.min_move_mm, longest)
    return tuple(float(d) for d in np.geomspace(shortest, longest, n))


def choose_accel(config: RigConfig, taps: np.ndarray, plant: BatchPlant | None = None,
                 fractions: tuple[float, ...] = ACCEL_FRACTIONS, jerk_steps: int = 1
                 ) -> float:
    """The profile acceleration of the fastest settled, non-saturating moves on the model.

    :param config: the model.
    :param taps: the shaper's taps at the control step.
    :param fractions: accelerations to try, as fractions of the drive's limit.
    :returns: the acceleration, mm/s²; when no candidate settles without saturating, the
        smallest one (the gentlest move the search knows).
    """
    plant = plant if plant is not None else model_plant(config)
    a_max = config.axis.accel_limit_mm_s2
    best: tuple[float, float] | None = None
    for fraction in sorted(fractions, reverse=True):
        accel = fraction * a_max
        total = 0.0
        for d in probe_distances(config):
            cmd = profile_move(config, d, accel, taps, plant, jerk_steps)
            check = check_on_model(config, cmd, d, plant)
            if check.saturation >= SATURATION_MARGIN or not math.isfinite(check.settling_time_s):
                total = math.inf
                break
            total += check.settling_time_s
        if math.isfinite(total) and (best is None or total < best[1]):
            best = (accel, total)
        elif best is not None and math.isfinite(total):
            break  # slower again after a feasible one: lower accelerations are slower still
    return best[0] if best is not None else min(fractions) * a_max
