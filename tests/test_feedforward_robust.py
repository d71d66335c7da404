"""A residual policy on the robust optimal move (``feedforward=robust``): the plan it plays,
what that plan leaves on a detuned plant, and the kind (its band and allowed residual)
reaching the deployed planner."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from inner_policies import ZeroCorrection

from feedvib.config import RandomizeParams, reference_rig
from feedvib.control.feedforward import FeedforwardPolicy, MovePlanner, planner_for
from feedvib.control.moves import model_params
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.robust_optimal import RobustOptimalPlanner
from feedvib.errors import ConfigError
from feedvib.evaluate.batch import PlannedCommands, run_moves
from feedvib.plant.params import nominal_params
from feedvib.train.config import TrainConfig

RIG = reference_rig().replace(randomize=RandomizeParams())
DISTANCES = np.array([35.0, 180.0])
"""A short and a long move (each robust plan takes about a second to solve)."""


@pytest.fixture(scope="module")
def robust() -> MovePlanner:
    return MovePlanner(RIG, DISTANCES, kind="robust", detune=0.2)


def _residual_mm(commands: np.ndarray, distance: float, factor: float) -> float:
    """Vibration amplitude left in the mode when the commands end, on the rig with its
    frequency times ``factor``: the planner's own simulation of that plant, then the
    closed-form amplitude √(q² + (q̇/ω)²) of the free oscillation that follows (an upper
    bound on the damped one)."""
    params = model_params(RIG)
    params.freq_hz = params.freq_hz * factor
    state = OptimalPlanner(RIG, params)._predict(commands, distance, 0.0).states[-1]
    omega = 2 * np.pi * float(params.freq_hz[0, 0])
    return float(np.hypot(state[2], state[3] / omega))


def test_robust_kind_plans_the_robust_move(robust: MovePlanner) -> None:
    assert isinstance(robust.planner, RobustOptimalPlanner)
    assert robust.planner.detune == pytest.approx(0.2)
    d = float(DISTANCES[1])
    plan = robust.plan(d)
    alone = RobustOptimalPlanner(RIG, detune=0.2).solve(d, room_mm=d + 1.0)
    np.testing.assert_allclose(plan.commands_mm_s, alone.commands_mm_s)
    # It costs time over the nominal optimal move: the price of the band.
    nominal = MovePlanner(RIG, DISTANCES).plan(d)
    assert plan.n_steps > nominal.n_steps
    assert robust.solve_s > 0
    with pytest.raises(ConfigError):
        MovePlanner(RIG, kind="shaped")
    with pytest.raises(ConfigError):
        MovePlanner(RIG, kind="robust", detune=1.5)


def test_zero_correction_plays_exactly_the_robust_plan(robust: MovePlanner) -> None:
    start = np.array([100.0, 450.0])
    target = start + np.array([DISTANCES[0], -DISTANCES[1]])
    params = nominal_params(RIG, 2)
    metrics = run_moves(FeedforwardPolicy(ZeroCorrection(), robust, 2), RIG, start, target,
                        params)
    plans = [np.sign(d) * robust.plan(d).commands_mm_s for d in target - start]
    replayed = run_moves(PlannedCommands(plans, RIG.limits.velocity_mm_s), RIG, start, target,
                         params)
    for m, r in zip(metrics, replayed, strict=True):
        assert m.success and r.success
        assert m.settling_time_s == pytest.approx(r.settling_time_s)
        assert m.final_error_mm == pytest.approx(r.final_error_mm, abs=1e-9)


@pytest.mark.parametrize("factor", [0.85, 1.15])
def test_robust_plan_rests_on_the_model_and_stays_calm_15_percent_off(
        robust: MovePlanner, factor: float) -> None:
    tol = RIG.task.vibration_tol_mm
    for d in DISTANCES:
        plan = robust.plan(float(d))
        move = robust.planner.solve(float(d), room_mm=float(d) + 1.0)  # the cached solution
        assert move.verify_error < 1e-6  # at rest at the target on the nominal model
        assert abs(plan.position_error_mm[-1]) < 1e-6
        assert _residual_mm(plan.commands_mm_s, float(d), factor) <= tol
    # The check can fail: the nominal optimal move leaves more than the tolerance there.
    nominal = MovePlanner(RIG).plan(float(DISTANCES[1]))
    assert _residual_mm(nominal.commands_mm_s, float(DISTANCES[1]), factor) > tol


def test_a_smaller_residual_is_calmer_at_the_band_edges_and_costs_time(
        robust: MovePlanner) -> None:
    """``feedforward_residual_mm`` reaches the LP: the plan leaves at most that much at the
    band's edges (sampled plants), where the default plan leaves more, and it is longer."""
    calm = MovePlanner(RIG, DISTANCES, kind="robust", detune=0.2, residual_mm=0.005)
    d = float(DISTANCES[1])
    strict, default = calm.plan(d), robust.plan(d)
    for factor in (0.8, 1.2):
        assert _residual_mm(strict.commands_mm_s, d, factor) <= 0.005 + 1e-6
    assert max(_residual_mm(default.commands_mm_s, d, f) for f in (0.8, 1.2)) > 0.005
    assert strict.n_steps >= default.n_steps
    assert calm.with_command_lead(1).planner.residual_mm == pytest.approx(0.005)


