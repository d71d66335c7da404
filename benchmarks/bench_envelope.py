"""The safety envelope under random command sequences: how far past a soft limit, how close.

For every drive of a grid (first- and second-order velocity loops, τ 4–12 ms, loop damping
0.71 and 1, acceleration limits 5,000 and 20,000 mm/s²) and both reaction times the envelope
runs at (feedvib's 20 ms control step and the PLC's 1 ms cycle), a batch of rigs starts
anywhere in the stroke and plays random requests through :func:`feedvib.safety.clamp_velocity`
(requests anywhere up to ±1,000 mm/s, ±the velocity limit, a crawl, 0, NaN/±inf; some rigs
change them every step, some rarely). Per drive: the worst excursion past a soft limit (µm; negative: the
closest any rig came), for the envelope and, as the stock alternative, the one feedvib had
until 2026-12-24 (``v²/(2·0.8a) + v·T = d − v₀·(τ + τ_a)``: no catch-up, no acceleration).
Also the cost of one clamp, new ÷ old, scalar and batched.

``passed``: the envelope never leaves the soft limits by more than round-off (1 nm).

Options (``python -m benchmarks.bench_envelope --help``): ``--rigs 1000`` per drive,
``--steps 150`` control steps. About a minute at the defaults on one core.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import timeit
from typing import Any

import numpy as np

from benchmarks.run import whole_number
from feedvib.config import RigConfig, reference_rig
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.params import nominal_params
from feedvib.safety import BRAKING_MARGIN, Braking, clamp_velocity

TAUS_S = (0.004, 0.006, 0.008, 0.012)
ACCELS_MM_S2 = (5_000.0, 20_000.0)
LOOPS = (("first order", None), ("second order, ζ 1", 1.0), ("second order, ζ 0.71", 0.71))
REACTIONS = (("control step", 20), ("PLC cycle", 1))
INSIDE_MM = 1e-6


def earlier_clamp(cmd: np.ndarray, position_mm: np.ndarray, cfg: RigConfig, reaction_s: float,
                  velocity_mm_s: np.ndarray) -> np.ndarray:
    """The envelope before 2026-12-24, for comparison: the lag on the velocity only."""
    axis, lim = cfg.axis, cfg.limits
    a = BRAKING_MARGIN * axis.accel_limit_mm_s2
    lag = axis.tau_v_s + axis.tau_accel_s

    def speed(distance: np.ndarray, toward: np.ndarray) -> np.ndarray:
        room = np.maximum(distance - np.maximum(toward, 0.0) * lag, 0.0)
        return a * (np.sqrt(reaction_s**2 + 2.0 * room / a) - reaction_s)

    cmd = np.where(np.isfinite(cmd), cmd, 0.0)
    up = np.minimum(speed(lim.soft_max_mm - position_mm, velocity_mm_s), lim.velocity_mm_s)
    down = np.minimum(speed(position_mm - lim.soft_min_mm, -velocity_mm_s), lim.velocity_mm_s)
    return np.maximum(np.minimum(cmd, up), -down)


def drive(tau_v_s: float, zeta_v: float | None, accel_mm_s2: float) -> RigConfig:
    """The reference rig with another velocity loop: first order (``zeta_v`` None) or second
    order of damping ``zeta_v`` (τ_a = τ/(4ζ²), a hair under so that ζ 0.71 validates)."""
    base = reference_rig()
    tau_a = 0.0 if zeta_v is None else tau_v_s / (4 * zeta_v**2) * (1 - 1e-9)
    axis = dataclasses.replace(base.axis, tau_v_s=tau_v_s, tau_accel_s=tau_a,
                               accel_limit_mm_s2=accel_mm_s2)
    return base.replace(axis=axis).validate()


def worst_excursion_mm(cfg: RigConfig, cycles_per_step: int, n_rigs: int, n_steps: int,
                       seed: int, earlier: bool = False, acceleration_known: bool = True
                       ) -> float:
    """The furthest any rig got past a soft limit (negative: the closest it came), mm.

    Each rig starts anywhere and every control step keeps or changes its request (to anything
    up to ±1,000 mm/s, ±the velocity limit, a crawl, 0, or NaN/±inf), some rigs often, some
    rarely; the envelope re-clamps every ``cycles_per_step`` PLC cycles.

    :param earlier: play the envelope before 2026-12-24 (:func:`earlier_clamp`) instead.
    :param acceleration_known: pass the drive's acceleration; False passes None (unmeasured,
        as :class:`~feedvib.ads.safety.SafeAxis` without a sample buffer).
    """
    rng = np.random.default_rng(seed)
    lim = cfg.limits
    plant = BatchPlant.from_config(cfg, nominal_params(cfg, n_rigs),
                                   cycles_per_step=cycles_per_step)
    reaction_s = cycles_per_step * cfg.timing.plc_cycle_s
    braking = Braking.of_axis(cfg.axis, reaction_s)
    plant.reset(rng.uniform(lim.soft_min_mm, lim.soft_max_mm, n_rigs))
    change_rate = rng.choice([0.05, 0.3, 0.8], n_rigs)
    special = np.array([400.0, -400.0, 20.0, -20.0, 0.0, np.nan, np.inf, -np.inf])
    request = rng.uniform(-400.0, 400.0, n_rigs)
    worst = -math.inf
    for _ in range(n_steps):
        new = np.where(rng.random(n_rigs) < 0.5, rng.uniform(-1e3, 1e3, n_rigs),
                       rng.choice(special, n_rigs))
        request = np.where(rng.random(n_rigs) < change_rate, new, request)
        for _ in range(cfg.timing.cycles_per_step // cycles_per_step):
            if earlier:
                cmd = earlier_clamp(request, plant.position_mm, cfg, reaction_s,
                                    plant.velocity_mm_s)
            else:
                acceleration = plant.loop_acceleration_mm_s2 if acceleration_known else None
                cmd = clamp_velocity(request, plant.position_mm, lim, braking,
                                     plant.velocity_mm_s, acceleration)
            plant.step(cmd)
            worst = max(worst, float(np.maximum(plant.position_mm - lim.soft_max_mm,
                                                lim.soft_min_mm - plant.position_mm).max()))
    return worst


def clamp_cost_ratios() -> dict[str, float]:
    """Time of one clamp, this envelope ÷ the earlier one, for one rig and for 64."""
    cfg = reference_rig()
    braking = Braking.of_axis(cfg.axis, cfg.timing.control_step_s)
    lim = cfg.limits
    n = 20_000
    ratios = {}
    for name, x, v in (("one_rig", np.array([493.0]), np.array([150.0])),
                       ("64_rigs", np.linspace(6.0, 494.0, 64), np.linspace(-400.0, 400.0, 64))):
        new = timeit.timeit(lambda x=x, v=v: clamp_velocity(v, x, lim, braking, v, 0.0),
                            number=n)
        old = timeit.timeit(lambda x=x, v=v: earlier_clamp(v, x, cfg, 0.02, v), number=n)
        ratios[f"{name}_new_over_earlier"] = round(new / old, 3)
    return ratios


def options() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rigs", dest="n_rigs", type=whole_number(3),
                        help="rigs per drive (1000)")
    parser.add_argument("--steps", dest="n_steps", type=whole_number(3),
                        help="control steps (150; a third of them at the PLC's cycle)")
    return parser


def run(n_rigs: int = 1000, n_steps: int = 150) -> dict[str, Any]:
    drives = []
    for reaction, cycles in REACTIONS:
        steps = n_steps if cycles > 1 else n_steps // 3
        for loop, zeta in LOOPS:
            for tau in TAUS_S:
                for accel in ACCELS_MM_S2:
                    cfg = drive(tau, zeta, accel)
                    now = worst_excursion_mm(cfg, cycles, n_rigs, steps, seed=1)
                    before = worst_excursion_mm(cfg, cycles, n_rigs, steps, seed=1,
                                                earlier=True)
                    drives.append({"reaction": reaction, "loop": loop, "tau_v_ms": tau * 1e3,
                                   "accel_mm_s2": accel, "worst_um": round(now * 1e3, 3),
                                   "earlier_worst_um": round(before * 1e3, 3)})
                    print(f"{reaction:12} {loop:22} τ {tau * 1e3:4.0f} ms a {accel:7.0f}: "
                          f"{now * 1e3:9.3f} µm (earlier {before * 1e3:9.3f} µm)", flush=True)
    worst = max(d["worst_um"] for d in drives)
    return {
        "drives": drives,
        "worst_um": worst,
        "earlier_worst_um": max(d["earlier_worst_um"] for d in drives),
        "closest_um_range": [min(d["worst_um"] for d in drives), worst],
        "clamp_cost": clamp_cost_ratios(),
        "target": "never more than 1 nm past a soft limit",
        "passed": worst <= INSIDE_MM * 1e3,
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("envelope")
