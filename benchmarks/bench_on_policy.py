"""On-policy updates on the axis, simulated: how much axis time does PPO itself need?

``feedvib train --ads`` spends axis time on data for a refit (record → fit → train in rounds,
``bench_on_axis``). The other way the issue names is the paper's: PPO's own updates from
episodes run on the axis. Its cost in axis time does not depend on the PLC's real time, so it
is measured here on the same simulated plant the virtual PLC serves in ``bench_on_axis``:

1. the **model** and the **initial policy**: exactly ``bench_on_axis``'s (the surrogate of a
   60 s recording on the reference rig, 12 Hz; the default policy trained on it);
2. the **axis**: ``bench_on_axis.true_axis`` — the first mode 20 % low, a second mode at 31 Hz
   the fit never saw — one plant, no randomisation, with its sensor noise;
3. **on-policy learning**: PPO-LSTM continues from the initial policy's weights and settings
   on the axis's plant (the plan stays the model's, :func:`~feedvib.train.ppo_lstm.train`'s
   ``plan_rig``), with ``n_envs`` episodes per update; after every update a deterministic
   evaluation of the rounds' 10 seeded moves (the same moves each time), with their ratio to
   the optimal move solved on the true plant.

Two exploration settings: the initial policy's own (``init_settings``: log σ where its
training ended, −4.5), and ``quiet`` (log σ −7, σ ≈ 0.4 mm/s), the largest white velocity
noise under which most training moves on the family's lightly damped axes still settle.

Axis time counts every training and evaluation episode at the control period (150 steps of
20 ms = 3 s each); positioning between moves is not counted, so the figures are a lower
bound (on the virtual PLC the rounds' stints spend about a third more). The result: axis
minutes against success and ratio, the first axis minute at the target (≥ 98 %, ≤ 1.15×),
next to ``bench_on_axis``'s rounds when its result file is there.

Environment overrides: ``FEEDVIB_ONPOLICY_QUICK=1`` (150k initial steps, 2 updates),
``FEEDVIB_ONPOLICY_AXIS_MIN`` (axis-minute budget, default 60), ``FEEDVIB_ONPOLICY_ENVS``
(episodes per update, default 8), ``FEEDVIB_ONPOLICY_STEPS`` (initial policy's steps).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from benchmarks.bench_on_axis import TARGET_RATIO, TARGET_SUCCESS, fit_model, true_axis
from feedvib.config import RandomizeParams, RigConfig, reference_rig

RESULTS = Path(__file__).parent / "results"
RUNS = RESULTS / "on_policy_runs"
MOVES = 10
MOVE_SEED = 7
"""The seed of the first stint of ``bench_on_axis``'s rounds: the same 10 moves."""
VARIANTS = {"inherited": {}, "quiet": {"log_std_init": -7.0, "log_std_final": -7.5}}
"""Exploration settings over the initial policy's, per variant."""


