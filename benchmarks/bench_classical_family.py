"""The strongest classical answer over the family of axes, nominal and with the true
frequency ±20 % off the fit.

The eight rigs of :mod:`benchmarks.bench_policy_family` (the same draws, the same 60 s
recordings and fits, the same 50 seeded moves). For each rig the surrogate is fitted as
there, and then, on the TRUE plant with its frequencies as fitted, 20 % below, 12.5 % below
and above (between the robust planner's sampled plants) and 20 % above:

* ``best-shaper``: the shaper ``feedvib shaper --recommend`` picks for the fit's interval
  (at least ±1 %), on the trapezoid of the acceleration chosen on the surrogate;
* ``best-shaper-20``: the same recommendation asked for ±20 % (``--detune 0.2``);
* ``optimal``: the time-optimal move on the surrogate;
* ``optimal-robust-20``: the robust time-optimal move for ±20 %
  (:class:`~feedvib.control.optimal.RobustOptimalPlanner`, ``detune=0.2``).

Per method and condition: the success rate and the median of the per-move settling ratios to
the optimal move solved on the TRUE (shifted) plant with the move's start known (the
physical limit; a failed move counts as infinitely slow). Also: the robust move's planned
duration over the nominal optimal move's (its time cost), the planning time per move of
both, and the wall time of ``shaper --recommend`` (recommendation and chart).

Targets (issue 15): the recommended shaper settles ≥ 98 % at the nominal plant (the fit's
interval) and, asked for ±20 %, at ±20 %; the robust optimal move settles ≥ 98 % at ±20 %;
``shaper --recommend`` ≤ 2 s end to end in a fresh interpreter, without ``--plot`` (with it,
and the in-worker times, are reported next to it, with the machine's load). Results: ``benchmarks/results/classical_family.json`` (by
``benchmarks/run.py``) and ``classical_family.md``.

Environment: ``FEEDVIB_FAMILY_RIGS=0,3`` (a subset), ``FEEDVIB_FAMILY_WORKERS`` (default 2),
``FEEDVIB_CLASSICAL_MOVES`` (default 50).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_policy_family import (
    MOVES,
    N_RIGS,
    RESULTS,
    SETTLED_BAR,
    _moves,
    _num,
    _value,
    describe,
    draw_rig,
    fit_surrogate,
    true_batch,
)

DETUNE = 0.2
"""The band the robust methods are asked for: ±20 %."""
SHIFTS = (0.0, -0.2, -0.125, 0.125, 0.2)
"""True-frequency shifts: nominal, the band's edges and two points between sampled plants."""
METHODS = ("best-shaper", "best-shaper-20", "optimal", "optimal-robust-20")
RECOMMEND_TARGET_S = 2.0


def _label(shift: float) -> str:
    return "nominal" if shift == 0 else f"{shift * 100:+.1f}%".replace(".0%", "%")


def _policies(model: Any) -> dict[str, Any]:
    from feedvib.control.policies import RobustOptimalPolicy, best_shaper_policy, make_policy

    return {"best-shaper": best_shaper_policy(model),
            "best-shaper-20": best_shaper_policy(model, DETUNE),
            "optimal": make_policy("optimal", model),
            "optimal-robust-20": RobustOptimalPolicy(model, DETUNE)}


def _recommend_time_s(model: Any) -> dict[str, float]:
    """Wall time of what ``shaper --recommend --plot`` does after loading the surrogate."""
    from feedvib.control.recommend import plot_recommendation, recommend_for_config

    t0 = time.perf_counter()
    rec = recommend_for_config(model)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        plot_recommendation(rec, Path(tmp) / "shapers.png")
    t2 = time.perf_counter()
    return {"recommend_s": round(t1 - t0, 3), "plot_s": round(t2 - t1, 3),
            "total_s": round(t2 - t0, 3), "recommended": rec.best.kind}


