"""The time-optimal move that leaves a set of plants calm, not one: robust to mode frequencies
that are off by up to ``± detune`` (:class:`RobustOptimalPlanner`), and what that costs in
time (:func:`robust_time_cost`). Built on :class:`~feedvib.control.optimal.OptimalPlanner`,
which solves it for the nominal plant.
"""

from __future__ import annotations

import math

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.optimal import OptimalPlanner
from feedvib.errors import ConfigError
from feedvib.plant.params import PlantBatchParams

ROBUST_PLANT_SPACING = 0.025
"""Largest relative frequency step between the robust planner's sampled plants (2.5 %)."""


class RobustOptimalPlanner(OptimalPlanner):
    """The time-optimal move that leaves a SET of plants calm: the nominal model exactly at
    rest, and ``n_models`` plants with the mode frequencies scaled over ``1 ± detune`` with
    at most ``residual_mm`` of vibration left in every mode.

    The translator's dynamics do not depend on the modes (base excitation), so every plant
    shares the regime constraints and the commands; each extra plant only adds rows on its
    final mode states: ``|q| ≤ r/√2`` and ``|q̇/ω| ≤ r/√2``, which keep the amplitude
    ``√(q² + (q̇/ω)²) ≤ r``. Between the sampled plants the residual may exceed ``r`` a
    little; the default ``r`` is half the task's vibration tolerance to leave room for it.
    Asking for exact rest at every plant instead (like ZV at several frequencies) costs far
    more time. See :func:`robust_time_cost` for what it costs.

    It is robust over the band it is GIVEN. A surrogate fitted from clean data has a
    frequency interval of ±0.01 %, widened to ±1 % at most (``recommend.MIN_HALF_BAND``);
    planned for that band the move settled 0–38 % of the moves with the true frequency 20 %
    off on six of the eight axes of ``benchmarks/bench_policy_family.py``. Asked for ±20 %
    (``detune=0.2``) it settles them (``benchmarks/bench_classical_family.py``), also
    between its sampled plants (``tests/test_optimal_robust.py``).

    :param detune: relative half-width of the frequency span (0 < detune < 1).
    :param n_models: plants sampled over the span besides the nominal one (≥ 2); default:
        enough for a spacing of at most :data:`ROBUST_PLANT_SPACING` (8 for ±10 %, 16 for
        ±20 %). With 8 plants over ±20 % (5 % apart) the residual between two of them reached
        0.3 mm on a 22.6 Hz, ζ = 0.006 axis and 2 of 50 moves did not settle at −12.5 %.
    :param residual_mm: vibration allowed at them, mm (default: half the task tolerance).
    """

    def __init__(self, config: RigConfig, detune: float = 0.1, n_models: int | None = None,
                 residual_mm: float | None = None, params: PlantBatchParams | None = None,
                 use_saturation: bool = True) -> None:
        if not (math.isfinite(detune) and 0 < detune < 1):
            raise ConfigError(f"robust detune must be in (0, 1), got {detune}")
        if n_models is None:
            n_models = max(8, math.ceil(2 * detune / ROBUST_PLANT_SPACING - 1e-9))
        if n_models < 2:
            raise ConfigError(f"n_models must be ≥ 2, got {n_models}")
        super().__init__(config, params, use_saturation)
        self.detune = float(detune)
        self.residual_mm = (0.5 * config.task.vibration_tol_mm if residual_mm is None
                            else float(residual_mm))
        if not self.residual_mm > 0:
            raise ConfigError(f"residual_mm must be positive, got {residual_mm}")
        factors = np.linspace(1 - detune, 1 + detune, n_models + 1 - n_models % 2)
        self._others = []
        for factor in factors[np.abs(factors - 1) > 1e-12]:
            other = PlantBatchParams(**{k: v.copy() for k, v in self.params.__dict__.items()})
            other.freq_hz *= factor
            self._others.append(OptimalPlanner(config, other, use_saturation=False))

    NO_MOVE_ADVICE = "narrow the detune"

    def _extra_rows(self, pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rows, rhs = [], []
        box = self.residual_mm / math.sqrt(2.0)
        for other in self._others:
            p_end, c_end = _final_affine(other, pattern)
            # Mode states only, rates divided by ω so that both are amplitudes in mm.
            scale = np.ones(p_end.shape[0] - 2)
            scale[1::2] = 1.0 / (2 * np.pi * other.params.freq_hz[0])
            a, c = p_end[2:] * scale[:, None], c_end[2:] * scale
            rows += [a, -a]
            rhs += [box - c, box + c]
        return np.vstack(rows), np.concatenate(rhs)


def _final_affine(planner: OptimalPlanner, pattern: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Only the final state of ``planner._affine``, ``p_end x + c_end`` (no per-cycle rows):
    what the robust planner's extra plants need, at a fraction of the cost."""
    n_steps = len(pattern)
    n = planner._lag[0].shape[1]
    k_cyc = planner.cycles
    vmax = planner.velocity_mm_s
    friction = planner.coulomb_mm_s2 * planner._direction(n_steps)
    (lag_phi, lag_gam), (sat_phi, sat_gam) = planner._lag, planner._sat
    p = np.zeros((n, n_steps))
    c = np.zeros(n)
    for k in range(n_steps):
        m = abs(int(pattern[k]))
        if m:
            accel = math.copysign(planner.accel_mm_s2, pattern[k])
            p = sat_phi[m] @ p
            c = sat_phi[m] @ c + sat_gam[m] @ np.array([accel, friction[k]])
        p = lag_phi[k_cyc - m] @ p
        p[:, k] += lag_gam[k_cyc - m, :, 0] * vmax
        c = lag_phi[k_cyc - m] @ c + lag_gam[k_cyc - m, :, 1] * friction[k]
    return p, c


def robust_time_cost(config: RigConfig, distances_mm: list[float], detune: float = 0.1
                     ) -> dict[str, float]:
    """Median duration of the robust and the nominal optimal move over some distances, s,
    and their ratio (the time the robustness costs)."""
    nominal, robust = OptimalPlanner(config), RobustOptimalPlanner(config, detune)
    t_nom = [nominal.solve(d).duration_s for d in distances_mm]
    t_rob = [robust.solve(d).duration_s for d in distances_mm]
    return {"nominal_median_s": float(np.median(t_nom)),
            "robust_median_s": float(np.median(t_rob)),
            "ratio": float(np.median(np.array(t_rob) / np.array(t_nom)))}
