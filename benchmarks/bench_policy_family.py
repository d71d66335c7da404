"""The policy over a family of axes it was never tuned for, with the defaults.

Eight rigs are drawn, seeded, from what a shop floor holds: a first mode of 4–25 Hz with
damping 0.005–0.06, on half of them a second mode up to 40 Hz (above the 50 Hz control
rate's Nyquist frequency too), sensor latency 2–12 ms, velocity-loop time constant 4–12 ms,
on half of them (rigs 2, 3 of every 4) a second-order loop (damping 0.72–1.0), acceleration
limit 5,000–20,000 mm/s². For each rig, as a user would:

1. simulate a 60 s recording of random moves on the TRUE plant and fit the surrogate;
2. train with the default :class:`~feedvib.train.config.TrainConfig` on the surrogate, for
   two training seeds;
3. run 50 seeded moves per method on the true plant, nominal and with the true frequencies
   20 % below and above the surrogate's: the policy, the unshaped move, the ZV, ZVD, MZV and
   EI shapers on acceleration-limited profiles, the recommended shaper, ZV on velocity steps,
   and the optimal move planned on the surrogate (nominal and robust), against the optimal move
   solved on the true plant with the move's start known (the physical limit, "limit").

Per rig and overall: success rate, median of the per-move settling ratios to the limit
(a failed move counts as infinitely slow), residual vibration once the commanded motion has
come to rest, final position error; the best classical method (the fastest that settles
≥ 98 % of the moves) and the policy's ratio to it. Jobs run on two processes (the machine's
two cores); results and ``policy_family.png`` land in ``benchmarks/results/``.

Options (``python -m benchmarks.bench_policy_family --help``), each also an environment
variable for ``make bench``: ``--quick`` / ``FEEDVIB_FAMILY_QUICK=1`` (2 rigs, 1 seed, 60k steps:
a smoke run), ``--rigs 0,3`` / ``FEEDVIB_FAMILY_RIGS`` (a subset), ``--seeds 2`` /
``FEEDVIB_FAMILY_SEEDS``, ``--workers`` / ``FEEDVIB_FAMILY_WORKERS``, ``--set "key=value ..."`` /
``FEEDVIB_BENCH_SET`` (TrainConfig settings to compare against the defaults).

Targets (issue: the policy at the physical limit): success ≥ 98 % on every rig (better seed;
≥ 95 % worse seed); median ratio ≤ 1.15 (≤ 1.25); faster than every classical method on ≥ 7 of
8 rigs; final error ≤ 0.1 mm mean; at ±20 %: success ≥ 95 %, residual ≤ 0.5× the best
shaper's; ≤ 600,000 steps and ≤ 5 CPU minutes per training run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.config import ModeParams, RandomizeParams, RigConfig, reference_rig

RESULTS = Path(__file__).parent / "results"
RUNS = RESULTS / "policy_family_runs"
N_RIGS = 8
FAMILY_SEED = 2026
MOVES = 50
MOVE_SEED = 4242
DETUNES = (0.0, -0.2, 0.2)
SHAPERS = ("zv", "zvd", "mzv", "ei", "best-shaper")
"""Shapers on acceleration-limited profiles, and the one ``shaper --recommend`` picks."""
CLASSICAL = (*SHAPERS, "zv-step", "optimal", "optimal-robust")
SETTLED_BAR = 0.98
"""A classical method must settle this fraction of moves to count as the bar."""


# --- the family ----------------------------------------------------------------------------


def draw_rig(index: int) -> RigConfig:
    """Rig ``index`` of the family (the same rig for the same index, always)."""
    rng = np.random.default_rng([FAMILY_SEED, index])
    base = reference_rig()
    f1 = float(np.exp(rng.uniform(np.log(4.0), np.log(25.0))))
    z1 = float(np.exp(rng.uniform(np.log(0.005), np.log(0.06))))
    modes = [ModeParams(freq_hz=round(f1, 3), damping=round(z1, 4), gain=1.0)]
    if index % 2 == 1:  # every other rig: a second mode, 1.6× the first or more, ≤ 40 Hz
        f2 = float(rng.uniform(max(1.6 * f1, 26.0), 40.0)) if 1.6 * f1 < 40.0 else 40.0
        modes.append(ModeParams(freq_hz=round(f2, 3),
                                damping=round(float(rng.uniform(0.01, 0.05)), 4),
                                gain=round(float(rng.uniform(0.2, 0.5)), 3)))
    axis = dataclasses.replace(base.axis,
                               tau_v_s=round(float(rng.uniform(0.004, 0.012)), 4),
                               accel_limit_mm_s2=round(float(rng.uniform(5_000, 20_000)), -1))
    sensors = dataclasses.replace(base.sensors,
                                  camera_latency_s=round(float(rng.uniform(0.002, 0.012)), 4))
    if index % 4 >= 2:
        # Half the rigs (one- and two-mode alike): a second-order velocity loop of damping
        # ζ_v (≥ 0.71, what a rig file accepts), τ_a = τ/(4ζ_v²). Its own stream, so that
        # every other draw stays as it was.
        zeta_v = float(np.random.default_rng([FAMILY_SEED, index, 3]).uniform(0.72, 1.0))
        axis = dataclasses.replace(axis, tau_accel_s=round(axis.tau_v_s / (4 * zeta_v**2), 5))
    return base.replace(name=f"family-{index}", axis=axis, modes=tuple(modes), sensors=sensors,
                        randomize=RandomizeParams())


def describe(rig: RigConfig) -> str:
    modes = " + ".join(f"{m.freq_hz:.1f} Hz ζ {m.damping:.3f}" for m in rig.modes)
    lag = (f" + τ_a {rig.axis.tau_accel_s * 1e3:.1f} ms (2nd order)"
           if rig.axis.tau_accel_s > 0 else "")
    return (f"{modes}; τ {rig.axis.tau_v_s * 1e3:.0f} ms{lag}, a "
            f"{rig.axis.accel_limit_mm_s2:.0f} mm/s², latency "
            f"{rig.sensors.camera_latency_s * 1e3:.0f} ms")


# --- one job: fit (cached per rig), train, evaluate --------------------------------------------


def fit_surrogate(truth: RigConfig, index: int) -> RigConfig:
    """The training rig: the surrogate fitted from 60 s of simulated moves on the truth."""
    from feedvib.plant.params import nominal_params
    from feedvib.surrogate.data import simulate_recording
    from feedvib.surrogate.fit import fit_data

    rng = np.random.default_rng([FAMILY_SEED, index, 1])
    data = simulate_recording(nominal_params(truth, 1, n_modes=len(truth.modes)), truth.sensors,
                              60.0, rng, limits=truth.limits)
    surrogate = fit_data(data, modes="auto", holdout=0.2).surrogate
    return surrogate.to_rig_config(truth.replace(randomize=RandomizeParams()))


def true_batch(truth: RigConfig, n: int, shift: float) -> Any:
    from feedvib.plant.params import nominal_params

    params = nominal_params(truth, n, n_modes=len(truth.modes))
    params.freq_hz = params.freq_hz * (1.0 + shift)
    return params


def evaluate_rig(truth: RigConfig, policies: dict[str, Any], start: np.ndarray,
                 target: np.ndarray) -> dict[str, Any]:
    """Every method on the same moves at every detune; settling ratios to the limit."""
    from feedvib.control.optimal import OptimalPlanner
    from feedvib.evaluate.batch import PlannedCommands, run_moves
    from feedvib.metrics import summarize

    n_moves = len(start)
    out: dict[str, Any] = {}
    for shift in DETUNES:
        params = true_batch(truth, n_moves, shift)
        # Every move's plant is the same: one planner, each move's start known.
        planner = OptimalPlanner(truth, params.subset(slice(0, 1)))
        limit_plans = [planner.solve(target[i] - start[i], start_mm=start[i]).commands_mm_s
                       for i in range(n_moves)]
        # Commands take effect as on a PLC with the command cycle (eval --sim, ADS), half a
        # step after the state they answer: a regulator judged without it looks too stable.
        lead = truth.timing.command_lead_cycles
        reference = run_moves(PlannedCommands(limit_plans, truth.limits.velocity_mm_s),
                              truth, start, target, params, command_lead_cycles=lead)
        ref_s = np.array([m.settling_time_s for m in reference])
        rows: dict[str, Any] = {}
        for name, policy in policies.items():
            metrics = run_moves(policy() if callable(policy) else policy, truth, start, target,
                                params, command_lead_cycles=lead)
            settle = np.array([m.settling_time_s for m in metrics])
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(np.isfinite(settle), settle / ref_s, np.inf)
            row = summarize(metrics)
            row["ratio_median"] = float(np.median(ratio))
            rows[name] = {k: _num(v) for k, v in row.items()}
        rows["limit"] = {k: _num(v) for k, v in summarize(reference).items()}
        label = "nominal" if shift == 0 else f"{shift * 100:+.0f}%"
        best = best_classical(rows)
        out[label] = {"methods": rows, "best_classical": best}
    return out


def best_classical(rows: dict[str, Any]) -> dict[str, Any] | None:
    """The fastest classical method that settles ≥ :data:`SETTLED_BAR` of the moves."""
    ok = [(rows[m]["ratio_median"], m) for m in CLASSICAL
          if m in rows and (rows[m]["success_rate"] or 0) >= SETTLED_BAR]
    if not ok:
        return None
    ratio, name = min(ok)
    return {"method": name, "ratio_median": ratio}


def job(index: int, seeds: tuple[int, ...], settings: dict[str, Any], steps: int | None,
        n_moves: int) -> dict[str, Any]:
    """Fit rig ``index``, train one run per seed, evaluate everything."""
    import torch

    from feedvib.control.feedforward import MovePlanner, planner_for
    from feedvib.control.policies import make_policy
    from feedvib.evaluate.batch import PlannedCommands
    from feedvib.safety import rooms_ahead_mm
    from feedvib.train.build import deployable_policy
    from feedvib.train.config import TrainConfig, train_config_from_dict
    from feedvib.train.fast_recurrent import FastRecurrentPPO
    from feedvib.train.ppo_lstm import train

    torch.set_num_threads(1)
    truth = draw_rig(index)
    t0 = time.perf_counter()
    model_rig = fit_surrogate(truth, index)
    fit_s = time.perf_counter() - t0
    planner = MovePlanner(model_rig)
    start, target = _moves(truth, n_moves)
    # Planned for the room ahead of each move's start, as the runner tells a policy.
    optimal_plans = [planner.plan(d, room).commands_mm_s * np.sign(d)
                     for d, room in zip(target - start,
                                        rooms_ahead_mm(model_rig.limits, start, target),
                                        strict=True)]
    # Open-loop baselines cache their plans per distance: one object serves every condition.
    policies: dict[str, Any] = {
        "unshaped": make_policy("unshaped", model_rig),
        **{name: make_policy(name, model_rig) for name in CLASSICAL if name != "optimal"},
        "optimal": lambda: PlannedCommands(optimal_plans, model_rig.limits.velocity_mm_s),
    }
    # The plan each run was trained to correct (``auto`` resolved in its config.json), each
    # move its own: runs with the same plan share one planner and its cached plans (and the
    # optimal plan those of the optimal baseline).
    rl_planners: dict[tuple, Any] = {}
    runs = []
    for seed in seeds:
        run_dir = RUNS / f"rig{index}-seed{seed}"
        shutil.rmtree(run_dir, ignore_errors=True)
        config = train_config_from_dict({**TrainConfig().to_dict(), **settings,
                                         "run_dir": str(run_dir), "seed": seed,
                                         **({"total_steps": steps} if steps else {})})
        cpu0, wall0 = time.process_time(), time.perf_counter()
        result = train(config, rig=model_rig, progress=False)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        model = FastRecurrentPPO.load(run_dir / "best_model.zip", device="cpu")
        trained = json.loads((run_dir / "config.json").read_text())["train"]
        key = (trained["feedforward"], trained.get("feedforward_detune"),
               trained.get("feedforward_residual_mm", 0.0),
               trained.get("settle_damping", 0.0), trained.get("settle_bandwidth_per_s", 0.0),
               trained.get("settle_lead", False), trained.get("settle_lead_fraction", 1.0),
               trained.get("settle_adapt", False))
        if key not in rl_planners:
            made = planner_for(model_rig, trained)
            rl_planners[key] = (planner.with_settle(made.settle)
                                if trained["feedforward"] == "optimal" else made)
        rl_planner = rl_planners[key]
        policies[f"rl_seed{seed}"] = lambda m=model, p=rl_planner: deployable_policy(m, n_moves,
                                                                                   p)
        runs.append({"seed": seed, "steps": result.steps, "train_cpu_s": round(cpu, 1),
                     "train_wall_s": round(wall, 1), "planning_s": round(result.planning_s, 1),
                     "feedforward": result.feedforward,
                     "validation_success": _num(result.best_success_rate)})
    table = evaluate_rig(truth, policies, start, target)
    fitted = [{"freq_hz": round(m.freq_hz, 3), "damping": round(m.damping, 4)}
              for m in model_rig.modes]
    return {"index": index, "rig": describe(truth), "fitted_modes": fitted,
            "fit_s": round(fit_s, 1), "runs": runs, "conditions": table}


def _moves(truth: RigConfig, n: int) -> tuple[np.ndarray, np.ndarray]:
    from feedvib.envs.core import FeedDriveBatch

    return FeedDriveBatch(truth, n, randomize=False).sample_move(
        np.random.default_rng(MOVE_SEED), n)


def _num(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return round(x, 4) if isinstance(x, float) else x


def _value(x: Any) -> float:
    return math.inf if x == "inf" else (math.nan if x is None else float(x))


# --- summary, targets, plot ------------------------------------------------------------------


def summarise(jobs: list[dict[str, Any]], seeds: tuple[int, ...]) -> dict[str, Any]:
    """Per rig the better and the worse seed (by nominal ratio), and the targets."""
    per_rig = []
    for j in jobs:
        nominal = j["conditions"]["nominal"]["methods"]
        keyed = sorted((_value(nominal[f"rl_seed{s}"]["ratio_median"]),
                        -_value(nominal[f"rl_seed{s}"]["success_rate"]), s) for s in seeds)
        best_seed, worst_seed = keyed[0][2], keyed[-1][2]
        row: dict[str, Any] = {"index": j["index"], "rig": j["rig"]}
        for tag, seed in (("best", best_seed), ("worst", worst_seed)):
            rl = {c: j["conditions"][c]["methods"][f"rl_seed{seed}"] for c in j["conditions"]}
            row[tag] = {
                "seed": seed,
                "success_nominal": rl["nominal"]["success_rate"],
                "ratio_nominal": rl["nominal"]["ratio_median"],
                "final_error_mean_mm": rl["nominal"]["final_error_abs_mean_mm"],
                "residual_nominal_mm": rl["nominal"]["residual_mean_mm"],
                "success_detuned_min": min(_value(rl[c]["success_rate"])
                                           for c in rl if c != "nominal"),
                "residual_detuned_mm": {c: rl[c]["residual_mean_mm"] for c in rl
                                        if c != "nominal"},
            }
        bar = j["conditions"]["nominal"]["best_classical"]
        row["best_classical_nominal"] = bar
        ratio_best = _value(row["best"]["ratio_nominal"])
        row["faster_than_every_classical"] = all(
            ratio_best < _value(nominal[m]["ratio_median"]) for m in CLASSICAL)
        row["ratio_to_best_classical"] = (_num(ratio_best / bar["ratio_median"])
                                          if bar else None)
        shaper_residual = {}
        for c in j["conditions"]:
            if c == "nominal":
                continue
            rows = j["conditions"][c]["methods"]
            settled = [m for m in SHAPERS if _value(rows[m]["success_rate"]) >= SETTLED_BAR]
            pool = settled or list(SHAPERS)
            shaper_residual[c] = min(_value(rows[m]["residual_mean_mm"]) for m in pool)
        row["best_shaper_residual_detuned_mm"] = shaper_residual
        per_rig.append(row)
    best = [r["best"] for r in per_rig]
    worst = [r["worst"] for r in per_rig]
    targets = {
        "success_ge_98_every_rig_best_seed": all(b["success_nominal"] >= 0.98 for b in best),
        "success_ge_95_every_rig_worse_seed": all(w["success_nominal"] >= 0.95 for w in worst),
        "ratio_le_1_15_best_seed": all(_value(b["ratio_nominal"]) <= 1.15 for b in best),
        "ratio_le_1_25_worse_seed": all(_value(w["ratio_nominal"]) <= 1.25 for w in worst),
        "faster_than_classical_on_7_of_8": sum(r["faster_than_every_classical"]
                                               for r in per_rig) >= math.ceil(7 / 8 * len(per_rig)),
        "final_error_le_0_1_mm": all(_value(b["final_error_mean_mm"]) <= 0.1 for b in best),
        "detuned_success_ge_95": all(b["success_detuned_min"] >= 0.95 for b in best),
        "detuned_residual_le_half_best_shaper": all(
            _value(b["residual_detuned_mm"][c]) <= 0.5 * r["best_shaper_residual_detuned_mm"][c]
            for r, b in zip(per_rig, best, strict=True) for c in b["residual_detuned_mm"]),
        "training_le_300_cpu_s": all(run["train_cpu_s"] <= 300 for j in jobs for run in j["runs"]),
    }
    return {"per_rig": per_rig, "targets": targets}


def plot(jobs: list[dict[str, Any]], seeds: tuple[int, ...], path: Path) -> Path:
    """Settling ratio to the limit (nominal) and success (nominal, ±20 %) per rig."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_ratio, ax_ok) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    x = np.arange(len(jobs))
    styles = {"zv": ("v", "tab:orange"), "zvd": ("^", "tab:green"), "mzv": ("<", "tab:olive"),
              "ei": (">", "tab:purple"), "best-shaper": ("D", "tab:blue"),
              "optimal": ("s", "tab:gray"), "optimal-robust": ("P", "k")}
    cap = 2.5
    for name, (marker, color) in styles.items():
        ratios = [min(_value(j["conditions"]["nominal"]["methods"][name]["ratio_median"]), cap)
                  for j in jobs]
        ax_ratio.scatter(x, ratios, marker=marker, color=color, label=name, alpha=0.8)
    for s in seeds:
        ratios = [min(_value(j["conditions"]["nominal"]["methods"][f"rl_seed{s}"]
                             ["ratio_median"]), cap) for j in jobs]
        ax_ratio.scatter(x, ratios, marker="o", s=80, color="tab:red",
                         label="RL" if s == seeds[0] else None, zorder=3)
    ax_ratio.axhline(1.0, color="k", lw=0.8)
    ax_ratio.axhline(1.15, color="tab:red", lw=0.8, ls="--", label="target 1.15×")
    ax_ratio.set_ylabel(f"median settling ÷ limit\n(capped at {cap:g}; failed = cap)")
    ax_ratio.set_ylim(0.8, cap + 0.1)
    ax_ratio.legend(ncol=4, fontsize=8, loc="upper left")
    width = 0.8 / (3 * len(seeds))
    for k, cond in enumerate(("nominal", "-20%", "+20%")):
        for i, s in enumerate(seeds):
            values = [_value(j["conditions"][cond]["methods"][f"rl_seed{s}"]["success_rate"])
                      for j in jobs]
            offset = (k * len(seeds) + i) * width - 0.4 + width / 2
            ax_ok.bar(x + offset, values, width,
                      color=("tab:red", "tab:blue", "tab:green")[k], alpha=0.5 + 0.4 * i,
                      label=f"RL {cond}" if i == 0 else None)
    ax_ok.axhline(0.98, color="k", lw=0.8, ls="--")
    ax_ok.set_ylabel("RL success rate")
    ax_ok.set_ylim(0, 1.05)
    ax_ok.legend(ncol=3, fontsize=8, loc="lower left")
    # The modes name a rig; the rest of its description is in the JSON and the table.
    ax_ok.set_xticks(x, [f"rig {j['index']}\n" + j["rig"].split("; ")[0].replace(" + ", "\n+ ")
                         for j in jobs], fontsize=7)
    fig.suptitle("feedvib policy over a family of axes (defaults, 50 moves each)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def markdown(summary: dict[str, Any]) -> str:
    """The per-rig table of :func:`summarise` as Markdown (better seed; worse in brackets)."""
    def pct(x: Any) -> str:
        return f"{100 * _value(x):.0f} %"

    def ratio(x: Any) -> str:
        v = _value(x)
        return "∞" if math.isinf(v) else f"{v:.2f}×"

    lines = ["| rig | RL settled | RL ÷ limit | best classical (÷ limit) | RL at ±20 %: settled, "
             "residual (best shaper's) | RL final error |",
             "|---|---|---|---|---|---|"]
    for r in summary["per_rig"]:
        b, w = r["best"], r["worst"]
        bar = r["best_classical_nominal"]
        bar_text = f"{bar['method']} ({ratio(bar['ratio_median'])})" if bar else "none"
        detuned = ", ".join(f"{c} {_value(b['residual_detuned_mm'][c]):.2f} mm "
                            f"({r['best_shaper_residual_detuned_mm'][c]:.2f})"
                            for c in b["residual_detuned_mm"])
        lines.append(
            f"| {r['index']}: {r['rig']} | {pct(b['success_nominal'])} "
            f"({pct(w['success_nominal'])}) | {ratio(b['ratio_nominal'])} "
            f"({ratio(w['ratio_nominal'])}) | {bar_text} | ≥ {pct(b['success_detuned_min'])}; "
            f"{detuned} | {_value(b['final_error_mean_mm']):.3f} mm |")
    return "\n".join(lines) + "\n"


def options() -> argparse.ArgumentParser:
    """The command line's options, named as :func:`run`'s keywords."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", default=None,
                        help="2 rigs, 1 seed, 60,000 steps: a smoke run of a few minutes")
    parser.add_argument("--rigs", help="comma-separated rig indices, e.g. --rigs 0,3")
    parser.add_argument("--seeds", type=int, help="training seeds per rig (default 2)")
    parser.add_argument("--workers", type=int, help="processes at once (default 2)")
    parser.add_argument("--set", dest="settings", metavar="'KEY=VALUE ...'",
                        help="training settings instead of the defaults, "
                             "e.g. --set 'feedforward=robust'")
    return parser


def run(quick: bool | None = None, rigs: str | None = None, seeds: int | None = None,
        workers: int | None = None, settings: str | None = None) -> dict[str, Any]:
    """Fit, train and evaluate on the family; each option falls back on its environment
    variable (module docstring), then on the full run.

    :param quick: 2 rigs, 1 seed, 60,000 steps, 20 moves per method: a smoke run.
    :param rigs: comma-separated rig indices, e.g. ``"0,3"``.
    :param seeds: training seeds per rig (seed 0, 1, ...).
    :param workers: processes running rigs at once.
    :param settings: ``"key=value ..."``, TrainConfig settings to compare against the defaults.
    """
    from feedvib.train.config import parse_settings

    if quick is None:
        quick = os.environ.get("FEEDVIB_FAMILY_QUICK") == "1"
    settings_changed = parse_settings(
        (settings if settings is not None else os.environ.get("FEEDVIB_BENCH_SET", "")).split())
    chosen = rigs if rigs is not None else os.environ.get("FEEDVIB_FAMILY_RIGS")
    indices = ([int(i) for i in chosen.split(",")] if chosen
               else list(range(2 if quick else N_RIGS)))
    if seeds is None:
        seeds = int(os.environ.get("FEEDVIB_FAMILY_SEEDS", 1 if quick else 2))
    training_seeds = tuple(range(seeds))
    steps = 60_000 if quick else None
    n_moves = 20 if quick else MOVES
    if workers is None:
        workers = int(os.environ.get("FEEDVIB_FAMILY_WORKERS", 2))
    RUNS.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(job, i, training_seeds, settings_changed, steps, n_moves)
                   for i in indices]
        jobs = [f.result() for f in futures]
    wall = time.perf_counter() - t0
    summary = summarise(jobs, training_seeds)
    figure = plot(jobs, training_seeds, RESULTS / "policy_family.png")
    (RESULTS / "policy_family.md").write_text(markdown(summary), encoding="utf-8")
    return {
        "quick": quick, "settings_changed": settings_changed, "seeds": list(training_seeds),
        "moves_per_method": n_moves, "wall_s": round(wall, 1), "figure": str(figure),
        "rigs": jobs, "summary": summary, "passed": all(summary["targets"].values()),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("policy_family")
