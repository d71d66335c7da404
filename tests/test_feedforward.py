"""The residual policy's feed-forward: plans, features, the training env, deployment."""

from __future__ import annotations

import math

import numpy as np
import pytest
from inner_policies import ZeroCorrection

from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import (
    FEATURE_NAMES,
    FeedforwardPolicy,
    MovePlanner,
    PlanTracker,
    distance_grid_mm,
    feedforward_observation_size,
)
from feedvib.control.optimal import OptimalPlanner
from feedvib.envs import FeedDriveVecEnv
from feedvib.envs.core import FeedDriveBatch
from feedvib.envs.feedforward import FeedforwardVecEnv
from feedvib.evaluate.batch import PlannedCommands, run_moves
from feedvib.plant.params import nominal_params
from feedvib.task import observation_size

RIG = reference_rig().replace(randomize=RandomizeParams())


@pytest.fixture(scope="module")
def planner() -> MovePlanner:
    return MovePlanner(RIG, distance_grid_mm(RIG, 4))


def test_grid_spans_the_task_distances_in_log_steps() -> None:
    grid = distance_grid_mm(RIG, 5)
    assert grid[0] == pytest.approx(RIG.task.min_move_mm)
    assert grid[-1] == pytest.approx(RIG.task.max_move_mm)
    np.testing.assert_allclose(grid[1:] / grid[:-1], (grid[-1] / grid[0]) ** 0.25)


def test_plan_is_the_time_optimal_move_with_its_tables(planner: MovePlanner) -> None:
    d = float(planner.grid_mm[1])
    plan = planner.plan(-d)  # either direction: the positive plan
    move = OptimalPlanner(RIG).solve(d, room_mm=d + 1.0)
    np.testing.assert_allclose(plan.commands_mm_s, move.commands_mm_s)
    assert plan.position_error_mm[0] == pytest.approx(-d)
    assert abs(plan.position_error_mm[-1]) < 1e-6  # at the target after the last step
    # The sensor (12 cycles behind) shows the plan's last cycle one step after its end.
    assert planner.sensor_lag_cycles == 12
    assert len(plan.sensed_deflection_mm) == plan.n_steps + 2
    assert abs(plan.sensed_deflection_mm[-1]) < 1e-3
    # A distance within the snap of a grid value reuses its plan.
    assert planner.plan(d + 5e-4) is plan
    assert planner.plan(d + 0.5) is not plan


def test_zero_correction_plays_the_plan_and_settles_like_it(planner: MovePlanner) -> None:
    """On the model itself the residual policy with no correction is the optimal move."""
    start = np.array([100.0, 450.0])
    target = start + np.array([planner.grid_mm[2], -planner.grid_mm[3]])
    params = nominal_params(RIG, 2)
    inner = ZeroCorrection()
    metrics = run_moves(FeedforwardPolicy(inner, planner, 2), RIG, start, target, params)
    plans = [np.sign(d) * planner.plan(d).commands_mm_s for d in target - start]
    replayed = run_moves(PlannedCommands(plans, RIG.limits.velocity_mm_s), RIG, start, target,
                         params)
    for i, (m, r) in enumerate(zip(metrics, replayed, strict=True)):
        plan = planner.plan(target[i] - start[i])
        assert m.success
        # The same commands as the plan replayed (one code path adds 0 to it).
        assert m.settling_time_s == pytest.approx(r.settling_time_s)
        assert m.final_error_mm == pytest.approx(r.final_error_mm, abs=1e-9)
        # The plan ends at rest at the target; the goal's window then needs H − 1 more steps.
        h = RIG.task.deflection_history
        assert m.settling_time_s <= (plan.n_steps + h - 1) * RIG.timing.control_step_s + 1e-9
        assert abs(m.final_error_mm) < 0.01
    first = inner.inputs[0]
    assert first.shape == (2, feedforward_observation_size(RIG))
    width = observation_size(RIG.task)
    names = {name: width + i for i, name in enumerate(FEATURE_NAMES)}
    plan0 = planner.plan(target[0] - start[0])
    v = RIG.limits.velocity_mm_s
    assert first[0, names["planned_command"]] == pytest.approx(plan0.commands_mm_s[0] / v)
    # The second move goes down: its plan is mirrored.
    assert first[1, names["planned_command"]] < 0
    np.testing.assert_allclose(first[:, names["deviation_from_plan"]], 0.0, atol=0.02)
    assert first[0, names["plan_time_left_s"]] == pytest.approx(
        plan0.n_steps * RIG.timing.control_step_s)


def test_correction_adds_to_the_plan_and_is_clipped(planner: MovePlanner) -> None:
    tracker = PlanTracker(planner, 2)
    obs = np.zeros((2, observation_size(RIG.task)), np.float32)
    obs[:, 0] = -planner.grid_mm[2] / 100.0  # position error = −distance (÷ its scale)
    tracker.start(obs)
    first = planner.plan(planner.grid_mm[2]).commands_mm_s[0] / RIG.limits.velocity_mm_s
    action = tracker.action(np.array([-0.25, 2.0]))
    assert action[0] == pytest.approx(first - 0.25)
    assert action[1] == 1.0
    assert np.isnan(tracker.action(np.array([math.nan, 0.0])))[0]


def test_training_env_extends_observations_and_terminal_ones(planner: MovePlanner) -> None:
    base = FeedDriveVecEnv(RIG, n_envs=3, seed=0, distance_grid_mm=planner.grid_mm)
    env = FeedforwardVecEnv(base, planner)
    assert env.observation_space.shape == (feedforward_observation_size(RIG),)
    obs = env.reset()
    distances = np.abs(base.batch.target_mm - base.batch.start_mm)
    assert all(np.isclose(planner.grid_mm, d).any() for d in distances)  # on the grid
    for _ in range(RIG.task.horizon_steps):
        obs, _, dones, infos = env.step(np.zeros((3, 1), np.float32))
    assert dones.all()
    assert all(info["terminal_observation"].shape == obs.shape[1:] for info in infos)
    # A zero correction plays every plan: the episodes on the nominal plant all settle.
    assert all(info["is_success"] for info in infos)


def test_nominal_share_runs_the_nominal_plant() -> None:
    rig = reference_rig().replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    rng = np.random.default_rng(0)
    always = FeedDriveBatch(rig, 64, nominal_share=1.0)
    always.reset(rng)
    np.testing.assert_allclose(always.plant.params.freq_hz[:, 0], rig.modes[0].freq_hz)
    half = FeedDriveBatch(rig, 400, nominal_share=0.5)
    half.reset(rng)
    nominal = np.isclose(half.plant.params.freq_hz[:, 0], rig.modes[0].freq_hz)
    assert 0.4 < nominal.mean() < 0.6
