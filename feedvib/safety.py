"""The safety envelope every velocity command passes through, in simulation and on hardware.

A command is refused when it is not finite, clamped to the velocity limit, and clamped again
to the speed from which the axis can still stop before the soft position limit it is heading
for, so that even a hostile policy can not drive the carriage into the end stop.
"""

from __future__ import annotations

import math

import numpy as np

from feedvib.config import LimitParams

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
"""Fraction of the drive's acceleration limit the envelope plans to brake with (the rest
covers friction and the lag catching up)."""


def stopping_speed_mm_s(distance_mm: np.ndarray, velocity_now_mm_s: np.ndarray,
                        accel_limit_mm_s2: float, tau_v_s: float, reaction_s: float
                        ) -> np.ndarray:
    """Largest command from which the axis still stops within ``distance_mm``.

    Commanding ``v`` for one control step (``reaction_s``) and then 0, a first-order velocity
    loop travels ``v·T + v₀·τ`` (``v₀`` the velocity now, toward the limit) before braking
    distance ``v²/(2a)`` is added by the acceleration limit. Solving
    ``v²/(2a) + v·T = d − v₀·τ`` for v gives the limit.
    """
    a = BRAKING_MARGIN * accel_limit_mm_s2
    d = np.asarray(distance_mm, dtype=np.float64) - np.maximum(velocity_now_mm_s, 0.0) * tau_v_s
    d = np.maximum(d, 0.0)
    t = reaction_s
    return a * (np.sqrt(t * t + 2.0 * d / a) - t)


def clamp_velocity(velocity_cmd_mm_s: np.ndarray | float, position_mm: np.ndarray | float,
                   limits: LimitParams, accel_limit_mm_s2: float, tau_v_s: float,
                   reaction_s: float, velocity_mm_s: np.ndarray | float = 0.0) -> np.ndarray:
    """Clamp commands to the envelope; NaN or ±inf becomes 0 (stop).

    :param velocity_cmd_mm_s: requested velocity (any shape).
    :param position_mm: current position, same shape or broadcastable.
    :param limits: the configured limits.
    :param accel_limit_mm_s2: the drive's deceleration capability.
    :param tau_v_s: velocity-loop time constant.
    :param reaction_s: time until the next command can stop the axis (the control step).
    :param velocity_mm_s: current velocity (its lag adds travel before braking).
    :returns: float64 array of safe commands.
    """
    cmd = np.asarray(velocity_cmd_mm_s, dtype=np.float64)
    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    pos = np.asarray(position_mm, dtype=np.float64)
    vel = np.asarray(velocity_mm_s, dtype=np.float64)
    up = stopping_speed_mm_s(limits.soft_max_mm - pos, vel, accel_limit_mm_s2, tau_v_s,
                             reaction_s)
    down = stopping_speed_mm_s(pos - limits.soft_min_mm, -vel, accel_limit_mm_s2, tau_v_s,
                               reaction_s)
    # minimum/maximum rather than np.clip: this runs every control step, and np.clip's
    # wrapper costs more than the arithmetic for small batches.
    up = np.minimum(up, limits.velocity_mm_s)
    down = np.minimum(down, limits.velocity_mm_s)
    return np.maximum(np.minimum(cmd, up), -down)


def clamp_velocity_one(velocity_cmd_mm_s: float, position_mm: float, limits: LimitParams,
                       accel_limit_mm_s2: float, tau_v_s: float, reaction_s: float,
                       velocity_mm_s: float = 0.0) -> float:
    """:func:`clamp_velocity` for one axis in plain floats (same result, no numpy overhead)."""
    cmd = float(velocity_cmd_mm_s)
    if not math.isfinite(cmd):
        return 0.0
    # stopping_speed_mm_s inlined for both directions: this runs every step of a single env.
    a = BRAKING_MARGIN * accel_limit_mm_s2
    t = reaction_s
    v_max = limits.velocity_mm_s
    d_up = limits.soft_max_mm - position_mm - max(velocity_mm_s, 0.0) * tau_v_s
    d_down = position_mm - limits.soft_min_mm - max(-velocity_mm_s, 0.0) * tau_v_s
    up = min(a * (math.sqrt(t * t + 2.0 * max(d_up, 0.0) / a) - t), v_max)
    down = min(a * (math.sqrt(t * t + 2.0 * max(d_down, 0.0) / a) - t), v_max)
    return max(min(cmd, up), -down)
