"""The safety envelope as rows of the optimal move's linear program.

With the move's start known, the planner keeps every command below the envelope's stopping
speed (:func:`feedvib.safety.stopping_speed_mm_s`), so that the envelope never clamps the
planned move. Used by :class:`feedvib.control.optimal.OptimalPlanner`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feedvib.plant.params import PlantBatchParams
from feedvib.safety import Braking, stopping_speed_mm_s

ENVELOPE_GRID_MM = (0.0, 0.1, 0.3, 0.6, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 11.0, 15.0, 20.0,
                    30.0, 45.0, 70.0, 120.0, 250.0, 1000.0)
"""Remaining distances (mm) at which the envelope's stopping speed is interpolated."""


@dataclass(frozen=True)
class EnvelopeLimits:
    """The envelope of one axis, as the planner sees it."""

    velocity_mm_s: float
    """Velocity limit, mm/s."""
    braking: Braking
    """The drive's braking; its reaction time is the control step."""
    fastest_decel_mm_s2: float
    """The most the drive decelerates in a saturated cycle (its limit plus friction), mm/s²."""

    @classmethod
    def of_model(cls, params: PlantBatchParams, velocity_mm_s: float, step_s: float
                 ) -> EnvelopeLimits:
        """The envelope of a model's one rig, reacting after a control step of ``step_s``."""
        braking = Braking.of_params(params, step_s)
        fastest = braking.accel_limit_mm_s2 + float(params.coulomb_mm_s2[0]) + \
            float(params.viscous_1_s[0]) * velocity_mm_s
        return cls(velocity_mm_s, braking, fastest)

    def may_bind(self, distance_mm: float, room_mm: float) -> bool:
        """False when the target is so far from the soft limit that the envelope allows the
        full velocity all the way (at full speed and acceleration toward the limit, from the
        target, the clamp still passes the velocity limit)."""
        worst = self.braking.worst_acceleration_mm_s2
        return bool(stopping_speed_mm_s(room_mm - distance_mm, self.velocity_mm_s, worst,
                                        self.braking) < self.velocity_mm_s)

    def catch_up_mm(self, pattern: np.ndarray, cycles: int, cycle_s: float) -> np.ndarray:
        """A bound on every step's catch-up travel (:func:`~feedvib.safety.stopping_speed_mm_s`'s
        ``(v − u − a·τ)⁺²/(2a)``) from the regime pattern alone, so that the rows stay linear.

        A step that starts with ``m`` cycles braking saturated reaches the lag band in them:
        ``v − u − a·τ`` is at most the ``m`` cycles' deceleration. Lag and accelerating
        steps start in the band (0). A second-order loop adds ``τ_a·a⁺ ≤ τ_a·a_max``; a step
        saturated in every cycle has no band to reach: up to the velocity limit.

        :param pattern: (N,) signed saturated-cycle counts (negative: braking).
        :param cycles: PLC cycles per control step.
        :param cycle_s: PLC cycle, s.
        :returns: (N,) mm.
        """
        b = self.braking
        braking_cycles = np.where(np.asarray(pattern) < 0, np.abs(pattern), 0)
        gap = braking_cycles * cycle_s * self.fastest_decel_mm_s2
        gap = np.where(braking_cycles >= cycles, self.velocity_mm_s, gap)
        gap = gap + b.tau_accel_s * b.worst_acceleration_mm_s2
        return gap * gap / (2.0 * b.accel_limit_mm_s2)

    def rows(self, start_p: np.ndarray, start_c: np.ndarray, room_mm: float,
             catch_up_mm: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Rows ``A x ≤ b`` keeping every command below the envelope's stopping speed.

        Without the catch-up, the stopping speed is a concave function of the room left,
        ``D = room − x − (τ + τ_a)·(v + τ_a·a⁺)`` (affine in the commands while v ≥ 0, for
        each sign of a second-order loop's acceleration ``a``), so its piecewise-linear
        interpolant through :data:`ENVELOPE_GRID_MM` lies below it and is the minimum of its
        chords: ``u ≤ chordᵢ(D − catch_upₖ)`` for every chord (and both signs) is linear and
        never asks for more than the envelope allows.

        :param start_p: (N, n, N) the state at every step's start as ``start_p x + start_c``
            over the scaled commands ``x = u / v_max``.
        :param start_c: (N, n).
        :param room_mm: distance from the start to the soft limit ahead.
        :param catch_up_mm: (N,) :meth:`catch_up_mm` of the move's pattern.
        """
        b = self.braking
        grid = np.asarray(ENVELOPE_GRID_MM)
        speed = stopping_speed_mm_s(grid, 0.0, 0.0, b)
        slopes = np.diff(speed) / np.diff(grid)
        vmax = self.velocity_mm_s
        # Chords starting at or above the velocity limit never bind (u ≤ v_max does).
        useful = speed[:-1] < vmax
        speed, slopes, grid = speed[:-1][useful], slopes[useful], grid[:-1][useful]
        lag = b.lag_s
        rows_a: list[np.ndarray] = []
        rows_b: list[float] = []
        for k in range(start_p.shape[0]):
            # u_k ≤ g_i + s_i (room − catch_up_k − x_k − lag·h_k − D_i), h_k the velocity
            # headed for: v_k, and v_k + τ_a·a_k for a second-order loop accelerating.
            travel_p = start_p[k, 0] + lag * start_p[k, 1]
            travel_c = start_c[k, 0] + lag * start_c[k, 1]
            headed = [(travel_p, travel_c)]
            if b.tau_accel_s > 0:
                headed.append((travel_p + lag * b.tau_accel_s * start_p[k, -1],
                               travel_c + lag * b.tau_accel_s * start_c[k, -1]))
            for p_k, c_k in headed:
                for g, slope, d_i in zip(speed, slopes, grid, strict=True):
                    row = slope * p_k
                    row[k] += vmax
                    rows_a.append(row)
                    rows_b.append(g + slope * (room_mm - catch_up_mm[k] - d_i) - slope * c_k)
        return rows_a, rows_b
