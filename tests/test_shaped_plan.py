"""A residual policy on a shaper's trapezoid (``feedforward=zv`` …, feedvib.control.shaped_plan):
the plan is the baseline's move, a zero correction plays it as the baseline does, ``auto``
takes it where no regulator settles and it beats the robust move, and the kind reaches the
deployed planner."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from inner_policies import ZeroCorrection

from feedvib.config import ModeParams, RandomizeParams, reference_rig
from feedvib.control.feedforward import FeedforwardPolicy, MovePlanner, planner_for
from feedvib.control.moves import model_plant, simulate_commands
from feedvib.control.policies import make_policy
from feedvib.control.shaped_plan import SHAPED_PLAN_KINDS, ShapedPlanner
from feedvib.errors import ConfigError
from feedvib.evaluate.batch import run_moves
from feedvib.plant.params import nominal_params
from feedvib.train.config import FEEDFORWARD_KINDS, TrainConfig

RIG = reference_rig().replace(randomize=RandomizeParams())
DISTANCES = np.array([12.0, 95.0, 310.0])


def _near_nyquist_rig():
    """Family axis 175: 24.6 Hz (its ±20 % band runs past the 25 Hz Nyquist frequency of
    the 50 Hz control) and 39.4 Hz behind a second-order velocity loop."""
    base = reference_rig()
    return base.replace(
        modes=(ModeParams(freq_hz=24.587, damping=0.0059, gain=1.0),
               ModeParams(freq_hz=39.389, damping=0.0263, gain=0.404)),
        axis=dataclasses.replace(base.axis, tau_v_s=0.0066, tau_accel_s=0.00219,
                                 accel_limit_mm_s2=12580.0),
        sensors=dataclasses.replace(base.sensors, camera_latency_s=0.0056),
        randomize=RandomizeParams())


@pytest.mark.parametrize("kind", SHAPED_PLAN_KINDS)
def test_a_shaped_plan_is_the_baseline_s_move_with_the_model_s_prediction(kind: str) -> None:
    planner = MovePlanner(RIG, DISTANCES, kind=kind)
    assert isinstance(planner.planner, ShapedPlanner)
    baseline = make_policy(kind, RIG)
    plant = model_plant(RIG)
    for distance in DISTANCES:
        plan = planner.plan(float(distance))
        np.testing.assert_allclose(plan.commands_mm_s, baseline.plan(float(distance)),
                                   rtol=0, atol=1e-9)
        # The tabulated position is the model's, and ends within a few tenths of a mm
        # of the target (the velocity loop's lag closes after the last command).
        states = simulate_commands(plant, plan.commands_mm_s, tail_steps=0)[0]
        np.testing.assert_allclose(plan.position_error_mm, states[:, 0] - distance,
                                   atol=1e-9)
        assert abs(plan.position_error_mm[-1]) < 0.5
        assert np.abs(plan.commands_mm_s).max() <= RIG.limits.velocity_mm_s + 1e-9


def test_a_zero_correction_plays_the_shaped_trapezoid_as_the_baseline_does() -> None:
    """The same moves through the residual policy's tracker (zero correction) and through
    the open-loop baseline: the same settling times and final errors."""
    start = np.array([40.0, 380.0, 100.0, 450.0])
    target = np.array([352.0, 370.0, 5.0, 200.0])
    params = nominal_params(RIG, len(start))
    for kind in ("zv", "ei"):
        planner = MovePlanner(RIG, None, kind=kind)
        residual = run_moves(FeedforwardPolicy(ZeroCorrection(), planner, len(start)), RIG,
                             start, target, params)
        baseline = run_moves(make_policy(kind, RIG), RIG, start, target, params)
        for ours, theirs in zip(residual, baseline, strict=True):
            assert ours.settling_time_s == pytest.approx(theirs.settling_time_s, abs=1e-9)
            assert ours.final_error_mm == pytest.approx(theirs.final_error_mm, abs=1e-6)
        assert all(np.isfinite(m.settling_time_s) for m in residual)


def test_auto_takes_a_shaped_plan_where_no_regulator_settles_and_it_beats_the_robust_move(
        ) -> None:
    from feedvib.control.feedforward import distance_grid_mm
    from feedvib.train.settle_choice import choose_feedforward

    rig = _near_nyquist_rig()
    choice = choose_feedforward(rig, 0.2, distance_grid_mm(rig, 6), n_moves=24)
    assert not any(c.eligible for c in choice.candidates if c.settle_damping > 0)
    robust = next(c for c in choice.candidates if c.kind == "robust")
    assert robust.eligible
    assert choice.chosen.kind in SHAPED_PLAN_KINDS and choice.chosen.eligible
    assert choice.chosen.nominal_settling_s < 0.95 * robust.nominal_settling_s
    assert choice.planner.kind == choice.chosen.kind and choice.planner.settle is None


def test_the_shaped_kinds_are_settings_and_bad_ones_are_refused() -> None:
    assert set(SHAPED_PLAN_KINDS) <= set(FEEDFORWARD_KINDS)
    for kind in SHAPED_PLAN_KINDS:
        TrainConfig(feedforward=kind).validate()
        assert planner_for(RIG, {"feedforward": kind}).kind == kind
    with pytest.raises(ConfigError, match="feedforward must be one of"):
        TrainConfig(feedforward="zvdd").validate()
    with pytest.raises(ConfigError, match="settle_damping applies"):
        TrainConfig(feedforward="zv", settle_damping=0.1).validate()
    with pytest.raises(ConfigError, match="shaper must be one of"):
        ShapedPlanner(RIG, "um-zv")
    with pytest.raises(ConfigError, match="plan kind must be one of"):
        MovePlanner(RIG, kind="zvdd")


def test_a_shaped_kind_round_trips_through_the_policy_file(tmp_path: Path) -> None:
    """Trained for a handful of steps on ``feedforward=mzv``: the deployed policy (eval,
    export-policy) and distil's teacher plan the same trapezoid."""
    from feedvib.evaluate.inference import load_deployed_policy
    from feedvib.policy_file import load_policy
    from feedvib.train.distil import deployed_teacher
    from feedvib.train.ppo_lstm import train

    run = tmp_path / "mzv"
    train(TrainConfig(run_dir=str(run), total_steps=200, n_envs=4, n_steps=50,
                      batch_size=100, n_epochs=1, lstm_hidden_size=16, net_arch=[16],
                      eval_every_steps=200, eval_episodes=4, checkpoint_every_steps=200,
                      plot_moves=0, feedforward_grid=2, feedforward="mzv"),
          rig=RIG.replace(randomize=dataclasses.replace(reference_rig().randomize)),
          progress=False)
    assert load_policy(run).meta["train"]["feedforward"] == "mzv"
    deployed = load_deployed_policy(run)
    assert isinstance(deployed, FeedforwardPolicy)
    assert isinstance(deployed.planner.planner, ShapedPlanner)
    assert deployed.planner.planner.kind == "mzv"
    np.testing.assert_allclose(deployed.plan(150.0), make_policy("mzv", RIG).plan(150.0),
                               rtol=0, atol=1e-9)
    teacher = deployed_teacher(load_policy(run), RIG)
    assert teacher.planner.kind == "mzv"
