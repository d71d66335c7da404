"""Training throughput: the fast recurrent PPO against stock sb3-contrib ``RecurrentPPO``.

Both train on the same feed-drive VecEnv (the run's shaping wrapper included) with the
default :class:`~feedvib.train.config.TrainConfig` hyperparameters and one torch thread,
side by side in this run: stock for one rollout-and-update cycle (it is slow), fast for
several. Throughput is env steps per second of ``learn()``, rollout collection and the PPO
update included, measured two ways:

* per CPU second of the process (``time.process_time``): what one dedicated core delivers.
  On the shared 2-core machine (load averages of 10 while seven engineers work) this is
  the only number that does not depend on who else is running, so the target is checked
  on it;
* per wall-clock second, reported next to the load average it was measured under.

Target (issue 7): fast ≥ 10× stock and ≥ 2,000 env steps/s.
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


def _throughput(cls: type, config: TrainConfig, cycles: int) -> tuple[float, float]:
    """(env steps per CPU second, env steps per wall second) of ``cycles`` cycles."""
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    model = make_model(config, make_train_env(config, rig), cls=cls)
    steps = cycles * config.n_steps * config.n_envs
    cpu, wall = time.process_time(), time.perf_counter()
    model.learn(steps)
    return steps / (time.process_time() - cpu), steps / (time.perf_counter() - wall)


def run() -> dict:
    th.set_num_threads(1)
    config = TrainConfig()
    load_before = os.getloadavg()[0]
    stock_cpu, stock_wall = _throughput(RecurrentPPO, config, STOCK_CYCLES)
    fast_cpu, fast_wall = _throughput(FastRecurrentPPO, config, FAST_CYCLES)
    ratio = fast_cpu / stock_cpu
    return {
        "env": "FeedDriveVecEnv (reference rig, 8-16 Hz), shaped",
        "n_envs": config.n_envs, "n_steps": config.n_steps, "batch_size": config.batch_size,
        "n_epochs": config.n_epochs, "lstm_hidden_size": config.lstm_hidden_size,
        "torch_threads": 1,
        "stock_steps_per_cpu_s": round(stock_cpu, 1),
        "fast_steps_per_cpu_s": round(fast_cpu, 1),
        "ratio_fast_to_stock_cpu": round(ratio, 2),
        "stock_steps_per_wall_s": round(stock_wall, 1),
        "fast_steps_per_wall_s": round(fast_wall, 1),
        "ratio_fast_to_stock_wall": round(fast_wall / stock_wall, 2),
        "load_average_1min_before_after": [round(load_before, 2),
                                           round(os.getloadavg()[0], 2)],
        "target": "fast >= 10x stock and >= 2000 env steps per CPU second (one core)",
        "passed": bool(ratio >= 10.0 and fast_cpu >= 2000.0),
    }