class AxisEvaluation(BaseCallback):
    """After every rollout (one PPO update), the moves on the axis, deterministically.

    :param truth: the axis's rig (its nominal plant is the one plant).
    :param plan_rig: the model the plan is solved on.
    :param settings: the run's training settings (the plan's kind and detune).
    :param n_envs: episodes per rollout, to count axis time.
    """

    def __init__(self, truth: RigConfig, plan_rig: RigConfig, settings: dict[str, Any],
                 n_envs: int) -> None:
        super().__init__()
        from feedvib.control.feedforward import planner_for
        from feedvib.evaluate.records import plan_moves
        from feedvib.onaxis.stint import limit_settling_s
        from feedvib.plant.params import nominal_params

        self.truth, self.n_envs = truth, n_envs
        moves = plan_moves(truth, MOVES, MOVE_SEED)
        self.start = np.array([m.start_mm for m in moves])
        self.target = np.array([m.target_mm for m in moves])
        self.params = nominal_params(truth, MOVES, n_modes=len(truth.modes))
        self.planner = planner_for(plan_rig, settings)
        # The rounds' own denominator (bench_on_axis), so the two benches' ratios compare.
        self.limit_s = limit_settling_s(truth, MOVES, MOVE_SEED)
        self.episode_s = truth.task.horizon_steps * truth.timing.control_step_s
        self.rows: list[dict[str, Any]] = []
        self.evaluations = 0

    def measure(self) -> dict[str, Any]:
        """The moves with the current model; appends and returns the row."""
        from feedvib.evaluate.batch import run_moves
        from feedvib.train.build import deployable_policy

        metrics = run_moves(deployable_policy(self.model, MOVES, self.planner), self.truth,
                            self.start, self.target, self.params, seed=self.evaluations)
        self.evaluations += 1
        settle = np.array([m.settling_time_s if m.success else math.inf for m in metrics])
        episodes = self.num_timesteps / self.truth.task.horizon_steps + self.evaluations * MOVES
        row = {"train_steps": int(self.num_timesteps),
               "axis_min": round(episodes * self.episode_s / 60.0, 2),
               "success_rate": float(np.mean([m.success for m in metrics])),
               "ratio_median": _finite(float(np.median(settle) / self.limit_s)),
               "final_error_abs_mean_mm": float(np.mean([abs(m.final_error_mm)
                                                         for m in metrics]))}
        self.rows.append(row)
        print(f"  {row['axis_min']:6.1f} axis min: {100 * row['success_rate']:.0f} % at "
              f"{row['ratio_median']}× the limit", flush=True)
        return row

    def _on_training_start(self) -> None:
        self.measure()

    def _on_rollout_end(self) -> None:
        self.measure()

    def _on_step(self) -> bool:
        return True


def _finite(x: float) -> float | str:
    return round(x, 4) if math.isfinite(x) else "inf"


def _ratio(row: dict[str, Any]) -> float:
    return math.inf if row["ratio_median"] == "inf" else float(row["ratio_median"])


def on_axis_plant(truth: RigConfig) -> RigConfig:
    """The axis as a training rig: its one plant, nothing randomised."""
    return truth.replace(randomize=RandomizeParams())


