"""Rig stepping and env stepping throughput (issue 2's targets).

- Vectorised plant: one control step (20 PLC cycles) for a batch of 1,024 rigs, against the
  same exact discretisation stepped cycle by cycle (the straightforward alternative).
  Target ≥ 1,000,000 rig-steps/s (a rig-step = one control step of one rig) on one core.
- Batch VecEnv against SB3's DummyVecEnv over the same env.
- Single-env ``step``: target ≥ 20,000 steps/s; Gymnasium's Pendulum-v1 (pure numpy classic
  control) in the same run as the reference point.
"""

from __future__ import annotations

import os
import time

import numpy as np


def _rate(fn, n_calls: int, per_call: int, repeats: int = 3) -> float:
    """Best of ``repeats`` runs: items per second (the machine is shared and noisy)."""
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(n_calls):
            fn(i)
        best = max(best, n_calls * per_call / (time.perf_counter() - start))
    return best


def run() -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    from feedvib.config import reference_rig
    from feedvib.envs import FeedDriveEnv, FeedDriveVecEnv
    from feedvib.plant.dynamics import BatchPlant
    from feedvib.plant.params import sample_params

    cfg = reference_rig()
    cfg = cfg.replace(randomize=cfg.randomize.__class__(freq_hz=(8.0, 16.0)))
    rng = np.random.default_rng(0)
    batch = 1024
    params = sample_params(cfg, rng, batch)
    commands = rng.uniform(-400, 400, size=(16, batch))

    plant = BatchPlant(params, 0.001, 20)
    plant.reset(250.0)
    # A policy-like command: a new random level every 5th step, small changes otherwise.
    cmd_for = lambda i: commands[i % 16] * (1.0 if i % 5 == 0 else 0.1)  # noqa: E731
    fast = _rate(lambda i: plant.step(cmd_for(i)), 200, batch)

    per_cycle = BatchPlant(params, 0.001, 1)
    per_cycle.reset(250.0)

    def cycle_by_cycle(i: int) -> None:
        cmd = cmd_for(i)
        for _ in range(20):
            per_cycle.step(cmd)

    slow = _rate(cycle_by_cycle, 20, batch)

    venv = FeedDriveVecEnv(cfg, n_envs=256, seed=0)
    venv.reset()
    actions = rng.uniform(-1, 1, size=(16, 256, 1)).astype(np.float32)
    vec_rate = _rate(lambda i: venv.step(actions[i % 16]), 300, 256)
    dummy = DummyVecEnv([lambda: FeedDriveEnv(cfg) for _ in range(256)])
    dummy.seed(0)
    dummy.reset()
    dummy_rate = _rate(lambda i: dummy.step(actions[i % 16]), 10, 256)

    env = FeedDriveEnv(cfg)
    env.reset(seed=0)
    single_actions = actions[:, 0]

    def single_step(i: int) -> None:
        if env.step(single_actions[i % 16])[3]:
            env.reset()

    single = _rate(single_step, 20_000, 1)
    pendulum = gym.make("Pendulum-v1").unwrapped
    pendulum.reset(seed=0)
    pend_actions = rng.uniform(-2, 2, size=(16, 1)).astype(np.float32)
    pendulum_rate = _rate(lambda i: pendulum.step(pend_actions[i % 16]), 20_000, 1)

    return {
        "plant_batch_1024_rig_steps_per_s": round(fast),
        "plant_cycle_by_cycle_rig_steps_per_s": round(slow),
        "plant_speedup_vs_cycle_by_cycle": round(fast / slow, 2),
        "plant_target_rig_steps_per_s": 1_000_000,
        "vec_env_256_steps_per_s": round(vec_rate),
        "dummy_vec_env_256_steps_per_s": round(dummy_rate),
        "vec_env_speedup_vs_dummy": round(vec_rate / dummy_rate, 1),
        "single_env_steps_per_s": round(single),
        "single_env_target_steps_per_s": 20_000,
        "pendulum_v1_steps_per_s": round(pendulum_rate),
        "single_env_vs_pendulum": round(single / pendulum_rate, 3),
        "passed": bool(fast >= 1_000_000 and single >= 20_000),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("rig")
