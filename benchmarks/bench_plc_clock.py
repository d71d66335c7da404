"""Open-loop moves against a PLC whose clock is not the PC's: where do they end?

A chain of seeded ZV and ZVD moves (20–400 mm on the reference rig, each followed by a second
at rest) is played through :class:`~feedvib.ads.loop.ControlLoop` on the simulated PLC with the
command cycle, once with the clocks in step and then, per seed, with the PLC's clock off the
PC's as on a real session:

- its clock runs up to ±50 ppm fast or slow (two crystals);
- its task pauses, like the virtual PLC's on a loaded host, every 7 s on average (the demo's
  51–66 stalls in 7 minutes of evaluation) for 11–60 cycles each.

Per move: how far its travel (end less start) lies from the same commands' travel with the
clocks in step, for the loop that keeps the PLC's time and, as the stock alternative, the
loop paced by the PC's clock alone (``keep_plc_time=False``: the loop until 2026-12-24, with
today's command schedule, which already keeps the grid through pauses of up to half a step).

``passed``: on the PLC's time every move travels as far as in step, to 1 µm (the encoder's
resolution).

Options (``python -m benchmarks.bench_plc_clock --help``): ``--seeds 6``, ``--moves 30``.
About two minutes at the defaults.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from benchmarks.run import whole_number
from feedvib.ads import ControlLoop, SafeAxis, SimAxis
from feedvib.ads.sim_axis import DriftingPlcClock
from feedvib.config import reference_rig
from feedvib.control.policies import make_policy
from feedvib.evaluate.records import plan_moves

METHODS = ("zv", "zvd")
REST_S = 1.0
"""At rest after each move before its end is read (the axis and the shaped ringing calm)."""
MEAN_PAUSE_INTERVAL_S = 7.0
PAUSE_CYCLES = (11, 60)
DRIFT_PPM = 50.0
WITHIN_MM = 1e-3


def _commands(method: str, n_moves: int, seed: int) -> tuple[np.ndarray, list[int], float]:
    """The chained commands of ``n_moves`` seeded moves, the step after each move's rest, and
    the first move's start."""
    cfg = reference_rig()
    policy = make_policy(method, cfg)
    step_s = cfg.timing.control_step_s
    rest = np.zeros(round(REST_S / step_s))
    parts, ends = [], []
    moves = plan_moves(cfg, n_moves, seed)
    for move in moves:
        parts += [np.asarray(policy.plan(move.distance_mm), dtype=float), rest]
        ends.append(sum(len(p) for p in parts))
    return np.concatenate(parts), ends, moves[0].start_mm


def ends_mm(commands: np.ndarray, ends: list[int], start_mm: float,
            clock_kwargs: dict[str, Any] | None, keep_plc_time: bool = True
            ) -> tuple[np.ndarray, dict[str, int]]:
    """Where each move of the chain ended (the position read at the end of its rest) and the
    loop's and the PLC's counts, with the PLC's clock as ``clock_kwargs`` says (None: the
    PC's)."""
    cfg = reference_rig()
    sim = SimAxis(cfg, position_mm=start_mm)
    clock = sim.clock if clock_kwargs is None else DriftingPlcClock(sim, **clock_kwargs)
    positions = np.zeros(len(commands))

    def callback(state: Any, k: int) -> float:
        if k:
            positions[k - 1] = state.position_mm
        return float(commands[k]) if k < len(commands) else 0.0

    with SafeAxis(sim, cfg) as safe:
        safe.enable()
        stats = ControlLoop(safe, callback, cfg.timing.control_step_s, clock=clock,
                            keep_plc_time=keep_plc_time).run(steps=len(commands) + 1)
    counts = {"retimed_steps": stats.retimed_steps, "plc_waits": stats.plc_waits,
              "new_anchors": sim.schedule.anchors - 1 if sim.schedule is not None else 0,
              "commands_off_grid_cycles": sim.program.command_slip_cycles}
    return positions[np.array(ends) - 1], counts


def disturbance(seed: int, duration_s: float) -> dict[str, Any]:
    """A seeded clock drift and the PLC task's pauses over ``duration_s`` of PC time."""
    rng = np.random.default_rng(seed)
    rate = 1.0 + rng.uniform(-DRIFT_PPM, DRIFT_PPM) * 1e-6
    times = np.cumsum(rng.exponential(MEAN_PAUSE_INTERVAL_S, size=int(duration_s) + 1))
    times = times[times < duration_s]
    cycles = rng.integers(PAUSE_CYCLES[0], PAUSE_CYCLES[1] + 1, size=len(times))
    return {"rate": rate,
            "pauses": tuple((float(t), int(c)) for t, c in zip(times, cycles, strict=True))}


def options() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", dest="n_seeds", type=whole_number(1),
                        help="disturbances drawn (6)")
    parser.add_argument("--moves", dest="n_moves", type=whole_number(1),
                        help="moves per chain (30)")
    return parser


def run(n_seeds: int = 6, n_moves: int = 30) -> dict[str, Any]:
    rows = []
    step_s = reference_rig().timing.control_step_s
    for method in METHODS:
        commands, ends, start_mm = _commands(method, n_moves, seed=0)
        in_step, _ = ends_mm(commands, ends, start_mm, None)
        for seed in range(n_seeds):
            drawn = disturbance(seed, 1.1 * len(commands) * step_s)
            row: dict[str, Any] = {"method": method, "seed": seed,
                                   "drift_ppm": round((drawn["rate"] - 1.0) * 1e6, 1),
                                   "pauses": len(drawn["pauses"]),
                                   "paused_cycles": sum(c for _, c in drawn["pauses"])}
            for name, keep in (("plc_time", True), ("pc_clock", False)):
                ended, counts = ends_mm(commands, ends, start_mm, drawn, keep)
                # Each move's own travel: an error carries into every later move's end.
                off = np.abs(np.diff(ended, prepend=start_mm) - np.diff(in_step, prepend=start_mm))
                row[name] = {"worst_mm": round(float(off.max()), 4),
                             "mean_mm": round(float(off.mean()), 4),
                             "moves_off": int(np.count_nonzero(off > WITHIN_MM)), **counts}
            rows.append(row)
            print(f"{method:4} seed {seed}: {row['pauses']:2d} pauses "
                  f"({row['paused_cycles']} cycles), {row['drift_ppm']:+6.1f} ppm: "
                  f"PLC time worst {row['plc_time']['worst_mm']:.4f} mm, PC clock worst "
                  f"{row['pc_clock']['worst_mm']:.3f} mm "
                  f"({row['pc_clock']['moves_off']} of {n_moves} moves off)", flush=True)
    worst = max(r["plc_time"]["worst_mm"] for r in rows)
    return {
        "rows": rows,
        "moves_per_chain": n_moves,
        "plc_time_worst_mm": worst,
        "pc_clock_worst_mm": max(r["pc_clock"]["worst_mm"] for r in rows),
        "pc_clock_moves_off": sum(r["pc_clock"]["moves_off"] for r in rows),
        "plc_time_moves_off": sum(r["plc_time"]["moves_off"] for r in rows),
        "moves": len(rows) * n_moves,
        "target": "every move travels as far as with the clocks in step, to 1 µm",
        "passed": worst <= WITHIN_MM,
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("plc_clock")
