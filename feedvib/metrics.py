"""Judging a move (docs/design.md §7) from plain trajectory arrays.

A trajectory is sampled at the control step; index 0 is the move start::

    time_s (T+1,)  position_mm (T+1,)  deflection_mm (T+1,)  command_mm_s (T,)
    start_mm, target_mm, task: TaskParams

The goal of §4 holds at sample i when ``|position_i − target| ≤ tol(distance)`` and the last
``task.deflection_history`` deflection samples (fewer at the very start) are all within
``task.vibration_tol_mm``.

* settling time: ``time_s[i*] − time_s[0]`` for the first i* from which the goal holds at
  every later sample up to the end; ``inf`` when it does not hold at the end.
* residual vibration: peak |deflection| once the commanded motion has come to rest — from
  the first sample, at or after the end of the last command above
  :data:`REST_COMMAND_FRACTION` of the move's peak command, at which the carriage has come to
  rest too (it moved at most that fraction of the peak command over the step that ends
  there), to the end — and its RMS over the same samples (NaN without the commands). What
  rings there is what the controller left; earlier samples still hold its braking, and so
  does the sample that ends the last moving command while the drive's velocity loop still
  catches up (on a 19.6 Hz axis 0.15 mm there, ≤ 0.025 mm from the next sample on). Over ADS
  a command takes effect after the state it answers (``command_lag_steps``): the samples
  start once the last moving command has ended.
* arrival vibration: peak |deflection| from the first sample inside the position tolerance
  to the end (NaN if the position never gets there). A fast stop brakes hardest right
  there, so this counts the braking transient too (the time-optimal move scores ~1 mm on
  the reference rig); it is kept for comparison with earlier reports.
* peak deflection: peak |deflection| over the whole trajectory.
* final error: ``position[-1] − target``.
* success: the move settled (finite settling time).

Pass the TRUE deflection to judge the physics, or the measured one to judge what a sensor
would have shown; the functions do not care.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from feedvib.config import TaskParams
from feedvib.errors import InputError
from feedvib.task import goal_holds, position_tolerance_mm

REST_COMMAND_FRACTION = 0.005
"""A command at most this fraction of the move's peak |command| counts as rest (2 mm/s of a
400 mm/s move). The time-optimal move's last step is a small reverse command (1–3 % of the
peak) that brings it to rest exactly: that still counts as motion."""


@dataclass(frozen=True)
class MoveMetrics:
    """The §7 numbers of one move."""

    distance_mm: float
    """Signed move distance, target − start, mm."""
    settling_time_s: float
    """Time from the move start until the goal holds for good, s (inf if never)."""
    residual_vibration_mm: float
    """Peak |deflection| once the commanded motion has come to rest (the commands and the
    carriage), mm (NaN without the commands)."""
    peak_deflection_mm: float
    """Peak |deflection| over the whole trajectory, mm."""
    final_error_mm: float
    """Final position − target, mm."""
    success: bool
    """The move settled before the trajectory ended."""
    residual_rms_mm: float = math.nan
    """RMS deflection over the same samples as :attr:`residual_vibration_mm`, mm."""
    arrival_vibration_mm: float = math.nan
    """Peak |deflection| after the position first entered its tolerance, mm (NaN if never;
    includes the braking transient)."""

    def to_dict(self) -> dict[str, float | bool]:
        return asdict(self)


def goal_trace(position_mm: np.ndarray, deflection_mm: np.ndarray, start_mm: float,
               target_mm: float, task: TaskParams) -> np.ndarray:
    """Whether the goal holds at every sample, (T+1,) bool."""
    position_mm = np.asarray(position_mm, dtype=np.float64)
    deflection_mm = np.asarray(deflection_mm, dtype=np.float64)
    h = task.deflection_history
    # Pad the front with the first sample so that early windows see what exists so far.
    padded = np.concatenate([np.full(h - 1, deflection_mm[0]), deflection_mm])
    windows = np.lib.stride_tricks.sliding_window_view(padded, h)
    return goal_holds(task, position_mm - target_mm, windows, target_mm - start_mm)


def settling_index(goal: np.ndarray) -> int | None:
    """First index from which ``goal`` is True to the end; None if the last one is False."""
    goal = np.asarray(goal, dtype=bool)
    if goal.size == 0 or not goal[-1]:
        return None
    failing = np.flatnonzero(~goal)
    return 0 if failing.size == 0 else int(failing[-1]) + 1


def rest_index(command_mm_s: np.ndarray, command_lag_steps: float = 0.0) -> int:
    """Index of the first sample at or after the end of the last command that is not rest
    (0 if none is).

    :param command_mm_s: (T,) commands; command j acts between samples j + lag and j+1 + lag.
    :param command_lag_steps: how long after its sample a command takes effect, in steps
        (over ADS with the PLC's command cycle, half a step).
    """
    command = np.abs(np.asarray(command_mm_s, dtype=np.float64))
    if command.size == 0:
        return 0
    moving = np.flatnonzero(command > REST_COMMAND_FRACTION * command.max())
    if moving.size == 0:
        return 0
    return int(moving[-1]) + 1 + math.ceil(command_lag_steps - 1e-9)


def motion_rest_index(time_s: np.ndarray, position_mm: np.ndarray, command_mm_s: np.ndarray,
                      command_lag_steps: float = 0.0) -> int:
    """Index of the first sample at which the commanded motion has come to rest: at or after
    :func:`rest_index`, and the carriage moved at most :data:`REST_COMMAND_FRACTION` of the
    peak |command| over the step that ends there. The last sample if it never does.

    :param time_s: (T+1,) sample times, s.
    :param position_mm: (T+1,) carriage position, mm.
    :param command_mm_s: (≤ T,) the commands applied.
    :param command_lag_steps: as for :func:`rest_index`.
    """
    last = len(position_mm) - 1
    first = min(rest_index(command_mm_s, command_lag_steps), last)
    command = np.abs(np.asarray(command_mm_s, dtype=np.float64))
    if first == 0 or command.size == 0:
        return first
    rest_speed = REST_COMMAND_FRACTION * float(command.max())
    speed = np.abs(np.diff(position_mm[first - 1:])) / np.diff(time_s[first - 1:])
    calm = np.flatnonzero(speed <= rest_speed)
    return first + int(calm[0]) if calm.size else last


def move_metrics(time_s: np.ndarray, position_mm: np.ndarray, deflection_mm: np.ndarray,
                 start_mm: float, target_mm: float, task: TaskParams,
                 command_mm_s: np.ndarray | None = None,
                 command_lag_steps: float = 0.0) -> MoveMetrics:
    """The §7 metrics of one trajectory.

    :param time_s: (T+1,) sample times, s (index 0 = move start).
    :param position_mm: (T+1,) carriage position, mm.
    :param deflection_mm: (T+1,) deflection, mm.
    :param start_mm: start position, mm.
    :param target_mm: target position, mm.
    :param task: tolerances and deflection history length.
    :param command_mm_s: (≤ T,) the commands applied (for the residual vibration; None: NaN).
    :param command_lag_steps: how long after its sample each command took effect, steps.
    :raises InputError: arrays of different or zero length, or non-finite samples.
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    position_mm = np.asarray(position_mm, dtype=np.float64)
    deflection_mm = np.asarray(deflection_mm, dtype=np.float64)
    if not (time_s.ndim == position_mm.ndim == deflection_mm.ndim == 1
            and len(time_s) == len(position_mm) == len(deflection_mm) > 0):
        raise InputError("time, position and deflection must be 1-D arrays of one length (≥ 1)")
    if not (np.isfinite(position_mm).all() and np.isfinite(deflection_mm).all()):
        raise InputError("trajectory has non-finite position or deflection samples")
    distance = float(target_mm - start_mm)
    goal = goal_trace(position_mm, deflection_mm, start_mm, target_mm, task)
    index = settling_index(goal)
    settling = math.inf if index is None else float(time_s[index] - time_s[0])
    in_position = np.abs(position_mm - target_mm) <= position_tolerance_mm(task, distance)
    arrived = np.flatnonzero(in_position)
    arrival = (float(np.max(np.abs(deflection_mm[arrived[0]:]))) if arrived.size
               else math.nan)
    residual = rms = math.nan
    if command_mm_s is not None:
        first = motion_rest_index(time_s, position_mm, command_mm_s, command_lag_steps)
        after_rest = deflection_mm[first:]
        residual = float(np.max(np.abs(after_rest)))
        rms = float(np.sqrt(np.mean(after_rest ** 2)))
    return MoveMetrics(
        distance_mm=distance,
        settling_time_s=settling,
        residual_vibration_mm=residual,
        peak_deflection_mm=float(np.max(np.abs(deflection_mm))),
        final_error_mm=float(position_mm[-1] - target_mm),
        success=index is not None,
        residual_rms_mm=rms,
        arrival_vibration_mm=arrival,
    )


def trajectory_metrics(trajectory: object) -> MoveMetrics:
    """:func:`move_metrics` of anything with the trajectory fields (e.g. the env's rollout)."""
    t = trajectory
    return move_metrics(t.time_s, t.position_mm, t.deflection_mm,  # type: ignore[attr-defined]
                        t.start_mm, t.target_mm, t.task,  # type: ignore[attr-defined]
                        t.command_mm_s)  # type: ignore[attr-defined]


def summarize(metrics: Sequence[MoveMetrics]) -> dict[str, float]:
    """Aggregate the metrics of many moves.

    Settling statistics are over the successful moves only (an unsettled move has no
    settling time); ``settling_median_all_s`` counts unsettled moves as ``inf``.

    :returns: ``n_moves``, ``success_rate``, ``settling_median_s``, ``settling_p90_s``,
        ``settling_mean_s``, ``settling_median_all_s``, ``residual_mean_mm``,
        ``residual_max_mm``, ``residual_rms_mean_mm``, ``arrival_vibration_mean_mm``,
        ``peak_deflection_mean_mm``, ``peak_deflection_max_mm``,
        ``final_error_abs_mean_mm``, ``final_error_abs_max_mm``.
    """
    if not metrics:
        raise InputError("no moves to summarise")
    settling = np.array([m.settling_time_s for m in metrics])
    ok = np.isfinite(settling)
    residual = np.array([m.residual_vibration_mm for m in metrics])
    rms = np.array([m.residual_rms_mm for m in metrics])
    arrival = np.array([m.arrival_vibration_mm for m in metrics])
    peak = np.array([m.peak_deflection_mm for m in metrics])
    error = np.abs(np.array([m.final_error_mm for m in metrics]))

    def stat(fn, values: np.ndarray) -> float:
        values = values[np.isfinite(values)]
        return float(fn(values)) if values.size else math.nan

    return {
        "n_moves": len(metrics),
        "success_rate": float(ok.mean()),
        "settling_median_s": stat(np.median, settling),
        "settling_p90_s": stat(lambda v: np.percentile(v, 90), settling),
        "settling_mean_s": stat(np.mean, settling),
        "settling_median_all_s": float(np.median(settling)),
        "residual_mean_mm": stat(np.mean, residual),
        "residual_max_mm": stat(np.max, residual),
        "residual_rms_mean_mm": stat(np.mean, rms),
        "arrival_vibration_mean_mm": stat(np.mean, arrival),
        "peak_deflection_mean_mm": float(peak.mean()),
        "peak_deflection_max_mm": float(peak.max()),
        "final_error_abs_mean_mm": float(error.mean()),
        "final_error_abs_max_mm": float(error.max()),
    }
