"""The evaluation runner on the simulated axis: moves, observations, tables, the log."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.ads.safety import SafeAxis
from feedvib.ads.sim_axis import SimAxis
from feedvib.config import reference_rig
from feedvib.control.policies import make_policy
from feedvib.envs import FeedDriveEnv
from feedvib.envs.rollout import rollout
from feedvib.evaluate.deflection import StateDeflection
from feedvib.evaluate.records import Move, plan_moves
from feedvib.evaluate.robustness import Detuning, parse_detune, true_params
from feedvib.evaluate.runner import Runner
from feedvib.evaluate.session import EvalOptions, run_eval
from feedvib.recording.reader import load_recording

REF = reference_rig()
# Short moves and a short horizon keep the tests quick; the physics is the reference rig's.
CFG = REF.replace(task=dataclasses.replace(REF.task, horizon_steps=75, max_move_mm=150.0))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 2**31))
def test_planned_moves_chain_inside_the_soft_limits(n: int, seed: int) -> None:
    moves = plan_moves(CFG, n, seed)
    assert moves == plan_moves(CFG, n, seed)  # seeded
    lim, task = CFG.limits, CFG.task
    for a, b in zip(moves, moves[1:], strict=False):
        assert b.start_mm == a.target_mm
    for m in moves:
        assert lim.soft_min_mm < m.start_mm < lim.soft_max_mm
        assert lim.soft_min_mm < m.target_mm < lim.soft_max_mm
        assert task.min_move_mm - 1e-9 <= abs(m.distance_mm) <= task.max_move_mm + 1e-9


class Recorder:
    """Wraps a policy and keeps the observations it was shown."""

    def __init__(self, policy: object) -> None:
        self.policy = policy
        self.seen: list[np.ndarray] = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.seen.append(np.array(observation, dtype=np.float32).reshape(-1))
        return self.policy.predict(observation, state, episode_start, deterministic)


def test_the_policy_sees_on_the_axis_what_it_saw_in_the_env() -> None:
    # A noise-free camera at 50 fps with one step of latency: frames fall on the control
    # steps in both the env and the PLC, so the observations must agree to float32 rounding.
    sensors = dataclasses.replace(CFG.sensors, camera_fps=50.0, camera_latency_s=0.02,
                                  camera_noise_mm=0.0, camera_drop_prob=0.0)
    cfg = CFG.replace(sensors=sensors)
    planned = Move(0, 150.0, 270.0)
    # Commands on arrival, as the env applies them (the command cycle's lead shifts the
    # observations by half a step: tests/test_command_lead.py).
    axis = SimAxis(cfg, position_mm=planned.start_mm, deflection=True, command_cycle=False)
    on_axis = Recorder(make_policy("zv", cfg))
    with SafeAxis(axis, cfg) as safe:
        result = Runner(safe, cfg, StateDeflection(), clock=axis.clock).run(
            {"zv": on_axis}, [planned])
    record = result.records["zv"][0]
    assert record.fault is None and record.success

    env = FeedDriveEnv(cfg, randomize=False)
    in_env = Recorder(make_policy("zv", cfg))
    trajectory = rollout(env, in_env, options={"start_mm": record.move.start_mm,
                                              "target_mm": record.move.target_mm})
    assert len(on_axis.seen) == len(in_env.seen) == cfg.task.horizon_steps
    np.testing.assert_allclose(np.array(on_axis.seen), np.array(in_env.seen), atol=2e-5)
    np.testing.assert_allclose(record.position_mm, trajectory.position_mm, atol=2e-3)
    np.testing.assert_allclose(record.command_mm_s, trajectory.command_mm_s, atol=1e-6)


def test_eval_on_the_sim_tabulates_every_method_and_logs_every_step(tmp_path: Path) -> None:
    path = tmp_path / "eval.mcap"
    options = EvalOptions(rig=CFG, methods=("unshaped", "zv", "optimal"), n_moves=3, seed=3,
                          detune=parse_detune("+0.2"), recording=path)
    result = run_eval(options)
    nominal, detuned = result.tables
    assert [t.label for t in result.tables] == ["nominal", "+20%"]
    assert set(nominal.summary) == {"unshaped", "zv", "optimal"}
    # Detuned, the optimal move on the TRUE plant is the reference row.
    assert set(detuned.summary) == {"unshaped", "zv", "optimal", "limit"}
    assert detuned.summary["limit"]["settling_ratio_to_limit"] == pytest.approx(1.0)
    assert nominal.reference == "optimal"
    opt = nominal.summary["optimal"]
    assert opt["success_rate"] == 1.0 and opt["faults"] == 0
    # The model-based optimum is the fastest baseline and the unshaped step rings most.
    for method in ("unshaped", "zv"):
        ratio = nominal.summary[method]["settling_ratio_to_limit"]
        assert math.isnan(ratio) or ratio >= 1.0
    assert (nominal.summary["unshaped"]["peak_deflection_mean_mm"]
            > nominal.summary["optimal"]["peak_deflection_mean_mm"])
    # On a model that is 20 % off, the model's optimum is no longer vibration-free.
    assert (detuned.summary["optimal"]["settling_median_all_s"]
            > nominal.summary["optimal"]["settling_median_all_s"])

    rec = load_recording(path)
    steps = sum(len(r.time_s) - 1 for t in result.tables for rs in t.records.values()
                for r in rs)
    assert len(rec.policy) == steps
    kinds = rec.events["kind"].tolist()
    assert kinds.count("move_start") == 3 * 3 + 3 * 4
    assert kinds.count("table_start") == 2
    assert rec.metadata["recording"]["kind"] == "eval"
    # The axis is logged at every control step, positioning included, on the PLC's clock.
    assert len(rec.axis) > steps and np.all(np.diff(rec.axis["plc_cycle"].to_numpy()) > 0)


def test_detuning_shifts_every_mode_of_the_true_plant() -> None:
    two = REF.replace(modes=(REF.modes[0], dataclasses.replace(REF.modes[0], freq_hz=40.0)))
    params = true_params(two, Detuning(-0.1))
    np.testing.assert_allclose(params.freq_hz[0], [10.8, 36.0])
    assert params.gain[0].tolist() == [1.0, 1.0]


@pytest.mark.parametrize(("text", "shifts"), [
    ("0.1,0.2", (-0.1, 0.1, -0.2, 0.2)),
    ("+0.3", (0.3,)),
    ("-0.2, 0.2", (-0.2, 0.2)),
    ("", ()),
])
def test_detune_lists(text: str, shifts: tuple[float, ...]) -> None:
    assert tuple(d.shift for d in parse_detune(text)) == shifts
