"""Training throughput: the fast recurrent PPO against stock sb3-contrib ``RecurrentPPO``.

Both train on the same feed-drive VecEnv (the run's shaping wrapper included) with the
default :class:`~feedvib.train.config.TrainConfig` hyperparameters and one torch thread,
side by side in this run: stock for one rollout-and-update cycle (it is slow), fast for
several, alternately (stock ``STOCK_REPEATS`` times, fast ``FAST_REPEATS`` times: its runs
are short), the best run of each counting. Throughput is env steps per second of
``learn()``, rollout collection and the PPO update included, measured two ways:

* per CPU second of the process (``time.process_time``): what one dedicated core delivers.
  On the shared 2-core machine (load averages of 10 while seven engineers work) this is
  the only number that does not depend on who else is running, so the target is checked
  on it;
* per wall-clock second, reported next to the load average it was measured under.

Two sets of hyperparameters, each run by both implementations:

* ``tuned``: the :class:`~feedvib.train.config.TrainConfig` defaults that ``feedvib train``
  uses (32 envs, n_steps 150 = one episode, minibatches of 1,200 steps, LSTM 64);
* ``sb3_contrib_defaults``: ``RecurrentPPO``'s own defaults (n_steps 128, minibatches of
  128, LSTM 256) on 8 envs.

The speed-up depends on them: stock's Python loop costs per time step of every minibatch,
so small minibatches of long sequences (sb3-contrib's defaults) suffer most, while the tuned
settings (few large minibatches) leave it less to lose.

Target (issue 7): fast ≥ 10× stock and ≥ 2,000 env steps/s; ``passed`` requires the ratio
in both settings and the throughput with the tuned one.

``rollout_collection`` times rollout collection alone (tuned settings, one model, CPU
seconds per rollout of 32 × 150 steps, best of alternating repeats): sb3-contrib's
``RecurrentPPO.collect_rollouts`` loop against :class:`FastRecurrentPPO`'s, which collects
the same rollouts to float32 rounding (``tests/test_fast_recurrent.py``), and the share of
a fast learn() cycle it takes.
"""

from __future__ import annotations

import os
import time

import torch as th
from sb3_contrib import RecurrentPPO

from feedvib.config import RandomizeParams, reference_rig
from feedvib.train.build import make_model, make_train_env
from feedvib.train.config import TrainConfig
from feedvib.train.fast_recurrent import FastRecurrentPPO

STOCK_CYCLES = 1
"""Rollout-and-update cycles timed for stock RecurrentPPO."""
FAST_CYCLES = 5
"""Cycles timed for the fast version."""
STOCK_REPEATS = 2
"""Timed runs of stock RecurrentPPO (alternating with the fast ones); the best one counts."""
FAST_REPEATS = 3
"""Timed runs of the fast version; the best one counts."""


def _throughput(cls: type, config: TrainConfig, cycles: int, stock_defaults: bool = False
                ) -> tuple[float, float]:
    """(env steps per CPU second, env steps per wall second) of ``cycles`` cycles.

    :param stock_defaults: use ``RecurrentPPO``'s default hyperparameters instead of the
        config's (the env and its shaping stay the config's).
    """
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    env = make_train_env(config, rig)
    model = (cls("MlpLstmPolicy", env, seed=config.seed, device="cpu") if stock_defaults
             else make_model(config, env, cls=cls))
    steps = cycles * model.n_steps * config.n_envs
    cpu, wall = time.process_time(), time.perf_counter()
    model.learn(steps)
    return steps / (time.process_time() - cpu), steps / (time.perf_counter() - wall)


