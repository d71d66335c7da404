"""The safety envelope as rows of the optimal move's linear program.

With the move's start known, the planner keeps every command below the envelope's stopping
speed (:func:`feedvib.safety.stopping_speed_mm_s`), so that the envelope never clamps the
planned move. Used by :class:`feedvib.control.optimal.OptimalPlanner`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feedvib.safety import stopping_speed_mm_s

ENVELOPE_GRID_MM = (0.0, 0.1, 0.3, 0.6, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 15.0, 20.0,
                    30.0, 45.0, 70.0, 120.0, 250.0, 1000.0)
"""Remaining distances (mm) at which the envelope's stopping speed is interpolated."""


@dataclass(frozen=True)
class EnvelopeLimits:
    """The envelope of one axis, as the planner sees it."""

    velocity_mm_s: float
    """Velocity limit, mm/s."""
    accel_mm_s2: float
    """The drive's acceleration limit, mm/s²."""
    lag_s: float
    """The lag the envelope counts (:attr:`feedvib.config.AxisParams.stopping_lag_s`), s."""
    step_s: float
    """Control step (the envelope's reaction time), s."""

    def may_bind(self, distance_mm: float, room_mm: float) -> bool:
        """False when the target is so far from the soft limit that the envelope allows the
        full velocity all the way (the remaining distance never drops below that speed's)."""
        margin = room_mm - distance_mm - self.velocity_mm_s * self.lag_s
        return bool(stopping_speed_mm_s(margin, 0.0, self.accel_mm_s2, self.lag_s, self.step_s)
                    < self.velocity_mm_s)

    def rows(self, start_p: np.ndarray, start_c: np.ndarray, room_mm: float
             ) -> tuple[list[np.ndarray], list[float]]:
        """Rows ``A x ≤ b`` keeping every command below the envelope's stopping speed.

        The stopping speed is concave in the remaining distance ``D = room − x − τ·v``
        (affine in the commands while v ≥ 0), so its piecewise-linear interpolant through
        :data:`ENVELOPE_GRID_MM` lies below it and is the minimum of its chords:
        ``u ≤ chordᵢ(D)`` for every chord is linear and never asks for more than the
        envelope allows.

        :param start_p: (N, n, N) the state at every step's start as ``start_p x + start_c``
            over the scaled commands ``x = u / v_max``.
        :param start_c: (N, n).
        :param room_mm: distance from the start to the soft limit ahead.
        """
        grid = np.asarray(ENVELOPE_GRID_MM)
        speed = stopping_speed_mm_s(grid, 0.0, self.accel_mm_s2, self.lag_s, self.step_s)
        slopes = np.diff(speed) / np.diff(grid)
        vmax = self.velocity_mm_s
        # Chords starting at or above the velocity limit never bind (u ≤ v_max does).
        useful = speed[:-1] < vmax
        speed, slopes, grid = speed[:-1][useful], slopes[useful], grid[:-1][useful]
        rows_a: list[np.ndarray] = []
        rows_b: list[float] = []
        for k in range(start_p.shape[0]):
            # u_k ≤ g_i + s_i (room − x_k − τ v_k − D_i)
            travel_p = start_p[k, 0] + self.lag_s * start_p[k, 1]
            travel_c = start_c[k, 0] + self.lag_s * start_c[k, 1]
            for g, slope, d_i in zip(speed, slopes, grid, strict=True):
                row = slope * travel_p
                row[k] += vmax
                rows_a.append(row)
                rows_b.append(g + slope * (room_mm - d_i) - slope * travel_c)
        return rows_a, rows_b