def test_planner_for_reads_the_training_settings() -> None:
    assert planner_for(RIG, None) is None
    assert planner_for(RIG, {"feedforward": "none"}) is None
    assert planner_for(RIG, {"feedforward": "optimal"}).kind == "optimal"
    chosen = planner_for(RIG, {"feedforward": "robust", "feedforward_detune": 0.1})
    assert chosen.kind == "robust" and chosen.planner.detune == pytest.approx(0.1)
    assert chosen.planner.residual_mm == pytest.approx(0.5 * RIG.task.vibration_tol_mm)
    strict = planner_for(RIG, {"feedforward": "robust", "feedforward_residual_mm": 0.004})
    assert strict.planner.residual_mm == pytest.approx(0.004)
    with pytest.raises(ConfigError):
        TrainConfig(feedforward="robust", feedforward_detune=0.0).validate()
    for bad in (-0.01, float("nan")):
        with pytest.raises(ConfigError, match="feedforward_residual_mm"):
            TrainConfig(feedforward="robust", feedforward_residual_mm=bad).validate()


def test_robust_kind_round_trips_through_the_policy_file(tmp_path: Path) -> None:
    """Trained for a handful of steps with a non-default detune: the weights-only file
    records both, and the deployed policy (eval, export-policy) and distil's teacher plan
    with the same robust planner."""
    from feedvib.evaluate.inference import load_deployed_policy
    from feedvib.policy_file import load_policy
    from feedvib.train.distil import deployed_teacher, distil_env
    from feedvib.train.ppo_lstm import train

    run = tmp_path / "robust"
    result = train(TrainConfig(run_dir=str(run), total_steps=200, n_envs=4, n_steps=50,
                               batch_size=100, n_epochs=1, lstm_hidden_size=16, net_arch=[16],
                               eval_every_steps=200, eval_episodes=4,
                               checkpoint_every_steps=200, plot_moves=0, feedforward_grid=2,
                               feedforward="robust", feedforward_detune=0.1,
                               feedforward_residual_mm=0.01),
                   rig=RIG.replace(randomize=dataclasses.replace(reference_rig().randomize)),
                   progress=False)
    assert result.planning_s > 0
    train_doc = load_policy(run).meta["train"]
    assert train_doc["feedforward"] == "robust"
    assert train_doc["feedforward_detune"] == pytest.approx(0.1)
    deployed = load_deployed_policy(run)
    assert isinstance(deployed, FeedforwardPolicy)
    assert deployed.planner.kind == "robust"
    assert isinstance(deployed.planner.planner, RobustOptimalPlanner)
    assert deployed.planner.planner.detune == pytest.approx(0.1)
    assert deployed.planner.planner.residual_mm == pytest.approx(0.01)
    teacher = deployed_teacher(load_policy(run), RIG)
    assert teacher.planner.kind == "robust" and teacher.planner.detune == pytest.approx(0.1)
    assert teacher.planner.planner.residual_mm == pytest.approx(0.01)
    env = distil_env(load_policy(run), RIG, n_envs=2, seed=0)
    assert env.planner.kind == "robust" and env.planner.detune == pytest.approx(0.1)
    assert env.planner.planner.residual_mm == pytest.approx(0.01)
