"""The deployed policy on the control loop: inference time and loop timing at 50 Hz over ADS.

Targets (issue 8): inference p99 ≤ 1 ms and no late steps over N moves on loopback at 50 Hz.

Stock alternative measured in the same run: calling SB3's ``model.predict`` once per step
(with the LSTM state passed in and out as numpy, as SB3's own evaluation does) against
feedvib's :class:`~feedvib.evaluate.inference.LstmPolicy` (the deterministic actor and the
critic in numpy, from the weights-only policy file, states kept inside), on the same
observations of a real episode. The network is the size ``feedvib train`` builds by default
(its ``TrainConfig``); timing does not depend on how well it was trained, so the bench builds
it untrained unless ``FEEDVIB_BENCH_POLICY`` names a run folder of one's own (its SB3 zip is
unpickled for the stock comparison: only for runs one trusts).

The loop part runs :class:`~feedvib.evaluate.runner.Runner` — the code ``feedvib eval --ads``
runs — with the fast policy against the virtual PLC in its own process (``feedvib rig serve``,
as a real PLC is another machine), real time at 50 Hz, over the issue's 200 moves (~11
minutes; ``FEEDVIB_BENCH_EVAL_MOVES`` sets another number). Faults are listed with their
messages; every late step (positioning included) is set against the CPU time the hypervisor
stole around it (:class:`~feedvib.realtime.StealSampler`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.config import reference_rig, to_toml

PLC_RT_PRIORITY = 30
INFERENCE_STEPS = 3000


def _model() -> Any:
    """The policy to time: a trained run if given, else the default architecture untrained."""
    path = os.environ.get("FEEDVIB_BENCH_POLICY")
    if path:
        from feedvib.policy_file import MODEL_FILES
        from feedvib.train.fast_recurrent import FastRecurrentPPO

        run = Path(path)
        zips = [run / name for name in MODEL_FILES if (run / name).is_file()]
        return FastRecurrentPPO.load(zips[0] if zips else run, device="cpu")
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.train.config import TrainConfig
    from feedvib.train.fast_recurrent import FastRecurrentPPO

    cfg = TrainConfig()
    env = FeedDriveVecEnv(reference_rig(), n_envs=1, seed=0)
    return FastRecurrentPPO("MlpLstmPolicy", env, seed=0, device="cpu", policy_kwargs={
        "lstm_hidden_size": cfg.lstm_hidden_size, "net_arch": list(cfg.net_arch)})


def _fast(model: Any) -> Any:
    """The deployed policy of ``model``: its weights-only file, run in numpy."""
    from feedvib.evaluate.inference import LstmPolicy
    from feedvib.train.weights import policy_file_from_sb3

    return LstmPolicy(policy_file_from_sb3(model.policy))


def _ms(values_s: np.ndarray) -> dict[str, float]:
    ms = 1000.0 * np.asarray(values_s)
    p50, p99 = np.percentile(ms, [50, 99])
    return {"p50_ms": round(float(p50), 4), "p99_ms": round(float(p99), 4),
            "max_ms": round(float(ms.max()), 4)}


def inference(model: Any) -> dict[str, Any]:
    """Per-step time of the fast path and of stock ``model.predict`` on real observations."""
    from feedvib.envs import FeedDriveEnv
    from feedvib.envs.rollout import rollout
    from feedvib.evaluate.inference import Sb3Policy

    fast, stock = _fast(model), Sb3Policy(model)
    env = FeedDriveEnv(reference_rig())
    observations = np.concatenate([rollout(env, fast, seed=s).observation[:-1]
                                   for s in range(INFERENCE_STEPS // 150 + 1)])
    observations = observations[:INFERENCE_STEPS].astype(np.float32)
    horizon = env.config.task.horizon_steps
    times: dict[str, list[float]] = {"fast": [], "stock": []}
    actions: dict[str, list[float]] = {"fast": [], "stock": []}
    for name, policy in (("stock", stock), ("fast", fast)):
        for k, obs in enumerate(observations):
            start = np.array([k % horizon == 0])
            t0 = time.perf_counter()
            action, _ = policy.predict(obs[None], episode_start=start, deterministic=True)
            times[name].append(time.perf_counter() - t0)
            actions[name].append(float(np.asarray(action).reshape(-1)[0]))
    fast_ms, stock_ms = _ms(np.array(times["fast"])), _ms(np.array(times["stock"]))
    return {
        "steps": len(observations),
        "fast": fast_ms,
        "stock_predict": stock_ms,
        "speedup_p50": round(stock_ms["p50_ms"] / fast_ms["p50_ms"], 2),
        "speedup_p99": round(stock_ms["p99_ms"] / fast_ms["p99_ms"], 2),
        "max_abs_action_diff": float(np.max(np.abs(np.subtract(actions["fast"],
                                                               actions["stock"])))),
    }


def loop(model: Any, n_moves: int) -> dict[str, Any]:
    """The RL policy over ``n_moves`` moves on the virtual PLC, real time at 50 Hz."""
    import feedvib.evaluate.runner as runner_module
    from feedvib.ads.axis import PyadsAxis, session_timeout_s
    from feedvib.ads.commands import RT_PRIORITY
    from feedvib.ads.loop import ControlLoop
    from feedvib.realtime import StealSampler, cpu_counters, steal_percent

    timelines: list[np.ndarray] = []

    class TimedLoop(ControlLoop):
        """The runner's loop, keeping each run's per-step timeline for the attribution."""

        def run(self, *args: Any, **kwargs: Any) -> Any:
            try:
                return super().run(*args, **kwargs)
            finally:
                timelines.append(self.timeline)
    from feedvib.ads.safety import SafeAxis
    from feedvib.evaluate.deflection import StateDeflection
    from feedvib.evaluate.records import loop_timing, plan_moves
    from feedvib.evaluate.runner import Runner, RunnerSettings
    from feedvib.metrics import summarize

    rig = reference_rig()
    rig = rig.replace(ads=dataclasses.replace(rig.ads,
                                              deflection_source=rig.ads.symbols.deflection))
    with tempfile.TemporaryDirectory() as tmp:
        rig_file = Path(tmp) / "rig.toml"
        rig_file.write_text(to_toml(rig))
        server = subprocess.Popen(
            [sys.executable, "-m", "feedvib.cli", "rig", "serve", "--rig", str(rig_file),
             "--port", "0", "--rt-priority", str(PLC_RT_PRIORITY), "--json"],
            stdout=subprocess.PIPE, text=True)
        try:
            # It prints one line once it listens, with the (free) port it bound.
            address = json.loads(server.stdout.readline())["ads"]
            rig = rig.replace(ads=dataclasses.replace(rig.ads, ip=address))
            # The ADS timeout `feedvib eval --ads` uses (run_on_ads).
            axis = PyadsAxis(rig, rt_priority=RT_PRIORITY, timeout_s=session_timeout_s(rig)).open()
            started = time.perf_counter()
            cpu_before = cpu_counters()
            runner_module.ControlLoop = TimedLoop
            try:
                with SafeAxis(axis, rig) as safe, StealSampler() as steal_log:
                    runner = Runner(safe, rig, StateDeflection(),
                                    settings=RunnerSettings(rt_priority=RT_PRIORITY))
                    result = runner.run({"rl": _fast(model)},
                                        plan_moves(rig, n_moves, seed=0))
            finally:
                runner_module.ControlLoop = ControlLoop
            wall = time.perf_counter() - started
            steal = steal_percent(cpu_before, cpu_counters())
        finally:
            server.kill()
            server.wait(timeout=5)
    records = result.records["rl"]
    timing = loop_timing(records)
    judged = [r.metrics for r in records if r.metrics is not None]
    # How well the moves went: meaningful only with a trained policy (FEEDVIB_BENCH_POLICY).
    quality = {k: round(v, 4) if isinstance(v, float) else v
               for k, v in summarize(judged).items()} if judged else {}
    # Every step of every loop run (positioning too): which late steps had CPU time stolen by
    # the hypervisor around them (no priority inside the machine helps against that).
    steps = np.concatenate(timelines) if timelines else np.zeros((0, 5))
    attribution = steal_log.late_step_steal(steps)
    return {"moves": len(records), "faults": sum(r.fault is not None for r in records),
            "fault_messages": [f"move {r.move.index}: {r.fault}" for r in records
                               if r.fault is not None],
            "aborted": result.aborted, "wall_s": round(wall, 1),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpu_steal_pct": None if steal is None else round(steal, 1),
            "all_runs_steps": len(steps),
            **{f"all_runs_{k}": v for k, v in attribution.items()},
            "all_runs_io_max_ms": round(1000 * float(np.max(
                (steps[:, 2] - steps[:, 1]) + (steps[:, 4] - steps[:, 3]))), 2)
            if len(steps) else None,
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in timing.items()},
            "moves_judged": quality}


def run() -> dict[str, Any]:
    n_moves = int(os.environ.get("FEEDVIB_BENCH_EVAL_MOVES", "200"))
    model = _model()
    infer = inference(model)
    timing = loop(model, n_moves)
    passed = (timing["inference_p99_ms"] <= 1.0 and timing["late_steps"] == 0
              and timing["missed_steps"] == 0 and timing["faults"] == 0)
    return {
        "target": "in the 50 Hz loop over ADS on loopback: inference p99 ≤ 1 ms, no late "
                  "(> 2 ms) or missed steps, no faults, over all moves",
        "policy": os.environ.get("FEEDVIB_BENCH_POLICY") or "default TrainConfig "
                  "architecture, untrained",
        "inference": infer,
        "loop": timing,
        "passed": bool(passed),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("eval")
