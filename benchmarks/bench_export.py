"""The exported ONNX policy against the torch policy it came from: agreement and step latency.

The policy has ``feedvib train``'s default architecture (LSTM 64, MLP 64-64) and is trained
briefly so its weights are not the initial ones. Over real feed-drive episodes both run side
by side, each carrying its own LSTM state (:func:`feedvib.train.export.compare_with_torch`).
Latency is one control step for one axis (batch 1), the deployment case: the stock way is
SB3's ``policy.predict(obs, state, episode_start, deterministic=True)``, the exported way one
``InferenceSession.run`` (both single-threaded, as beside a PLC task).

Targets: max |onnx − torch| ≤ 1e-5 over 10 episodes; onnxruntime ≥ 3× faster per step than
``predict``; its median step ≤ 0.5 ms (the control step is 20 ms). The p99 is reported with the
machine's load average but not held to a target: on a shared 2-core machine it measures the
scheduler, not the graph.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

EPISODES = 10
TIMED_STEPS = 3000


def _latencies_ms(step: Any, observations: np.ndarray, starts: np.ndarray) -> np.ndarray:
    times = np.empty(TIMED_STEPS)
    for i in range(TIMED_STEPS):
        k = i % len(observations)
        t0 = time.perf_counter()
        step(observations[k], starts[k])
        times[i] = time.perf_counter() - t0
    return times * 1e3


def run() -> dict[str, Any]:
    import onnxruntime as ort
    import torch as th

    from feedvib.config import reference_rig
    from feedvib.train.build import make_model, make_train_env
    from feedvib.train.config import TrainConfig
    from feedvib.train.export import (
        compare_with_torch,
        export_onnx,
        feed_drive_observations,
        load_recurrent_policy,
    )
    from feedvib.train.weights import policy_file_from_sb3

    th.set_num_threads(1)
    rig = reference_rig()
    config = TrainConfig(n_envs=8, seed=0)
    model = make_model(config, make_train_env(config, rig))
    model.learn(2400)
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "model.zip")
        policy = load_recurrent_policy(Path(tmp) / "model.zip")
        # The graph is built from the weights-only file, as `feedvib export-policy` builds it.
        onnx_path = export_onnx(policy_file_from_sb3(policy), Path(tmp) / "policy.onnx")
        observations, starts = feed_drive_observations(policy, EPISODES, seed=7, config=rig)
        max_diff = compare_with_torch(policy, onnx_path, observations, starts)

        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        session = ort.InferenceSession(str(onnx_path), options,
                                       providers=["CPUExecutionProvider"])
        layers, hidden = policy.lstm_actor.num_layers, policy.lstm_actor.hidden_size
        state = {"h": np.zeros((layers, 1, hidden), np.float32),
                 "c": np.zeros((layers, 1, hidden), np.float32)}

        def onnx_step(obs: np.ndarray, start: np.ndarray) -> None:
            _, state["h"], state["c"] = session.run(None, {
                "obs": obs, "h": state["h"], "c": state["c"], "episode_start": start})

        torch_state: dict[str, Any] = {"s": None}

        def torch_step(obs: np.ndarray, start: np.ndarray) -> None:
            _, torch_state["s"] = policy.predict(obs, state=torch_state["s"],
                                                 episode_start=start.astype(bool),
                                                 deterministic=True)

        torch_ms = _latencies_ms(torch_step, observations, starts)
        onnx_ms = _latencies_ms(onnx_step, observations, starts)

    speedup = float(np.median(torch_ms) / np.median(onnx_ms))
    median = float(np.median(onnx_ms))
    return {
        "target": "max |onnx - torch| <= 1e-5; onnxruntime >= 3x faster per step than "
                  "policy.predict; onnx median step <= 0.5 ms",
        "compared_steps": int(len(observations)),
        "max_abs_diff": max_diff,
        "torch_predict_median_ms": round(float(np.median(torch_ms)), 4),
        "torch_predict_p99_ms": round(float(np.percentile(torch_ms, 99)), 4),
        "onnx_median_ms": round(median, 4),
        "onnx_p99_ms": round(float(np.percentile(onnx_ms, 99)), 4),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "speedup_vs_predict": round(speedup, 2),
        "lstm": f"{layers}x{hidden}",
        "passed": bool(max_diff <= 1e-5 and speedup >= 3.0 and median <= 0.5),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("export")
