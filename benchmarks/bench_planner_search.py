"""The planner's all-lag length search with and without the lengths of neighbouring distances.

Planning a training grid (``feedforward.distance_grid_mm``) solves a move per distance; the
fewest all-lag steps of each is found by galloping and bisecting over feasibility LPs. Started
from the at-speed estimate alone, the robust move (10–30 steps longer than that estimate on a
slow axis) took 6–9 LPs per distance; started within the lengths already found for the
nearest shorter and longer distances it takes about two (``OptimalPlanner._search_linear``).

Reported per axis and planner (nominal and robust ±20 %), both ways in the same run: the LPs
solved (deterministic, the work itself), CPU time and their ratio, and whether the moves are
the same (lengths, and commands within 1e-9 mm/s). Target: the same moves, and fewer LPs on
every axis.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from benchmarks.bench_policy_family import draw_rig
from feedvib.config import RigConfig, reference_rig
from feedvib.control.feedforward import distance_grid_mm
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.robust_optimal import RobustOptimalPlanner

AXES = (4, 19, 22)
"""Family axes: 22.6 Hz first order; 5.5 + 32.7 Hz and 4.9 Hz with second-order loops."""
GRID = 32
"""Distances planned per axis (the training grid has 64)."""
DETUNE = 0.2


def _compare(rig: RigConfig) -> dict[str, Any]:
    grid = distance_grid_mm(rig, GRID)
    out: dict[str, Any] = {}
    for name, make in (("optimal", lambda: OptimalPlanner(rig)),
                       ("robust", lambda: RobustOptimalPlanner(rig, detune=DETUNE))):
        moves, cpu, lps = {}, {}, {}
        for reuse in (True, False):
            planner = make()
            planner.reuse_lengths = reuse
            began = time.process_time()
            moves[reuse] = [planner.solve(float(d)).commands_mm_s for d in grid]
            cpu[reuse], lps[reuse] = time.process_time() - began, planner.lp_solves
        same = all(len(a) == len(b) and np.allclose(a, b, rtol=0, atol=1e-9)
                   for a, b in zip(moves[True], moves[False], strict=True))
        out[name] = {"lps_with_neighbours": lps[True], "lps_estimate_only": lps[False],
                     "lp_ratio": round(lps[False] / lps[True], 2),
                     "cpu_with_neighbours_s": round(cpu[True], 2),
                     "cpu_estimate_only_s": round(cpu[False], 2),
                     "cpu_ratio": round(cpu[False] / cpu[True], 2), "same_moves": same}
    return out


def run() -> dict[str, Any]:
    results = {"reference rig": _compare(reference_rig())}
    results.update({f"axis {i}": _compare(draw_rig(i)) for i in AXES})
    passed = all(r["same_moves"] and r["lps_with_neighbours"] <= r["lps_estimate_only"]
                 for axis in results.values() for r in axis.values())
    return {"target": "the same moves, and no more LPs, with the neighbours' lengths",
            "grid_distances": GRID, "axes": results, "passed": bool(passed)}


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("planner_search")