def _compare(config: TrainConfig, stock_defaults: bool) -> dict:
    # Best of several alternating runs each: on the shared machine even CPU time varies by
    # tens of percent with the load; the best run is the least disturbed one, and
    # alternating gives both implementations the same chances.
    stock_runs, fast_runs = [], []
    for repeat in range(max(STOCK_REPEATS, FAST_REPEATS)):
        if repeat < STOCK_REPEATS:
            stock_runs.append(_throughput(RecurrentPPO, config, STOCK_CYCLES, stock_defaults))
        if repeat < FAST_REPEATS:
            fast_runs.append(_throughput(FastRecurrentPPO, config, FAST_CYCLES,
                                         stock_defaults))
    stock_cpu, stock_wall = max(stock_runs)
    fast_cpu, fast_wall = max(fast_runs)
    return {
        "repeats_stock_fast": [STOCK_REPEATS, FAST_REPEATS],
        "fast_steps_per_cpu_s_all_runs": [round(run[0], 1) for run in fast_runs],
        "stock_steps_per_cpu_s_all_runs": [round(run[0], 1) for run in stock_runs],
        "stock_steps_per_cpu_s": round(stock_cpu, 1),
        "fast_steps_per_cpu_s": round(fast_cpu, 1),
        "ratio_fast_to_stock_cpu": round(fast_cpu / stock_cpu, 2),
        "stock_steps_per_wall_s": round(stock_wall, 1),
        "fast_steps_per_wall_s": round(fast_wall, 1),
        "ratio_fast_to_stock_wall": round(fast_wall / stock_wall, 2),
    }


def _rollout_collection(config: TrainConfig, repeats: int = 4) -> dict:
    """CPU seconds per rollout of the stock and the fast collection loop on one model."""
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    model = make_model(config, make_train_env(config, rig), cls=FastRecurrentPPO)
    model._setup_learn(10 * repeats * model.n_steps * config.n_envs)
    callback = model._init_callback(None)
    loops = {"stock": RecurrentPPO.collect_rollouts, "fast": FastRecurrentPPO.collect_rollouts}
    cpu_s: dict[str, list[float]] = {name: [] for name in loops}
    train_cpu_s = []
    for _ in range(repeats):
        # Alternating, so that both loops see the same machine load.
        for name, loop in loops.items():
            start = time.process_time()
            loop(model, model.env, callback, model.rollout_buffer, model.n_steps)
            cpu_s[name].append(time.process_time() - start)
        start = time.process_time()
        model.train()
        train_cpu_s.append(time.process_time() - start)
    stock, fast, update = min(cpu_s["stock"]), min(cpu_s["fast"]), min(train_cpu_s)
    return {"stock_loop_cpu_s_per_rollout": round(stock, 4),
            "fast_loop_cpu_s_per_rollout": round(fast, 4),
            "ratio_stock_to_fast_loop": round(stock / fast, 2),
            "update_cpu_s_per_rollout": round(update, 4),
            "fast_collection_share_of_cycle": round(fast / (fast + update), 3)}


def run() -> dict:
    th.set_num_threads(1)
    load_before = os.getloadavg()[0]
    tuned = TrainConfig()
    sb3 = TrainConfig(n_envs=8)
    results = {
        "env": "FeedDriveVecEnv (reference rig, 8-16 Hz), shaped; one torch thread",
        "tuned": {"n_envs": tuned.n_envs, "n_steps": tuned.n_steps,
                  "batch_size": tuned.batch_size, "n_epochs": tuned.n_epochs,
                  "lstm_hidden_size": tuned.lstm_hidden_size, **_compare(tuned, False)},
        "sb3_contrib_defaults": {"n_envs": sb3.n_envs, "n_steps": 128, "batch_size": 128,
                                 "n_epochs": 10, "lstm_hidden_size": 256,
                                 **_compare(sb3, True)},
    }
    results["rollout_collection"] = _rollout_collection(tuned)
    ratios = [results[k]["ratio_fast_to_stock_cpu"] for k in ("tuned", "sb3_contrib_defaults")]
    results.update({
        "load_average_1min_before_after": [round(load_before, 2),
                                           round(os.getloadavg()[0], 2)],
        "target": "fast >= 10x stock (CPU time, both settings) and >= 2000 env steps per CPU "
                  "second (tuned)",
        "passed": bool(min(ratios) >= 10.0
                       and results["tuned"]["fast_steps_per_cpu_s"] >= 2000.0),
    })
    return results


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("train")
