"""The decision problem of docs/design.md §4, shared by the env, the policies and the judges.

Observation vector (float32), all scaled to about unit range and clipped to ±:data:`OBS_CLIP`:

=====  ==========================================  ==========================
index  quantity                                    scale
=====  ==========================================  ==========================
0      position − goal, mm                         ÷ :data:`POSITION_SCALE_MM`
1      measured velocity, mm/s                     ÷ velocity limit
2…6    last 5 deflection samples, oldest first     ÷ :data:`DEFLECTION_SCALE_MM`
7      position − goal, mm (fine)                  ÷ the move's position tolerance
8      last applied velocity command, mm/s         ÷ velocity limit
=====  ==========================================  ==========================

(indices for the default ``task.deflection_history`` = 5; in general the deflections are
``2 … 2+H−1`` and the two last channels ``2+H`` and ``3+H``, see :data:`FINE_ERROR_INDEX`
and :data:`LAST_COMMAND_INDEX`, counted from the end.)

Why the two last channels: index 0 spans the whole stroke, so the last millimetre of a move
is a change of 0.01 — too small a signal to brake into the tolerance briskly; index 7 is 1.0
at the edge of the goal's position tolerance (clipped to ±:data:`OBS_CLIP`, i.e. it resolves
the last ten tolerances). The drive's velocity loop lags the command and the attachment rings
from the command's steps, so the last applied command (after the safety envelope) is state
the policy otherwise has to remember.

The goal holds when ``|position − goal| ≤ position_tolerance(distance)`` **and**
``max |deflection|`` over the last samples ≤ ``vibration_tol_mm``. Reward is 0 when it holds,
−1 otherwise.
"""

from __future__ import annotations

import numpy as np

from feedvib.config import TaskParams

POSITION_SCALE_MM = 100.0
"""Position error that maps to 1.0 in the observation, mm."""
DEFLECTION_SCALE_MM = 1.0
"""Deflection that maps to 1.0 in the observation, mm."""
OBS_CLIP = 10.0
"""Observations are clipped to ±this (the observation space's bounds)."""
FINE_ERROR_INDEX = -2
"""Index of the fine position error (÷ the move's tolerance), counted from the end."""
LAST_COMMAND_INDEX = -1
"""Index of the last applied command (÷ velocity limit), counted from the end."""
LATEST_DEFLECTION_INDEX = -3
"""Index of the latest deflection sample, counted from the end (also of a frame-stacked
observation's last frame)."""


def observation_size(task: TaskParams) -> int:
    """Length of the observation vector."""
    return 4 + task.deflection_history


def position_tolerance_mm(task: TaskParams, distance_mm: np.ndarray | float) -> np.ndarray:
    """Position tolerance of a move: a fraction of its distance, at least the minimum."""
    return np.maximum(task.position_tol_frac * np.abs(distance_mm), task.position_tol_min_mm)


def goal_holds(task: TaskParams, position_error_mm: np.ndarray, deflection_window_mm: np.ndarray,
               distance_mm: np.ndarray | float) -> np.ndarray:
    """Whether the goal of §4 holds.

    :param position_error_mm: (…,) position − goal.
    :param deflection_window_mm: (…, H) the last deflection samples.
    :param distance_mm: (…,) the move distance (sets the position tolerance).
    """
    in_position = np.abs(position_error_mm) <= position_tolerance_mm(task, distance_mm)
    calm = np.abs(deflection_window_mm).max(axis=-1) <= task.vibration_tol_mm
    return in_position & calm


def make_observation(position_error_mm: np.ndarray, velocity_mm_s: np.ndarray,
                     deflection_window_mm: np.ndarray, velocity_limit_mm_s: float,
                     tolerance_mm: np.ndarray | float, last_command_mm_s: np.ndarray | float
                     ) -> np.ndarray:
    """Build (…, 4+H) float32 observations from physical quantities.

    :param position_error_mm: (…,) position − goal.
    :param velocity_mm_s: (…,) measured velocity.
    :param deflection_window_mm: (…, H) the last deflection samples, oldest first.
    :param velocity_limit_mm_s: the velocity scale.
    :param tolerance_mm: (…,) the move's position tolerance (:func:`position_tolerance_mm`).
    :param last_command_mm_s: (…,) the command applied during the last step (0 at a start).
    """
    window = np.asarray(deflection_window_mm)
    h = window.shape[-1]
    error = np.asarray(position_error_mm)
    obs = np.empty(window.shape[:-1] + (4 + h,), dtype=np.float32)
    obs[..., 0] = error * (1.0 / POSITION_SCALE_MM)
    obs[..., 1] = np.asarray(velocity_mm_s) * (1.0 / velocity_limit_mm_s)
    obs[..., 2:2 + h] = window * (1.0 / DEFLECTION_SCALE_MM)
    obs[..., 2 + h] = error / np.asarray(tolerance_mm)
    obs[..., 3 + h] = np.asarray(last_command_mm_s) * (1.0 / velocity_limit_mm_s)
    # ufuncs rather than np.clip: cheaper per call for the small arrays of one env.
    np.minimum(obs, OBS_CLIP, out=obs)
    np.maximum(obs, -OBS_CLIP, out=obs)
    return obs


def make_observation_one(position_error_mm: float, velocity_mm_s: float,
                         deflection_window_mm: list[float], velocity_limit_mm_s: float,
                         tolerance_mm: float, last_command_mm_s: float) -> np.ndarray:
    """:func:`make_observation` for one rig from plain floats (same values)."""
    values = [position_error_mm * (1.0 / POSITION_SCALE_MM),
              velocity_mm_s * (1.0 / velocity_limit_mm_s)]
    values += map((1.0 / DEFLECTION_SCALE_MM).__mul__, deflection_window_mm)
    values.append(position_error_mm / tolerance_mm)
    values.append(last_command_mm_s * (1.0 / velocity_limit_mm_s))
    # Clipping is rare: test first, it is cheaper than clipping every value.
    if max(values) > OBS_CLIP or min(values) < -OBS_CLIP:
        values = [min(max(v, -OBS_CLIP), OBS_CLIP) for v in values]
    return np.array(values, dtype=np.float32)


def deflection_window_from_observation(obs: np.ndarray, task: TaskParams) -> np.ndarray:
    """The (…, H) deflection samples (mm) of observations (…, 4+H)."""
    return np.asarray(obs)[..., 2:2 + task.deflection_history] * DEFLECTION_SCALE_MM


def position_error_from_observation(obs: np.ndarray) -> np.ndarray:
    """Position − goal in mm, read back from observations (…, 4+H)."""
    return np.asarray(obs)[..., 0].astype(np.float64) * POSITION_SCALE_MM
