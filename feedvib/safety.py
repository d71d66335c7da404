"""The safety envelope every velocity command passes through, in simulation and on hardware.

A command is refused when it is not finite, clamped to the velocity limit, and clamped again
to the speed from which the axis can still stop before the soft position limit it is heading
for (so even a hostile policy can not drive the carriage into the end stop).
"""

from __future__ import annotations

import numpy as np

from feedvib.config import LimitParams


def stopping_speed_mm_s(distance_mm: np.ndarray, accel_limit_mm_s2: float, tau_v_s: float,
                        reaction_s: float) -> np.ndarray:
    """Largest speed from which the axis stops within ``distance_mm``.

    Stopping takes the reaction time (one control step of travel at full speed), the lag of
    the velocity loop (≈ speed × τ) and the braking distance v²/(2a). Solving
    ``v²/(2a) + v (τ + reaction) = d`` for v gives the limit.
    """
    d = np.maximum(np.asarray(distance_mm, dtype=np.float64), 0.0)
    lag = tau_v_s + reaction_s
    a = accel_limit_mm_s2
    return a * (np.sqrt(lag * lag + 2.0 * d / a) - lag)


def clamp_velocity(velocity_cmd_mm_s: np.ndarray | float, position_mm: np.ndarray | float,
                   limits: LimitParams, accel_limit_mm_s2: float, tau_v_s: float,
                   reaction_s: float) -> np.ndarray:
    """Clamp commands to the envelope; NaN or ±inf becomes 0 (stop).

    :param velocity_cmd_mm_s: requested velocity (any shape).
    :param position_mm: current position, same shape or broadcastable.
    :param limits: the configured limits.
    :param accel_limit_mm_s2: the drive's deceleration capability.
    :param tau_v_s: velocity-loop time constant.
    :param reaction_s: time until the next command can stop the axis (the control step).
    :returns: float64 array of safe commands.
    """
    cmd = np.asarray(velocity_cmd_mm_s, dtype=np.float64)
    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    cmd = np.clip(cmd, -limits.velocity_mm_s, limits.velocity_mm_s)
    pos = np.asarray(position_mm, dtype=np.float64)
    up = stopping_speed_mm_s(limits.soft_max_mm - pos, accel_limit_mm_s2, tau_v_s, reaction_s)
    down = stopping_speed_mm_s(pos - limits.soft_min_mm, accel_limit_mm_s2, tau_v_s, reaction_s)
    return np.clip(cmd, -down, up)
