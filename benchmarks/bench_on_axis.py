"""``feedvib train --ads`` on an axis unlike its model: how much axis time closes the gap?

As a user would, on the embedded virtual rig:

1. the **model**: the surrogate fitted from a 60 s simulated recording of random moves on the
   reference rig (12 Hz), and the default policy trained on it (``TrainConfig`` defaults,
   ``FEEDVIB_ONAXIS_STEPS`` steps);
2. the **axis**: the virtual PLC over real ADS on loopback, in real time, serving a plant
   deliberately unlike that model — the first mode 20 % lower (9.6 Hz) and a second mode at
   31 Hz (ζ 0.02, participation 0.3) that the fit was never shown;
3. ``train --ads`` rounds (:func:`feedvib.onaxis.rounds.train_on_axis`): each round a stint
   of seeded moves on the axis (also the evaluation), a refit from every stint so far, and
   training in simulation from the last policy; the settling ratio is to the optimal move
   solved on the true plant (simulated, no axis time).

The result: axis minutes against success and settling ratio per round, and the axis minutes
after which the policy first met the issue's target (≥ 98 % success and ≤ 1.15× the optimal
move), against the paper's 12 hours on the machine. ``passed`` says whether that happened
within 20 axis minutes.

Environment overrides: ``FEEDVIB_ONAXIS_QUICK=1`` (a shortened run: 150k initial steps, two
rounds of 6 moves and 60k steps), ``FEEDVIB_ONAXIS_ROUNDS``, ``FEEDVIB_ONAXIS_MOVES``,
``FEEDVIB_ONAXIS_ROUND_STEPS``, ``FEEDVIB_ONAXIS_STEPS``, ``FEEDVIB_ONAXIS_SET="key=value ..."``
(training settings of the rounds, over the initial policy's: ``train --ads --set``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.config import ModeParams, RandomizeParams, RigConfig, reference_rig

RESULTS = Path(__file__).parent / "results"
RUNS = RESULTS / "on_axis_runs"
TARGET_SUCCESS = 0.98
TARGET_RATIO = 1.15
BUDGET_MIN = 20.0
PLC_RT_PRIORITY = 30


def true_axis(model: RigConfig) -> RigConfig:
    """The axis the PLC serves: the first mode 20 % low, a second mode the fit never saw."""
    first = dataclasses.replace(model.modes[0], freq_hz=0.8 * model.modes[0].freq_hz)
    second = ModeParams(freq_hz=31.0, damping=0.02, gain=0.3)
    return model.replace(modes=(first, second))


def fit_model(reference: RigConfig, path: Path) -> RigConfig:
    """The surrogate of 60 s of simulated moves on the reference rig (saved to ``path``)."""
    from feedvib.plant.params import nominal_params
    from feedvib.surrogate.data import simulate_recording
    from feedvib.surrogate.fit import fit_data

    rng = np.random.default_rng(2026)
    data = simulate_recording(nominal_params(reference, 1), reference.sensors, 60.0, rng,
                              limits=reference.limits)
    surrogate = fit_data(data, modes="auto", holdout=0.2).surrogate
    surrogate.save(path, force=True)
    return surrogate.to_rig_config(reference.replace(randomize=RandomizeParams()))


def _env_int(name: str, default: int) -> int:
    return int(os.environ.get(name, default))


def run() -> dict[str, Any]:
    from feedvib.onaxis.options import OnAxisOptions
    from feedvib.onaxis.rounds import train_on_axis
    from feedvib.plant.params import nominal_params
    from feedvib.rig.plc import VirtualPlc
    from feedvib.train.config import TrainConfig, parse_settings
    from feedvib.train.ppo_lstm import train

    quick = os.environ.get("FEEDVIB_ONAXIS_QUICK") == "1"
    init_steps = _env_int("FEEDVIB_ONAXIS_STEPS", 150_000 if quick else 600_000)
    rounds = _env_int("FEEDVIB_ONAXIS_ROUNDS", 2 if quick else 4)
    moves = _env_int("FEEDVIB_ONAXIS_MOVES", 6 if quick else 10)
    round_steps = _env_int("FEEDVIB_ONAXIS_ROUND_STEPS", 60_000 if quick else 150_000)
    round_settings = parse_settings(os.environ.get("FEEDVIB_ONAXIS_SET", "").split())
    shutil.rmtree(RUNS, ignore_errors=True)
    RUNS.mkdir(parents=True)

    reference = reference_rig()
    ads = dataclasses.replace(reference.ads, deflection_source="MAIN.fDeflection")
    # The slack watchdog of the ADS tests: a shared machine's stall past 100 ms would end a
    # stint as a lost link; the loop is measured here, not the machine's scheduling.
    reference = reference.replace(ads=ads, limits=dataclasses.replace(reference.limits,
                                                                      watchdog_s=0.3))
    t0 = time.perf_counter()
    model = fit_model(reference, RUNS / "surrogate.json")
    init = RUNS / "init"
    config = TrainConfig(run_dir=str(init), surrogate_path=str(RUNS / "surrogate.json"),
                         total_steps=init_steps, seed=0)
    initial = train(config, rig=reference, progress=False)
    init_s = time.perf_counter() - t0
    truth = true_axis(reference)
    truth_params = nominal_params(truth, 1, n_modes=2)
    started = time.perf_counter()
    with VirtualPlc(reference, port=0, params=truth_params, rt_priority=PLC_RT_PRIORITY) as plc:
        options = OnAxisOptions(rig=plc.client_config(), init=init, output=RUNS / "on-axis",
                                rounds=rounds, moves_per_round=moves,
                                steps_per_round=round_steps, seed=7, truth=truth,
                                minutes=BUDGET_MIN, settings=round_settings)
        result = train_on_axis(options)
    loop_s = time.perf_counter() - started
    rows = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in r.items()} for r in result.rows]
    reached = next((r for r in rows if (r["success_rate"] or 0) >= TARGET_SUCCESS
                    and r["settling_ratio_to_limit"] is not None
                    and r["settling_ratio_to_limit"] <= TARGET_RATIO), None)
    shutil.copy(RUNS / "on-axis" / "rounds.png", RESULTS / "on_axis.png")
    return {
        "quick": quick,
        "model": {"modes_hz": [m.freq_hz for m in model.modes], "initial_train_steps":
                  initial.steps, "initial_sim_success": initial.success_rate},
        "truth": {"modes_hz": [m.freq_hz for m in truth.modes],
                  "gains": [m.gain for m in truth.modes]},
        "settings": {"rounds": rounds, "moves_per_round": moves, "steps_per_round": round_steps,
                     "budget_min": BUDGET_MIN, "round_settings": round_settings},
        "rounds": [{"round": r["round"], "axis_min": r["axis_total_s"] / 60.0,
                    "success_rate": r["success_rate"],
                    "settling_median_s": r["settling_median_s"],
                    "settling_ratio_to_limit": r["settling_ratio_to_limit"],
                    "fitted_freq_hz": r["fitted_freq_hz"], "faults": r["faults"]}
                   for r in rows],
        "surrogate_only": {"success_rate": rows[0]["success_rate"],
                           "settling_ratio_to_limit": rows[0]["settling_ratio_to_limit"]},
        "target": {"success": TARGET_SUCCESS, "ratio": TARGET_RATIO},
        "target_reached_at_axis_min": reached["axis_total_s"] / 60.0 if reached else None,
        "paper_axis_min": 12 * 60,
        "stopped": result.stopped,
        "setup_s": round(init_s, 1), "loop_wall_s": round(loop_s, 1),
        "passed": reached is not None and reached["axis_total_s"] / 60.0 <= BUDGET_MIN,
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("on_axis")
