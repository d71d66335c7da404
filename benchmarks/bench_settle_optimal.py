"""Does a move that only has to reach the goal settle earlier than the exact-rest optimum?

The optimal move (and the limit every table divides by) is time-optimal to EXACT rest; §7's
settling time only asks for the position within its tolerance and the last
``task.deflection_history`` deflection samples within ``task.vibration_tol_mm``, for good.
:class:`GoalPlanner` asks the LP for exactly that from step ``s`` on: the position within
``α`` of its tolerance from ``s``, the deflection within ``α`` of the vibration tolerance at
every PLC cycle from ``s − (history − 1)``, and exact rest when the commands end, over the
exact-rest move's regime pattern and variants up to 3 steps longer and 4 shorter (the
cruise cut, as the planner's own search does). It walks ``s`` up from well before the
exact-rest move's end and reports the earliest feasible one.

Reported per rig, distance and ``α``: both moves' settling times on the plant they were
planned for (the metric of §7 on the simulator) and their ratio. Stock alternative: the
exact-rest optimal move itself. There is no pass/fail target: the result is a measurement
(docs/design.md §7 quotes it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from benchmarks.bench_policy_family import draw_rig
from feedvib.config import RigConfig, reference_rig
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.pattern_search import drop_cruise
from feedvib.evaluate.batch import PlannedCommands, run_moves
from feedvib.plant.params import nominal_params
from feedvib.task import position_tolerance_mm

RIGS = ("reference", 0, 4, 5)
DISTANCES_MM = (20.0, 80.0, 150.0)
ALPHAS = (0.5, 1.0)
EARLIER_STEPS = 8
"""How far before the exact-rest move's end the walk over ``s`` starts."""


class GoalPlanner(OptimalPlanner):
    """The optimal planner with the goal's rows (see the module docstring) added for a given
    settling step ``settle_step`` and tolerance fraction ``alpha``."""

    settle_step: int | None = None
    alpha: float = 0.5
    distance_mm: float = 0.0

    def _extra_rows(self, pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self.settle_step is None:
            return None
        n_steps = len(pattern)
        p_end, c_end, _, _, ay, by, start_p, start_c = self._affine(pattern)
        task = self.config.task
        tol_x = self.alpha * float(position_tolerance_mm(task, self.distance_mm))
        tol_y = self.alpha * task.vibration_tol_mm
        d = self.distance_mm
        rows, rhs = [], []
        for i in range(max(self.settle_step, 0), n_steps + 1):
            row, c = (p_end[0], c_end[0]) if i == n_steps else (start_p[i][0], start_c[i][0])
            rows += [row, -row]
            rhs += [tol_x + d - c, tol_x - d + c]
        for k in range(max(self.settle_step - task.deflection_history + 1, 0), n_steps):
            rows += [*ay[k], *(-ay[k])]
            rhs += [*(tol_y - by[k]), *(tol_y + by[k])]
        if not rows:
            return None
        return np.array(rows), np.array(rhs)


def _settling_s(rig: RigConfig, commands_mm_s: np.ndarray, distance_mm: float) -> float:
    params = nominal_params(rig, 1, n_modes=len(rig.modes))
    metrics = run_moves(PlannedCommands([commands_mm_s], rig.limits.velocity_mm_s), rig,
                        np.array([0.0]), np.array([distance_mm]), params)
    return float(metrics[0].settling_time_s)


def goal_move(planner: GoalPlanner, distance_mm: float, alpha: float) -> np.ndarray:
    """Commands of the earliest-settling goal move found (mm/s)."""
    exact = planner.solve(distance_mm)
    pattern = planner.regime_pattern(exact.commands_mm_s)
    n = len(pattern)
    planner.distance_mm, planner.alpha = distance_mm, alpha
    best: tuple[int, np.ndarray] | None = None
    for extra in range(4):
        for length in range(n - 4, n + extra + 1):
            candidate = drop_cruise(
                np.concatenate([pattern, np.zeros(extra, dtype=int)]), length)
            if candidate is None:
                continue
            for s in range(n - EARLIER_STEPS, n + EARLIER_STEPS):
                if best is not None and s >= best[0]:
                    break
                planner.settle_step = s
                if planner._solve(distance_mm, candidate, False) is not None:
                    best = (s, candidate)
                    break
    planner.settle_step = None
    if best is None:
        return exact.commands_mm_s
    planner.settle_step = best[0]
    x = planner._solve(distance_mm, best[1], True)
    if x is None:
        x = planner._solve(distance_mm, best[1], False)
    planner.settle_step = None
    return x * planner.velocity_mm_s


def run() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in RIGS:
        rig = reference_rig() if name == "reference" else draw_rig(int(name))
        planner = GoalPlanner(rig)
        rows = {}
        for d in DISTANCES_MM:
            exact_s = _settling_s(rig, planner.solve(d).commands_mm_s, d)
            for alpha in ALPHAS:
                goal_s = _settling_s(rig, goal_move(planner, d, alpha), d)
                rows[f"{d:g} mm, alpha {alpha:g}"] = {
                    "exact_rest_settling_s": round(exact_s, 4),
                    "goal_settling_s": round(goal_s, 4),
                    "ratio": round(goal_s / exact_s, 4)}
        out[str(name) if name == "reference" else f"family {name}"] = rows
    ratios = [r["ratio"] for rig in out.values() for r in rig.values()]
    return {"moves": out, "ratio_min": min(ratios),
            "earlier_share": float(np.mean(np.array(ratios) < 1.0 - 1e-9))}


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("settle_optimal")
