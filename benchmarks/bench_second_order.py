"""Second-order velocity loops: the plant's tabulated step and the planner's lazy rows against
the stock ways, on the family's second-order axes.

A second-order loop can leave the lag band and saturate again within a control step, so its
plant used to be stepped one PLC cycle at a time and its planner bound the band at every
cycle. Now the plant takes a step in two tabulated products and falls back to cycle by cycle
only for the rigs that leave the band (``BatchPlant._step_cycles``), and the planner adds the
intermediate cycles' rows only when a solution breaks them (``OptimalPlanner._solve``).

Reported per axis, both ways in the same run: CPU time and the largest difference of the
results (plant states; planned commands, with the move lengths compared). Target: the same
results (states within 1e-9 relative, the same move lengths, commands within 1e-6 mm/s) and
faster (ratio stock ÷ new > 1).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from benchmarks.bench_policy_family import draw_rig
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.robust_optimal import RobustOptimalPlanner
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import coulomb_deceleration
from feedvib.plant.params import nominal_params

AXES = (2, 3, 6, 7)
"""The family's first four second-order axes."""
BATCHES = (1, 16)
"""Rigs stepped together: one as the planner and the choice's seeds do, 16 as in training."""
STEPS = 300
DISTANCES_MM = (5.0, 20.0, 60.0, 150.0)


def _commands(rng: np.random.Generator, limit_mm_s: float, batch: int) -> np.ndarray:
    """(STEPS, batch) commands of move-like shape: held levels with jumps and small steps."""
    levels = rng.uniform(-limit_mm_s, limit_mm_s, (STEPS // 10, batch))
    commands = np.repeat(levels, 10, axis=0)
    return commands + rng.normal(0.0, 5.0, commands.shape)


def _plant(index: int, batch: int) -> dict[str, Any]:
    rig = draw_rig(index)
    params = nominal_params(rig, batch, n_modes=len(rig.modes))
    commands = _commands(np.random.default_rng(index), rig.limits.velocity_mm_s, batch)
    cycles = np.arange(rig.timing.cycles_per_step + 1)
    fast, stock = BatchPlant.from_config(rig, params), BatchPlant.from_config(rig, params)
    for plant in (fast, stock):
        plant.stroke_mm = (-np.inf, np.inf)
        plant.reset(250.0)
    every = np.arange(batch)
    fast_cpu = stock_cpu = 0.0
    worst = 0.0
    for cmd in commands:
        began = time.process_time()
        fast.step(cmd, cycles)
        fast_cpu += time.process_time() - began
        friction = coulomb_deceleration(cmd, params.coulomb_mm_s2, params.tau_v_s)
        began = time.process_time()
        stock.state, _ = stock._step_each_cycle(every, cmd, friction, cycles)
        stock_cpu += time.process_time() - began
        scale = np.maximum(np.abs(stock.state), 1.0)
        worst = max(worst, float(np.max(np.abs(fast.state - stock.state) / scale)))
    return {"tabulated_cpu_s": round(fast_cpu, 3), "every_cycle_cpu_s": round(stock_cpu, 3),
            "ratio": round(stock_cpu / fast_cpu, 2), "max_relative_difference": worst}


def _planner(index: int) -> dict[str, Any]:
    rig = draw_rig(index)
    out: dict[str, Any] = {}
    for name, cls in (("optimal", OptimalPlanner), ("robust", RobustOptimalPlanner)):
        results, cpu = {}, {}
        for lazy in (True, False):
            planner = cls(rig)
            planner.lazy_regime_rows = lazy
            began = time.process_time()
            results[lazy] = [planner.solve(d, room_mm=d + 1.0) for d in DISTANCES_MM]
            cpu[lazy] = time.process_time() - began
        same_length = all(a.n_steps == b.n_steps for a, b in zip(results[True], results[False],
                                                                 strict=True))
        diff = max(float(np.max(np.abs(a.commands_mm_s - b.commands_mm_s)))
                   for a, b in zip(results[True], results[False], strict=True)) \
            if same_length else float("inf")
        out[name] = {"lazy_cpu_s": round(cpu[True], 3), "all_rows_cpu_s": round(cpu[False], 3),
                     "ratio": round(cpu[False] / cpu[True], 2), "same_lengths": same_length,
                     "max_command_difference_mm_s": diff}
    return out


def run() -> dict[str, Any]:
    plant = {f"axis {i}, {b} rigs": _plant(i, b) for i in AXES for b in BATCHES}
    planner = {f"axis {i}": _planner(i) for i in AXES}
    plant_ok = all(r["max_relative_difference"] < 1e-9 and r["ratio"] > 1 for r in plant.values())
    planner_ok = all(r["same_lengths"] and r["max_command_difference_mm_s"] < 1e-6
                     and r["ratio"] > 1 for rig in planner.values() for r in rig.values())
    return {
        "target": "the same results as stepping every cycle / binding every row, and faster",
        "plant_step": plant,
        "planner": planner,
        "passed": bool(plant_ok and planner_ok),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("second_order")