def run() -> dict[str, Any]:
    from feedvib.policy_file import load_policy
    from feedvib.train.config import TrainConfig, train_config_from_dict
    from feedvib.train.ppo_lstm import init_settings, train

    quick = os.environ.get("FEEDVIB_ONPOLICY_QUICK") == "1"
    init_steps = int(os.environ.get("FEEDVIB_ONPOLICY_STEPS", 150_000 if quick else 600_000))
    n_envs = int(os.environ.get("FEEDVIB_ONPOLICY_ENVS", 8))
    budget_min = float(os.environ.get("FEEDVIB_ONPOLICY_AXIS_MIN", 2.0 if quick else 60.0))
    shutil.rmtree(RUNS, ignore_errors=True)
    RUNS.mkdir(parents=True)

    reference = reference_rig()
    model = fit_model(reference, RUNS / "surrogate.json")
    init = RUNS / "init"
    t0 = time.perf_counter()
    train(TrainConfig(run_dir=str(init), surrogate_path=str(RUNS / "surrogate.json"),
                      total_steps=init_steps, seed=0), rig=reference, progress=False)
    init_s = time.perf_counter() - t0
    truth = true_axis(reference)
    horizon = truth.task.horizon_steps
    episode_s = horizon * truth.timing.control_step_s
    steps = int(budget_min * 60.0 / episode_s) * horizon
    base = init_settings(load_policy(init / "best_policy.json").meta)
    curves: dict[str, Any] = {}
    learn_s = 0.0
    for name, overrides in VARIANTS.items():
        print(f"- on-policy, {name} exploration", flush=True)
        fields = {**base, **overrides}
        fields.update(run_dir=str(RUNS / name), surrogate_path=None, rig_path=None, seed=7,
                      total_steps=steps, n_envs=n_envs, n_steps=horizon,
                      batch_size=min(fields.get("batch_size", 1200), n_envs * horizon),
                      mode_freq_margin=0.0, nominal_share=1.0, eval_every_steps=10 * steps,
                      eval_episodes=MOVES, checkpoint_every_steps=10 * steps)
        config = train_config_from_dict(fields)
        evaluation = AxisEvaluation(truth, model, config.to_dict(), n_envs)
        t1 = time.perf_counter()
        train(config, rig=on_axis_plant(truth), progress=False, callbacks=[evaluation],
              init=init / "best_policy.json", plan_rig=model)
        learn_s += time.perf_counter() - t1
        rows = evaluation.rows
        reached = next((r for r in rows if r["success_rate"] >= TARGET_SUCCESS
                        and _ratio(r) <= TARGET_RATIO), None)
        curves[name] = {
            "exploration": overrides or "the initial policy's",
            "curve": rows,
            "best": min(rows, key=lambda r: (-r["success_rate"], _ratio(r))),
            "after_the_first_update": rows[1] if len(rows) > 1 else None,
            "last": rows[-1],
            "target_reached_at_axis_min": reached["axis_min"] if reached else None,
        }
    rounds_file = RESULTS / "on_axis.json"
    rounds = json.loads(rounds_file.read_text()).get("rounds") \
        if rounds_file.is_file() else None
    plot(curves, rounds, RESULTS / "on_policy.png")
    first = next(iter(curves.values()))["curve"][0]
    return {
        "quick": quick,
        "model_modes_hz": [m.freq_hz for m in model.modes],
        "truth_modes_hz": [m.freq_hz for m in truth.modes],
        "settings": {"initial_steps": init_steps, "episodes_per_update": n_envs,
                     "axis_min_budget": budget_min, "moves_per_evaluation": MOVES},
        "surrogate_only": first,
        "variants": curves,
        "target": {"success": TARGET_SUCCESS, "ratio": TARGET_RATIO},
        "rounds_of_train_ads": rounds,
        "setup_s": round(init_s, 1), "learn_wall_s": round(learn_s, 1),
    }


def plot(curves: dict[str, Any], rounds: list[dict[str, Any]] | None, path: Path) -> Path:
    """Ratio to the limit and success against axis minutes, with the rounds when known."""
    from feedvib.plotting import pyplot, save_figure

    fig, (ax_ratio, ax_ok) = pyplot().subplots(2, 1, figsize=(8, 6), sharex=True)
    cap = 3.0
    for name, curve in curves.items():
        rows = curve["curve"]
        minutes = [r["axis_min"] for r in rows]
        ax_ratio.plot(minutes, [min(_ratio(r), cap) for r in rows], "o-", ms=3,
                      label=f"on-policy PPO updates, {name} exploration")
        ax_ok.plot(minutes, [100 * r["success_rate"] for r in rows], "o-", ms=3)
    if rounds:
        rm = [r["axis_min"] for r in rounds]
        ax_ratio.plot(rm, [min(r["settling_ratio_to_limit"] or cap, cap) for r in rounds],
                      "s-", color="tab:green", label="train --ads rounds (refit)")
        ax_ok.plot(rm, [100 * (r["success_rate"] or 0) for r in rounds], "s-",
                   color="tab:green")
    ax_ratio.axhline(TARGET_RATIO, color="tab:red", ls="--", lw=0.8, label="target 1.15×")
    ax_ratio.set_ylabel(f"median settling ÷ limit\n(capped at {cap:g})")
    ax_ratio.legend(fontsize=8)
    ax_ok.axhline(100 * TARGET_SUCCESS, color="tab:red", ls="--", lw=0.8)
    ax_ok.set_ylabel("success, %")
    ax_ok.set_xlabel("axis time, minutes")
    fig.suptitle("Learning on the mismatched axis: axis minutes to the target")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("on_policy")
