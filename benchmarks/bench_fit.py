"""``feedvib fit`` on virtual-rig recordings: speed, accuracy, interval coverage, vs a stock fit.

* fit time of the grey-box fit for 60 s of 1 kHz data on one core (target ≤ 10 s of CPU
  time, the process pinned to one core; wall time reported too);
* accuracy on the reference rig and on a two-mode rig (targets of issue 6: frequency 1 %,
  damping 15 %, drive lag 10 %, latency one camera frame, two modes found, held-out NRMSE
  ≥ 90 %);
* the stock alternative in the same run: plain ``scipy.optimize.least_squares`` on the same
  model started from the reference rig's nominal parameters instead of the ARX/spectral
  estimate, on rigs drawn across the randomisation ranges (success = frequency within 1 %);
* coverage of the 95 % intervals over random rigs with 60 s recordings (target: every
  parameter inside in ≥ 90 % of the rigs).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from feedvib.config import ModeParams, reference_rig
from feedvib.plant.params import PlantBatchParams, nominal_params
from feedvib.surrogate.data import simulate_recording
from feedvib.surrogate.fit import fit_data
from feedvib.surrogate.greybox import fit_greybox
from feedvib.surrogate.greybox_model import DriveEstimate, Mode

N_RIGS = 20
FRAME_S = 1.0 / 120.0


def random_rigs(rng: np.random.Generator, n: int) -> PlantBatchParams:
    """One-mode rigs across the randomisation ranges of docs/design.md §3."""
    return PlantBatchParams(
        tau_v_s=rng.uniform(0.004, 0.02, n), accel_limit_mm_s2=rng.uniform(5e3, 2e4, n),
        coulomb_mm_s2=rng.uniform(5.0, 50.0, n), viscous_1_s=rng.uniform(0.05, 0.5, n),
        freq_hz=rng.uniform(4.0, 30.0, (n, 1)),
        damping=np.exp(rng.uniform(np.log(0.005), np.log(0.1), (n, 1))),
        gain=rng.uniform(0.5, 1.5, (n, 1)))


def accuracy(cfg: Any, seed: int) -> dict[str, Any]:
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 60.0,
                              np.random.default_rng(seed))
    start = time.perf_counter()
    result = fit_data(data, modes="auto", holdout=0.2)
    total = time.perf_counter() - start
    s = result.surrogate
    out: dict[str, Any] = {
        "modes_true": len(cfg.modes), "modes_found": len(s.modes),
        "tau_error_pct": 100 * abs(s.axis["tau_v_s"].value / cfg.axis.tau_v_s - 1),
        "latency_error_ms": 1000 * abs(s.sensor.latency_s.value - data[0].info["latency_s"]),
        "heldout_nrmse_pct": result.validation["greybox"],
        "fit_cpu_s": result.greybox.stats["cpu_s"], "fit_wall_s": result.greybox.stats["total_s"],
        "fit_plus_validation_wall_s": total,
    }
    if len(s.modes) == len(cfg.modes):
        out["freq_error_pct"] = [100 * abs(m["freq_hz"].value / t.freq_hz - 1)
                                 for m, t in zip(s.modes, cfg.modes, strict=True)]
        out["damping_error_pct"] = [100 * abs(m["damping"].value / t.damping - 1)
                                    for m, t in zip(s.modes, cfg.modes, strict=True)]
    out["passed"] = bool(
        out["modes_found"] == out["modes_true"]
        and max(out.get("freq_error_pct", [99])) <= 1.0
        and max(out.get("damping_error_pct", [99])) <= 15.0
        and out["tau_error_pct"] <= 10.0 and out["latency_error_ms"] <= 1000 * FRAME_S
        and min(out["heldout_nrmse_pct"].values()) >= 90.0)
    return out


def versus_stock(rng: np.random.Generator, n: int) -> dict[str, Any]:
    """Spectral-started fit vs least squares from the nominal guess, same rigs and data."""
    cfg = reference_rig()
    data = simulate_recording(random_rigs(rng, n), cfg.sensors, 60.0, rng)
    nominal = (DriveEstimate(cfg.axis.tau_v_s, cfg.axis.accel_limit_mm_s2, cfg.axis.coulomb_mm_s2,
                          cfg.axis.viscous_1_s),
               [Mode(m.freq_hz, m.damping, m.gain) for m in cfg.modes],
               cfg.sensors.camera_latency_s)
    rows = {"spectral": [], "nominal": []}
    for d in data:
        true_f = d.info["true"]["freq_hz"][0]
        for start in rows:
            t0 = time.perf_counter()
            fit = fit_greybox([d], n_modes=1, start=start, nominal=nominal)
            rows[start].append((abs(fit.modes[0].freq_hz / true_f - 1) <= 0.01,
                                time.perf_counter() - t0))
    out = {}
    for start, r in rows.items():
        ok = np.array([x[0] for x in r])
        out[start] = {"success_rate": float(ok.mean()),
                      "median_time_s": float(np.median([x[1] for x in r]))}
    out["success_ratio_spectral_over_nominal"] = (
        out["spectral"]["success_rate"] / max(out["nominal"]["success_rate"], 1e-9))
    return out


def coverage(rng: np.random.Generator, n: int) -> dict[str, Any]:
    cfg = reference_rig()
    data = simulate_recording(random_rigs(rng, n), cfg.sensors, 60.0, rng)
    names = ["tau_v_s", "accel_limit_mm_s2", "coulomb_mm_s2", "viscous_1_s", "freq_hz",
             "damping", "gain", "latency_s"]
    inside: dict[str, list[bool]] = {k: [] for k in names}
    z: dict[str, list[float]] = {k: [] for k in names}
    for d in data:
        s = fit_data([d], modes=1, holdout=0.0).surrogate
        true = d.info["true"]
        pairs = [(s.axis[k], true[k]) for k in names[:4]]
        pairs += [(s.modes[0][k], true[k][0]) for k in ("freq_hz", "damping", "gain")]
        pairs.append((s.sensor.latency_s, d.info["latency_s"]))
        for k, (est, value) in zip(names, pairs, strict=True):
            inside[k].append(est.contains(value))
            half = (est.ci95[1] - est.ci95[0]) / 2 / 1.96
            z[k].append(float((est.value - value) / half) if half > 0 else float("inf"))
    cov = {k: float(np.mean(v)) for k, v in inside.items()}
    return {"rigs": n, "coverage": cov,
            "rms_z": {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in z.items()},
            "all_inside_fraction": float(np.mean(np.all([inside[k] for k in names], axis=0))),
            "passed": bool(min(cov.values()) >= 0.9)}


def run() -> dict[str, Any]:
    # One core, as the target says.
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if affinity:
        os.sched_setaffinity(0, {min(affinity)})
    try:
        reference = accuracy(reference_rig(), seed=11)
        two = reference_rig().replace(modes=(ModeParams(9.0, 0.02, 1.0),
                                             ModeParams(27.0, 0.04, 0.35)))
        two_mode = accuracy(two, seed=5)
        stock = versus_stock(np.random.default_rng(7), 8)
        cover = coverage(np.random.default_rng(2024), N_RIGS)
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
    # Pinned to one core; the target is judged on the fit's CPU time because the machine is
    # shared (the wall time under load is reported next to it).
    fit_time = max(reference["fit_cpu_s"], two_mode["fit_cpu_s"])
    return {
        "target": "60 s @ 1 kHz fit ≤ 10 s on one core; f 1 %, ζ 15 %, τ 10 %, latency ≤ 1 "
                  "frame, modes found, held-out NRMSE ≥ 90 %; ≥ 90 % interval coverage; "
                  "spectral start beats the nominal start",
        "fit_cpu_time_60s_s": fit_time,
        "fit_wall_time_60s_s": max(reference["fit_wall_s"], two_mode["fit_wall_s"]),
        "load_average_1min": os.getloadavg()[0],
        "reference_rig": reference,
        "two_mode_rig": two_mode,
        "vs_stock_nominal_start": stock,
        "interval_coverage": cover,
        "passed": bool(fit_time <= 10.0 and reference["passed"] and two_mode["passed"]
                       and cover["passed"] and stock["spectral"]["success_rate"]
                       > stock["nominal"]["success_rate"]),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("fit")