def cli_recommend_time_s() -> dict[str, float]:
    """End-to-end wall time of ``feedvib shaper --recommend`` (fresh interpreter: imports,
    loading, the assessment, the table), without and with ``--plot``, on the reference rig's
    surrogate (fitted ±5 % interval)."""
    import subprocess
    import sys

    from feedvib.config import reference_rig
    from feedvib.surrogate.model import Surrogate

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Surrogate.from_rig(reference_rig(), 0.05).save(Path(tmp) / "s.json")
        for key, extra in (("table_s", []), ("table_and_plot_s", ["--plot", f"{tmp}/s.png"])):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "feedvib.cli", "shaper", "--recommend",
                            str(path), *extra], check=True, capture_output=True)
            out[key] = round(time.perf_counter() - t, 2)
    return out


def job(index: int, n_moves: int) -> dict[str, Any]:
    """Fit rig ``index`` and run every method on every shift."""
    from feedvib.control.optimal import OptimalPlanner
    from feedvib.evaluate.batch import PlannedCommands, run_moves
    from feedvib.metrics import summarize

    truth = draw_rig(index)
    t0 = time.perf_counter()
    model = fit_surrogate(truth, index)
    fit_s = time.perf_counter() - t0
    start, target = _moves(truth, n_moves)
    distances = target - start
    policies = _policies(model)
    # Plan every move once (the policies cache per distance), timing the optimal moves.
    plan_s: dict[str, float] = {}
    for name, policy in policies.items():
        t = time.perf_counter()
        for d in distances:
            policy.plan(float(d))
        plan_s[name] = (time.perf_counter() - t) / n_moves
    durations = {name: np.array([len(policies[name].plan(float(d))) for d in distances])
                 for name in ("optimal", "optimal-robust-20")}
    cost = durations["optimal-robust-20"] / durations["optimal"]
    conditions: dict[str, Any] = {}
    for shift in SHIFTS:
        params = true_batch(truth, n_moves, shift)
        planner = OptimalPlanner(truth, params.subset(slice(0, 1)))
        limit = [planner.solve(float(d), start_mm=float(s)).commands_mm_s
                 for d, s in zip(distances, start, strict=True)]
        reference = run_moves(PlannedCommands(limit, truth.limits.velocity_mm_s), truth, start,
                              target, params)
        ref_s = np.array([m.settling_time_s for m in reference])
        rows: dict[str, Any] = {}
        for name, policy in policies.items():
            metrics = run_moves(policy, truth, start, target, params)
            settle = np.array([m.settling_time_s for m in metrics])
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(np.isfinite(settle), settle / ref_s, np.inf)
            row = summarize(metrics)
            rows[name] = {"success_rate": _num(row["success_rate"]),
                          "ratio_median": _num(float(np.median(ratio))),
                          "residual_mean_mm": _num(row["residual_mean_mm"])}
        conditions[_label(shift)] = rows
    shapers = {name: policies[name].recommendation.best.kind
               for name in ("best-shaper", "best-shaper-20")}
    return {
        "index": index, "rig": describe(truth),
        "fitted_modes": [{"freq_hz": round(m.freq_hz, 3), "damping": round(m.damping, 4)}
                         for m in model.modes],
        "fit_s": round(fit_s, 1), "shapers": shapers,
        "accel_mm_s2": {name: round(policies[name].accel_mm_s2, 1) for name in shapers},
        "plan_s_per_move": {k: round(v, 3) for k, v in plan_s.items()},
        "robust_time_cost": {"median": _num(float(np.median(cost))),
                             "max": _num(float(np.max(cost)))},
        "shaper_recommend": _recommend_time_s(model),
        "conditions": conditions,
    }


