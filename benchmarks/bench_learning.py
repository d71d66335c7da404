"""Learning: PPO-LSTM on the reference rig with the mode's frequency randomised 8–16 Hz.

One training run with the default :class:`~feedvib.train.config.TrainConfig`, evaluated periodically on validation moves (``eval.csv``: the learning
curve, and the choice of ``best_model.zip``). The chosen model is then tested on 200
held-out moves (other seed, so neither training nor model selection saw them) next to the
ZVD shaper designed for the centre of the range (12 Hz, the rig file's nominal mode) and
the time-optimal move planned on each move's true plant, all on the same moves and plants.

Target (issue 7): ≥ 95 % success on the 200 held-out moves and a median settling time no
worse than ZVD's (failed moves count as never settled).
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

import numpy as np

from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import planner_for
from feedvib.control.policies import make_policy
from feedvib.train.build import deployable_policy
from feedvib.train.callbacks import read_csv
from feedvib.train.config import TrainConfig, parse_settings, train_config_from_dict
from feedvib.train.evaluation import evaluate_policy_batch, steps_to_success
from feedvib.train.fast_recurrent import FastRecurrentPPO
from feedvib.train.ppo_lstm import train

TEST_MOVES = 200
TEST_SEED = 20_240_607
"""Seed of the held-out test moves (the validation moves use ``TrainConfig.eval_seed``)."""


def _finite(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None


RUN_DIR = Path(__file__).parent / "results" / "learning_run"
"""The training run is kept (plots, eval.csv, models) next to the results."""


def run() -> dict:
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    shutil.rmtree(RUN_DIR, ignore_errors=True)
    # FEEDVIB_BENCH_SET="key=value key=value": other TrainConfig settings, to compare.
    overrides = parse_settings(os.environ.get("FEEDVIB_BENCH_SET", "").split())
    config = train_config_from_dict({**TrainConfig(run_dir=str(RUN_DIR)).to_dict(),
                                     **overrides})
    start = time.perf_counter()
    result = train(config, rig=rig, progress=False)
    train_s = time.perf_counter() - start
    curve = read_csv(RUN_DIR / "eval.csv")
    model = FastRecurrentPPO.load(RUN_DIR / "best_model.zip", device="cpu")
    # A residual policy (the default) runs with its plans, each held-out move's own.
    planner = planner_for(rig, config.to_dict())
    test = evaluate_policy_batch(deployable_policy(model, TEST_MOVES, planner), rig,
                                 TEST_MOVES, TEST_SEED)
    zvd = evaluate_policy_batch(make_policy("zvd", reference_rig()), rig, TEST_MOVES, TEST_SEED)
    unshaped = evaluate_policy_batch(make_policy("unshaped", reference_rig()), rig, TEST_MOVES,
                                     TEST_SEED)
    steps = curve["steps"]
    return {
        "rig": "reference, freq_hz 8-16 (uniform), damping 0.02",
        "settings_changed": overrides,
        "run_dir": str(RUN_DIR),
        "train_steps": result.steps,
        "train_wall_s": round(train_s, 1),
        "train_steps_per_s": round(result.steps_per_s, 1),
        "learning_curve": {"steps": steps.tolist(),
                           "success_rate": curve["success_rate"].tolist(),
                           "mean_settling_s": [_finite(x) for x in curve["mean_settling_s"]]},
        "steps_to_50pct_success": steps_to_success(steps, curve["success_rate"], 0.5),
        "steps_to_90pct_success": steps_to_success(steps, curve["success_rate"], 0.9),
        "test_moves": TEST_MOVES,
        "policy_success_rate": test.success_rate,
        "policy_median_settling_s": _finite(test.median_settling_s),
        "policy_mean_settling_s": _finite(test.mean_settling_s),
        "policy_residual_mean_mm": _finite(test.residual_mean_mm),
        "zvd_12hz_residual_mean_mm": _finite(zvd.residual_mean_mm),
        "unshaped_residual_mean_mm": _finite(unshaped.residual_mean_mm),
        "policy_residual_below_unshaped": _finite(1 - test.residual_mean_mm
                                                  / unshaped.residual_mean_mm),
        "zvd_12hz_success_rate": zvd.success_rate,
        "zvd_12hz_median_settling_s": _finite(zvd.median_settling_s),
        "zvd_12hz_mean_settling_s": _finite(zvd.mean_settling_s),
        "settling_ratio_policy_to_zvd": _finite(test.median_settling_s / zvd.median_settling_s)
        if math.isfinite(zvd.median_settling_s) else None,
        "policy_settling_p10_p50_p90_s": [_finite(x) for x in np.nanpercentile(
            np.array(test.settling_s), [10, 50, 90])] if test.success_rate > 0 else None,
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "target": ">= 95 % success and median settling <= ZVD (12 Hz) on 200 held-out moves",
        "passed": bool(test.success_rate >= 0.95
                       and test.median_settling_s <= zvd.median_settling_s),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("learning")
