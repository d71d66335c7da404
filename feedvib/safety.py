"""The safety envelope every velocity command passes through, in simulation and on hardware.

A command is refused when it is not finite, clamped to the velocity limit, and clamped again
to the speed from which the axis can still stop before the soft position limit it is heading
for, so that even a hostile policy can not drive the carriage into the end stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from feedvib.config import AxisParams, LimitParams

if TYPE_CHECKING:
    from feedvib.plant.params import PlantBatchParams

LIMIT_MARGIN_MM = 1.0
"""Plans assume the target lies this far inside a soft limit (the observation does not say
where the move is; see :class:`~feedvib.control.policies.OptimalPolicy`), unless they are
told the room ahead (:func:`room_ahead_mm`)."""


def room_to_limit_mm(limits: LimitParams, start_mm: float, distance_mm: float) -> float:
    """Distance from ``start_mm`` to the soft limit a move of ``distance_mm`` heads for, mm."""
    return float(limits.soft_max_mm - start_mm if distance_mm >= 0
                 else start_mm - limits.soft_min_mm)


def room_ahead_mm(limits: LimitParams, start_mm: float, distance_mm: float) -> float:
    """The room a plan may assume from a move's start to the soft limit ahead, mm.

    The room there less :data:`LIMIT_MARGIN_MM` (positioning leaves the start a fraction of
    the tolerance off the planned one), but never less than the ``|d| + LIMIT_MARGIN_MM`` a
    plan assumes when it does not know where the move is. Why: the safety envelope (stop
    before the limit, with the loop's lag) slows every arrival planned for a target next to a
    limit; on a family axis braking at 5,620 mm/s² the moves planned so took 4–5 steps longer
    than with the start known.

    :param limits: the axis's limits (``soft_min_mm``, ``soft_max_mm``).
    :param start_mm: the move's planned start.
    :param distance_mm: its signed distance.
    """
    return max(abs(float(distance_mm)) + LIMIT_MARGIN_MM,
               room_to_limit_mm(limits, start_mm, distance_mm) - LIMIT_MARGIN_MM)


def rooms_ahead_mm(limits: LimitParams, start_mm: np.ndarray, target_mm: np.ndarray
                   ) -> np.ndarray:
    """:func:`room_ahead_mm` of every move of a batch, (B,) mm."""
    return np.array([room_ahead_mm(limits, float(s), float(t) - float(s))
                     for s, t in zip(np.ravel(start_mm), np.ravel(target_mm), strict=True)])


BRAKING_MARGIN = 0.8
"""Fraction of the drive's acceleration limit the envelope plans the last braking with (the
rest covers friction and the drive's own ramp)."""


@dataclass(frozen=True)
class Braking:
    """The drive as the envelope sees it: how hard it can brake and how late it reacts."""

    accel_limit_mm_s2: float
    """The drive's acceleration limit, mm/s²."""
    tau_v_s: float
    """Time constant of the velocity loop, s."""
    tau_accel_s: float
    """Lag of a second-order loop's acceleration, s (0: first order)."""
    reaction_s: float
    """Time until the next command can stop the axis (the control step; the PLC's cycle)."""

    @classmethod
    def of_axis(cls, axis: AxisParams, reaction_s: float) -> Braking:
        """The braking of a rig file's axis, reacting after ``reaction_s``."""
        return cls(axis.accel_limit_mm_s2, axis.tau_v_s, axis.tau_accel_s, reaction_s)

    @classmethod
    def of_params(cls, params: PlantBatchParams, reaction_s: float) -> Braking:
        """The braking of a plant batch's first rig (a model or the simulated axis)."""
        return cls(float(params.accel_limit_mm_s2[0]), float(params.tau_v_s[0]),
                   float(params.tau_accel_s[0]), reaction_s)

    @property
    def lag_s(self) -> float:
        """Lag counted on the velocity toward the limit: ``τ + τ_a``."""
        return self.tau_v_s + self.tau_accel_s

    @property
    def worst_acceleration_mm_s2(self) -> float:
        """The acceleration toward a limit the envelope assumes where it is not measured: the
        limit on a second-order loop, 0 on a first-order one (which has no such state)."""
        return self.accel_limit_mm_s2 if self.tau_accel_s > 0 else 0.0


def stopping_speed_mm_s(distance_mm: np.ndarray | float, velocity_now_mm_s: np.ndarray | float,
                        acceleration_now_mm_s2: np.ndarray | float, braking: Braking
                        ) -> np.ndarray:
    """Largest command from which the axis still stops within ``distance_mm``.

    Command ``u`` for one reaction time ``T``, then 0. With ``v₀`` the velocity toward the
    limit now and ``a₀`` the drive's acceleration toward it (second-order loops), the drive
    is headed for ``v = v₀⁺ + τ_a·a₀⁺``, and it travels at most

    - ``u·T + (τ + τ_a)·v`` — exact for a linear lag (``u·T + τ·v₀ + τ·τ_a·a₀``);
    - ``+ (v − u − a·τ)⁺²/(2a)`` when it must catch up from ``v`` down to ``u`` faster than
      its acceleration limit ``a`` allows (the lag would brake harder than ``a``);
    - ``+ u²/(2·0.8·a)`` braking from ``u`` (the same saturation, at the margin).

    The limit is the largest ``u ≥ 0`` whose travel fits ``distance_mm`` (0 if none does:
    stop). Without the catch-up term a first-order loop of τ = 4 ms overshot a soft limit by
    0.12 mm, and without ``a₀`` a second-order loop of damping 0.71 by 0.45 mm at the PLC's
    1 ms reaction (random command sequences, ``tests/test_safety.py``).
    """
    a = braking.accel_limit_mm_s2
    a_margin = BRAKING_MARGIN * a
    t = braking.reaction_s
    # A state that is not a number compares false everywhere below: 0, stop (quietly).
    with np.errstate(invalid="ignore"):
        headed = np.maximum(velocity_now_mm_s, 0.0) + \
            braking.tau_accel_s * np.maximum(acceleration_now_mm_s2, 0.0)
        room = np.asarray(distance_mm, dtype=np.float64) - braking.lag_s * headed
        # Without the catch-up: u²/(2a') + u·T = room.
        free = a_margin * (np.sqrt(t * t + 2.0 * np.maximum(room, 0.0) / a_margin) - t)
        fits = np.where(room >= 0.0, free, 0.0)
        # Commands below v − a·τ catch up saturated: the larger root of a quadratic in u
        # (only where that is below the root without it: near a limit, braking hard).
        saturating_below = headed - a * braking.tau_v_s
        catching_up = free < saturating_below
        if not np.any(catching_up):
            return fits
        half_curv = 0.5 / a_margin + 0.5 / a
        slope = t - saturating_below / a
        disc = slope * slope - 4.0 * half_curv * (saturating_below**2 / (2.0 * a) - room)
        caught = np.maximum((-slope + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * half_curv),
                            0.0)
        return np.where(catching_up, np.where(disc >= 0.0, caught, 0.0), fits)


def _stopping_speed_one(distance_mm: float, velocity_now_mm_s: float,
                        acceleration_now_mm_s2: float, braking: Braking) -> float:
    """:func:`stopping_speed_mm_s` in plain floats."""
    a = braking.accel_limit_mm_s2
    a_margin = BRAKING_MARGIN * a
    t = braking.reaction_s
    headed = max(velocity_now_mm_s, 0.0) + braking.tau_accel_s * max(acceleration_now_mm_s2, 0.0)
    room = distance_mm - braking.lag_s * headed
    free = a_margin * (math.sqrt(t * t + 2.0 * max(room, 0.0) / a_margin) - t)
    saturating_below = headed - a * braking.tau_v_s
    if free >= saturating_below:
        return free if room >= 0.0 else 0.0
    half_curv = 0.5 / a_margin + 0.5 / a
    slope = t - saturating_below / a
    disc = slope * slope - 4.0 * half_curv * (saturating_below**2 / (2.0 * a) - room)
    if disc < 0.0:
        return 0.0
    return max((-slope + math.sqrt(disc)) / (2.0 * half_curv), 0.0)


def clamp_velocity(velocity_cmd_mm_s: np.ndarray | float, position_mm: np.ndarray | float,
                   limits: LimitParams, braking: Braking, velocity_mm_s: np.ndarray | float,
                   acceleration_mm_s2: np.ndarray | float | None) -> np.ndarray:
    """Clamp commands to the envelope; NaN or ±inf becomes 0 (stop).

    :param velocity_cmd_mm_s: requested velocity (any shape).
    :param position_mm: current position, same shape or broadcastable.
    :param limits: the configured limits.
    :param braking: the drive's braking (:meth:`Braking.of_axis`).
    :param velocity_mm_s: current velocity (its lag adds travel before braking).
    :param acceleration_mm_s2: the drive's acceleration now (a second-order loop's state; 0 for
        a first-order loop); None where it is not measured: then toward either limit at
        :attr:`Braking.worst_acceleration_mm_s2`.
    :returns: float64 array of safe commands.
    """
    cmd = np.asarray(velocity_cmd_mm_s, dtype=np.float64)
    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    pos = np.asarray(position_mm, dtype=np.float64)
    vel = np.asarray(velocity_mm_s, dtype=np.float64)
    if acceleration_mm_s2 is None:
        acc_up = acc_down = braking.worst_acceleration_mm_s2
    else:
        acc_up = np.asarray(acceleration_mm_s2, dtype=np.float64)
        acc_down = -acc_up
    up = stopping_speed_mm_s(limits.soft_max_mm - pos, vel, acc_up, braking)
    down = stopping_speed_mm_s(pos - limits.soft_min_mm, -vel, acc_down, braking)
    # minimum/maximum rather than np.clip: this runs every control step, and np.clip's
    # wrapper costs more than the arithmetic for small batches.
    up = np.minimum(up, limits.velocity_mm_s)
    down = np.minimum(down, limits.velocity_mm_s)
    return np.maximum(np.minimum(cmd, up), -down)


def clamp_velocity_one(velocity_cmd_mm_s: float, position_mm: float, limits: LimitParams,
                       braking: Braking, velocity_mm_s: float,
                       acceleration_mm_s2: float | None) -> float:
    """:func:`clamp_velocity` for one axis in plain floats (same result, no numpy overhead)."""
    cmd = float(velocity_cmd_mm_s)
    state = (position_mm, velocity_mm_s, 0.0 if acceleration_mm_s2 is None else acceleration_mm_s2)
    if not (math.isfinite(cmd) and all(math.isfinite(x) for x in state)):
        return 0.0  # a state that is not a number stops the axis, as the array clamp does
    v_max = limits.velocity_mm_s
    if acceleration_mm_s2 is None:
        acc_up = acc_down = braking.worst_acceleration_mm_s2
    else:
        acc_up, acc_down = acceleration_mm_s2, -acceleration_mm_s2
    up = min(_stopping_speed_one(limits.soft_max_mm - position_mm, velocity_mm_s, acc_up,
                                 braking), v_max)
    down = min(_stopping_speed_one(position_mm - limits.soft_min_mm, -velocity_mm_s, acc_down,
                                   braking), v_max)
    return max(min(cmd, up), -down)