def summarise(jobs: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst success per method over the rigs at every condition, and the targets."""
    def worst(method: str, labels: tuple[str, ...]) -> float:
        return min(_value(j["conditions"][c][method]["success_rate"]) for j in jobs
                   for c in labels)

    edges = tuple(c for c in jobs[0]["conditions"] if c != "nominal")
    table = {m: {c: [_value(j["conditions"][c][m]["success_rate"]) for j in jobs]
                 for c in jobs[0]["conditions"]} for m in METHODS}
    rigs_ok = {m: {c: sum(v >= SETTLED_BAR for v in values) for c, values in table[m].items()}
               for m in METHODS}
    cost = [_value(j["robust_time_cost"]["median"]) for j in jobs]
    recommend_s = max(j["shaper_recommend"]["total_s"] for j in jobs)
    cli = cli_recommend_time_s()
    targets = {
        "best_shaper_nominal_ge_98": worst("best-shaper", ("nominal",)) >= SETTLED_BAR,
        "best_shaper_20_at_20_ge_98": worst("best-shaper-20", edges) >= SETTLED_BAR,
        "optimal_robust_20_at_20_ge_98": worst("optimal-robust-20", edges) >= SETTLED_BAR,
        # What a user waits for: the command in a fresh interpreter (the in-worker times
        # share the two cores with the other worker's simulations and include first imports).
        "shaper_recommend_le_2_s": cli["table_s"] <= RECOMMEND_TARGET_S,
    }
    return {"rigs_settling_ge_98": rigs_ok, "robust_time_cost_median": float(np.median(cost)),
            "robust_plan_s_per_move_max": max(j["plan_s_per_move"]["optimal-robust-20"]
                                              for j in jobs),
            "optimal_plan_s_per_move_max": max(j["plan_s_per_move"]["optimal"] for j in jobs),
            "shaper_recommend_in_worker_max_s": recommend_s, "cli_recommend": cli,
            "targets": targets}


def markdown(jobs: list[dict[str, Any]]) -> str:
    """Per rig and method: settled % and median settling ÷ limit at every condition."""
    labels = list(jobs[0]["conditions"])

    def cell(row: dict[str, Any]) -> str:
        ratio = _value(row["ratio_median"])
        text = "∞" if math.isinf(ratio) else f"{ratio:.2f}×"
        return f"{100 * _value(row['success_rate']):.0f} % / {text}"

    lines = ["Settled / median settling ÷ the optimal move on the true plant, per condition "
             "(true frequency shifted from the fit's).",
             "", "| rig | method | " + " | ".join(labels) + " |",
             "|---|---|" + "---|" * len(labels)]
    for j in jobs:
        for m in METHODS:
            name = m
            if m.startswith("best-shaper"):
                name = f"{m} ({j['shapers'][m]})"
            lines.append(f"| {j['index']}: {j['rig']} | {name} | "
                         + " | ".join(cell(j["conditions"][c][m]) for c in labels) + " |")
    lines += ["", "| rig | robust ÷ nominal optimal (planned, median / max) | planning s/move "
              "(optimal, robust) | shaper --recommend s |", "|---|---|---|---|"]
    for j in jobs:
        c, p = j["robust_time_cost"], j["plan_s_per_move"]
        lines.append(f"| {j['index']} | {_value(c['median']):.2f}× / {_value(c['max']):.2f}× | "
                     f"{p['optimal']:.2f}, {p['optimal-robust-20']:.2f} | "
                     f"{j['shaper_recommend']['total_s']:.2f} |")
    return "\n".join(lines) + "\n"


def run() -> dict[str, Any]:
    chosen = os.environ.get("FEEDVIB_FAMILY_RIGS")
    indices = [int(i) for i in chosen.split(",")] if chosen else list(range(N_RIGS))
    n_moves = int(os.environ.get("FEEDVIB_CLASSICAL_MOVES", MOVES))
    workers = int(os.environ.get("FEEDVIB_FAMILY_WORKERS", 2))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        jobs = list(pool.map(job, indices, [n_moves] * len(indices)))
    summary = summarise(jobs)
    summary["load_average_1min"] = round(os.getloadavg()[0], 2)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "classical_family.md").write_text(markdown(jobs), encoding="utf-8")
    return {"moves_per_method": n_moves, "shifts": list(SHIFTS), "detune": DETUNE,
            "wall_s": round(time.perf_counter() - t0, 1), "rigs": jobs, "summary": summary,
            "passed": all(summary["targets"].values())}


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("classical_family")
