"""The model-based optimal move against the stock input shapers, on the same moves.

Targets (issue 2 / control brief): planning an optimal move takes < 0.5 s on average (so that
``feedvib sim compare`` over 20 moves stays interactive), and its settling time is never
longer than the best input shaper's on the same plant and move (it is the reference every
method is reported against). Stock alternatives in the same run: the ZV, ZVD, MZV and EI
shapers (realised at the control step) and the non-saturating LP (``use_saturation=False``).

Also reported: the residual mode amplitude each shaper realisation leaves on a linear plant
(the measurement behind ``feedvib.control.moves``' default).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from feedvib.config import reference_rig
from feedvib.control.moves import REALISATIONS, model_plant, shaped_move, simulate_commands
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.shapers import design_shaper
from feedvib.evaluate.compare import compare_methods

N_MOVES = 20
SOLVE_TARGET_S = 0.5


def _solve_times(n_moves: int) -> dict[str, Any]:
    cfg = reference_rig()
    from feedvib.envs import FeedDriveEnv

    rng = np.random.default_rng(7)
    start, target = FeedDriveEnv(cfg, randomize=False).batch.sample_move(rng, n_moves)
    out: dict[str, Any] = {}
    for name, kwargs in (("optimal", {}), ("optimal_linear_only", {"use_saturation": False})):
        planner = OptimalPlanner(cfg, **kwargs)
        wall, cpu, steps = [], [], []
        for s, t in zip(start, target, strict=True):
            began, began_cpu = time.perf_counter(), time.process_time()
            move = planner.solve(t - s, start_mm=s)
            wall.append(time.perf_counter() - began)
            cpu.append(time.process_time() - began_cpu)
            steps.append(move.n_steps)
        out[name] = {"solve_cpu_mean_s": round(float(np.mean(cpu)), 4),
                     "solve_cpu_max_s": round(float(np.max(cpu)), 4),
                     "solve_wall_mean_s": round(float(np.mean(wall)), 4),
                     "steps_mean": float(np.mean(steps))}
    out["steps_saved_by_saturation"] = round(
        out["optimal_linear_only"]["steps_mean"] - out["optimal"]["steps_mean"], 3)
    return out


def _realisations() -> dict[str, dict[str, float]]:
    cfg = reference_rig()
    cfg = cfg.replace(axis=dataclasses.replace(cfg.axis, accel_limit_mm_s2=1e9,
                                               coulomb_mm_s2=0.0))
    plant = model_plant(cfg)
    omega = 2 * np.pi * cfg.modes[0].freq_hz
    out: dict[str, dict[str, float]] = {}
    for kind in ("zv", "zvd", "mzv", "ei"):
        s = design_shaper(kind, cfg.modes[0].freq_hz, cfg.modes[0].damping)
        out[kind] = {}
        for realisation in REALISATIONS:
            amps = []
            for d in (20.0, 55.0, 100.0, 230.0, 400.0):
                final = simulate_commands(plant, shaped_move(cfg, d, s, realisation, plant))[0, -1]
                amps.append(float(np.hypot(final[2], final[3] / omega)))
            out[kind][realisation] = float(np.mean(amps))
    return out


def run() -> dict[str, Any]:
    solve = _solve_times(N_MOVES)
    comparison = compare_methods(reference_rig(), N_MOVES, seed=0)
    table = comparison.table()
    shapers = ("zv", "zvd", "mzv", "ei")
    best_ratio_min = min(float(np.min(comparison.settling_ratios(m))) for m in shapers)
    return {
        "target": f"optimal solve < {SOLVE_TARGET_S} s CPU mean; settling ≤ every shaper's on "
                  "every move (ratio ≥ 1)",
        "solve": solve,
        "settling_median_s": {m: table[m]["settling_median_s"] for m in table},
        "settling_ratio_median": {m: table[m]["settling_ratio_median"] for m in table},
        "shaper_ratio_min": round(best_ratio_min, 4),
        "success_rate": {m: table[m]["success_rate"] for m in table},
        "residual_amplitude_linear_plant_mm": _realisations(),
        # CPU time: the benchmark machine is shared, wall time there measures the neighbours.
        "passed": bool(solve["optimal"]["solve_cpu_mean_s"] < SOLVE_TARGET_S
                       and best_ratio_min >= 1.0),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("optimal")
