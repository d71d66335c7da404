"""Training throughput: the fast recurrent PPO against stock sb3-contrib ``RecurrentPPO``.

Both train on the same feed-drive VecEnv (the run's shaping wrapper included) with the
default :class:`~feedvib.train.config.TrainConfig` hyperparameters, one torch thread each,
side by side in this run: stock for one rollout-and-update cycle (it is slow), fast for
several. Throughput is env steps per wall-clock second of ``learn()``, rollout collection and
the PPO update included.

Target (issue 7): fast ≥ 10× stock and ≥ 2,000 env steps/s on 2 cores.
"""

from __future__ import annotations

import os
import time

import torch as th
from sb3_contrib import RecurrentPPO

from feedvib.config import RandomizeParams, reference_rig
from feedvib.train.config import TrainConfig
from feedvib.train.fast_recurrent import FastRecurrentPPO
from feedvib.train.ppo_lstm import make_model, make_train_env

STOCK_CYCLES = 1
"""Rollout-and-update cycles timed for stock RecurrentPPO."""
FAST_CYCLES = 5
"""Cycles timed for the fast version."""


def _throughput(cls: type, config: TrainConfig, cycles: int) -> float:
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    model = make_model(config, make_train_env(config, rig), cls=cls)
    steps = cycles * config.n_steps * config.n_envs
    start = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - start)


def run() -> dict:
    th.set_num_threads(1)
    config = TrainConfig()
    stock = _throughput(RecurrentPPO, config, STOCK_CYCLES)
    fast = _throughput(FastRecurrentPPO, config, FAST_CYCLES)
    ratio = fast / stock
    return {
        "env": "FeedDriveVecEnv (reference rig, 8-16 Hz), shaped",
        "n_envs": config.n_envs, "n_steps": config.n_steps, "batch_size": config.batch_size,
        "n_epochs": config.n_epochs, "lstm_hidden_size": config.lstm_hidden_size,
        "stock_steps_per_s": round(stock, 1),
        "fast_steps_per_s": round(fast, 1),
        "ratio_fast_to_stock": round(ratio, 2),
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "target": "fast >= 10x stock and >= 2000 steps/s",
        "passed": bool(ratio >= 10.0 and fast >= 2000.0),
    }
