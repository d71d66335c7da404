"""The time-optimal move: exact rest on the model, limits kept, never slower than the shapers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.control.moves import model_plant, simulate_commands
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.policies import make_policy
from feedvib.envs import FeedDriveEnv
from feedvib.envs.rollout import rollout
from feedvib.errors import ConfigError
from feedvib.metrics import trajectory_metrics

DISTANCES = [20.0, 63.0, -150.0, 310.0]


@pytest.fixture(scope="module")
def planner() -> OptimalPlanner:
    return OptimalPlanner(reference_rig())


@pytest.mark.parametrize("distance", DISTANCES)
def test_model_comes_to_rest_at_the_target(planner, distance):
    cfg = reference_rig()
    move = planner.solve(distance)
    assert np.all(np.abs(move.commands_mm_s) <= cfg.limits.velocity_mm_s + 1e-9)
    # Replayed on the simulator and left alone for another second: nothing moves.
    states = simulate_commands(model_plant(cfg), move.commands_mm_s, tail_steps=50)[0]
    tail = states[move.n_steps:]
    assert np.abs(tail[:, 0] - distance).max() < 1e-5
    assert np.abs(tail[:, 1]).max() < 1e-4
    deflection = tail[:, 2::2].sum(axis=1)
    assert np.abs(deflection).max() < 1e-5 < cfg.task.vibration_tol_mm
    assert move.verify_error < 1e-5


def test_linear_variant_never_saturates():
    cfg = reference_rig()
    linear = OptimalPlanner(cfg, use_saturation=False)
    for distance in (20.0, 200.0):
        move = linear.solve(distance)
        assert np.all(linear.regime_pattern(move.commands_mm_s) == 0)
        assert move.verify_error < 1e-5
        # Using the acceleration limit can only help.
        assert OptimalPlanner(cfg).solve(distance).n_steps <= move.n_steps


def test_direction_symmetry_and_cache(planner):
    up, down = planner.solve(137.0), planner.solve(-137.0)
    np.testing.assert_allclose(down.commands_mm_s, -up.commands_mm_s, atol=1e-6)
    assert planner.solve(137.0) is up


def test_two_mode_model_is_calmed_too():
    cfg = reference_rig()
    cfg = cfg.replace(modes=(cfg.modes[0], dataclasses.replace(cfg.modes[0], freq_hz=31.0,
                                                               damping=0.01, gain=0.3)))
    move = OptimalPlanner(cfg).solve(90.0)
    states = simulate_commands(model_plant(cfg), move.commands_mm_s, tail_steps=20)[0]
    assert np.abs(states[move.n_steps:, 2:]).max() < 1e-4


def test_non_finite_distance_is_refused(planner):
    with pytest.raises(ConfigError):
        planner.solve(float("nan"))


@pytest.fixture(scope="module")
def settling() -> dict[str, list[float]]:
    """Settling time of every method on the (nominal = model) rig, through the env."""
    cfg = reference_rig()
    env = FeedDriveEnv(cfg, randomize=False)
    out: dict[str, list[float]] = {}
    for method in ("optimal", "zv", "mzv", "unshaped"):
        policy = make_policy(method, cfg)
        out[method] = [
            trajectory_metrics(rollout(env, policy, seed=1, options={
                "start_mm": 250.0 - d / 2, "target_mm": 250.0 + d / 2})).settling_time_s
            for d in DISTANCES]
    return out


def test_optimal_settles_no_later_than_the_shapers(settling):
    optimal = np.array(settling["optimal"])
    assert np.isfinite(optimal).all()
    for method in ("zv", "mzv", "unshaped"):
        assert np.all(optimal <= np.array(settling[method])), method


def test_envelope_aware_move_is_never_clamped_near_a_soft_limit(planner):
    from feedvib.control.policies import ReplayPolicy

    cfg = reference_rig()
    env = FeedDriveEnv(cfg, randomize=False)
    start, target = 372.8, cfg.limits.soft_min_mm + 1.0  # a draw of `sim compare`
    aware = planner.solve(target - start, start_mm=start)
    blind = planner.solve(target - start)
    runs = {}
    for name, move in (("aware", aware), ("blind", blind)):
        trajectory = rollout(env, ReplayPolicy(cfg, move.commands_mm_s), seed=0,
                             options={"start_mm": start, "target_mm": target})
        runs[name] = (trajectory, trajectory_metrics(trajectory))
    played = runs["aware"][0].command_mm_s[:aware.n_steps]
    # Only the float32 action rounding separates plan and applied command.
    np.testing.assert_allclose(played, aware.commands_mm_s, atol=1e-3)
    assert np.abs(runs["blind"][0].command_mm_s[:blind.n_steps] - blind.commands_mm_s).max() > 1
    assert runs["aware"][1].settling_time_s < runs["blind"][1].settling_time_s
    with pytest.raises(ConfigError):
        planner.solve(-400.0, start_mm=300.0)


@settings(max_examples=6, deadline=None)
@given(start=st.floats(6.0, 494.0), target=st.floats(6.0, 494.0))
def test_envelope_aware_moves_stay_inside_the_envelope(planner, start, target):
    from feedvib.safety import Braking, clamp_velocity

    assume(abs(target - start) >= 1.0)
    cfg = reference_rig()
    move = planner.solve(target - start, start_mm=start)
    states = simulate_commands(model_plant(cfg), move.commands_mm_s, tail_steps=0,
                               start_mm=start)[0]
    axis = cfg.axis
    clamped = clamp_velocity(move.commands_mm_s, states[:-1, 0], cfg.limits,
                             Braking.of_axis(axis, cfg.timing.control_step_s), states[:-1, 1],
                             0.0)
    np.testing.assert_allclose(clamped, move.commands_mm_s, atol=1e-6)
    assert abs(states[-1, 0] - target) < 1e-5 and np.abs(states[-1, 1:]).max() < 1e-4


def test_a_step_saturated_in_every_cycle_is_planned():
    # A stiff, lightly damped mode (as a short, noisy fit may report) makes the shaper
    # seeds of the search saturate the drive for a whole control step.
    cfg = reference_rig()
    cfg = cfg.replace(modes=(dataclasses.replace(cfg.modes[0], freq_hz=62.9, damping=0.003,
                                                 gain=2.38),))
    planner = OptimalPlanner(cfg)
    move = planner.solve(100.0)
    assert int(np.abs(planner.regime_pattern(move.commands_mm_s)).max()) <= planner.cycles
    states = simulate_commands(model_plant(cfg), move.commands_mm_s, tail_steps=20)[0]
    assert np.abs(states[move.n_steps:, 0] - 100.0).max() < 1e-4
    assert np.abs(states[move.n_steps:, 2:]).max() < 1e-4


@settings(max_examples=6, deadline=None)
@given(order=st.permutations([5.0, 18.0, 19.0, 60.0, 61.0, 240.0]))
def test_length_search_does_not_depend_on_what_was_solved_before(order):
    """The all-lag search starts from the lengths of neighbouring distances solved earlier;
    in any order it finds what a fresh planner finds, and one step fewer is infeasible."""
    cfg = reference_rig()
    hinted = OptimalPlanner(cfg, use_saturation=False)
    for distance in order:
        n = hinted._search_linear(distance, None)
        assert n == OptimalPlanner(cfg, use_saturation=False)._search_linear(distance, None)
        if n > 1:
            assert hinted._solve(distance, np.zeros(n - 1, dtype=int), False, None) is None
