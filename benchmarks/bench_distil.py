"""The distilled frame-stacked MLP against the recurrent policy it imitates (issue 14, item 3).

A reference-rig policy trained with ``feedvib train``'s defaults (residual PPO-LSTM, 600,000
steps; cached in ``benchmarks/results/distil_runs/teacher`` once trained) is distilled as
``feedvib export-policy RUN --distil`` does, with the default settings and each window length
K of :data:`FRAMES`. Teacher and students run the same 50 seeded moves on the reference rig
(:func:`feedvib.train.distil.compare_on_moves`): nominal, and with the true frequency 20 %
below and above (where the LSTM's memory of the deflection matters most, and a short window
may not hold enough of it). Per K: success, median settling, the mean |Δ| of the settling time
move by move against the teacher, the last round's fit loss, and the ONNX check.

Targets (the default K): the student's success rate and median settling time within 5 % of
the teacher's; its ONNX graph only TF3810's operators and within 1e-5 of torch over a whole
move.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

RUNS = Path(__file__).parent / "results" / "distil_runs"
FRAMES = (4, 8, 12, 16)
N_MOVES = 50
MOVE_SEED = 2024
"""Seed of the compared moves (not the distillation's)."""
CONDITIONS = {"nominal": 1.0, "-20%": 0.8, "+20%": 1.2}
"""True mode frequency ÷ the rig's."""
ALLOWED = {"Gemm", "MatMul", "Add", "Tanh", "Relu"}


def _teacher() -> tuple[Path, float | None]:
    """The default-trained reference-rig run (trained here unless cached); its train time."""
    from feedvib.train.config import TrainConfig
    from feedvib.train.ppo_lstm import train

    run = RUNS / "teacher"
    if (run / "best_policy.json").is_file():
        return run, None
    t0 = time.perf_counter()
    train(TrainConfig(run_dir=str(run), plot_moves=0), progress=False)
    return run, round(time.perf_counter() - t0, 1)


def _row(stats: dict[str, Any]) -> dict[str, Any]:
    return {k: stats[k] for k in ("success_rate", "settling_median_s", "settling_median_all_s",
                                  "residual_mean_mm")}


def _settling_gap_s(student: dict[str, Any], teacher: dict[str, Any]) -> float | None:
    """Mean |student − teacher| settling time over the moves both settled."""
    pairs = [(a, b) for a, b in zip(student["settling_s"], teacher["settling_s"], strict=True)
             if math.isfinite(a) and math.isfinite(b)]
    return round(float(np.mean([abs(a - b) for a, b in pairs])), 4) if pairs else None


def run() -> dict[str, Any]:
    import torch as th

    from feedvib.evaluate.inference import deployed_policy
    from feedvib.policy_file import load_policy
    from feedvib.train.distil import (
        DistilConfig,
        compare_on_moves,
        deployed_teacher,
        distil_policy,
    )
    from feedvib.train.export import policy_rig

    th.set_num_threads(1)
    teacher_run, train_s = _teacher()
    teacher = load_policy(teacher_run)
    rig = policy_rig(teacher)
    default = DistilConfig()
    students: dict[str, Any] = {}
    teachers: dict[str, Any] = {}
    for frames in FRAMES:
        t0 = time.perf_counter()
        result = distil_policy(teacher_run, RUNS / f"student_k{frames}.onnx",
                               config=DistilConfig(frames=frames), n_moves=0)
        distil_s = round(time.perf_counter() - t0, 1)
        student = load_policy(result.student_path)
        row: dict[str, Any] = {"onnx_ops": result.onnx_ops,
                               "onnx_max_abs_diff": result.max_abs_diff,
                               "checked_steps": result.checked_steps,
                               "final_loss": result.rounds[-1]["loss"], "distil_s": distil_s}
        for label, scale in CONDITIONS.items():
            rows = compare_on_moves({"teacher": lambda: deployed_teacher(teacher, rig),
                                     "student": lambda s=student: deployed_policy(s)},
                                    rig, N_MOVES, seed=MOVE_SEED, freq_scale=scale)
            teachers[label] = _row(rows["teacher"])
            row[label] = {**_row(rows["student"]),
                          "settling_gap_mean_s": _settling_gap_s(rows["student"],
                                                                 rows["teacher"])}
        students[str(frames)] = row
    chosen, reference = students[str(default.frames)]["nominal"], teachers["nominal"]
    success_gap = chosen["success_rate"] - reference["success_rate"]
    settling_ratio = chosen["settling_median_s"] / reference["settling_median_s"]
    passed = (success_gap >= -0.05 and abs(settling_ratio - 1.0) <= 0.05
              and students[str(default.frames)]["onnx_max_abs_diff"] <= 1e-5
              and set(students[str(default.frames)]["onnx_ops"]) <= ALLOWED)
    return {"teacher_run": str(teacher_run), "teacher_train_s": train_s, "n_moves": N_MOVES,
            "default_frames": default.frames, "net_arch": list(default.net_arch),
            "rounds": default.rounds, "teacher": teachers, "students": students,
            "student_success_minus_teacher": success_gap,
            "student_settling_over_teacher": settling_ratio,
            "target": "nominal: student within 5 % of the teacher's success and median "
                      "settling; ONNX ≤ 1e-5 from torch over a move; only "
                      "Gemm/MatMul/Add/Tanh/Relu",
            "passed": passed}


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("distil")
