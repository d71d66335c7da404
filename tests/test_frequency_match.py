"""The adaptive settle regulator (feedvib.control.frequency_match): the scaled predictions
against the planner's own simulation, the estimate against the true frequency factor, and
the settling it buys with the frequencies off."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedvib.config import ModeParams, RandomizeParams, reference_rig
from feedvib.control.feedforward import MovePlanner, planner_for
from feedvib.control.frequency_match import FrequencyMatch, scaled_deflections_mm
from feedvib.control.moves import model_plant
from feedvib.control.settle import ADAPT_SCALES, SettleGains
from feedvib.envs import FeedDriveVecEnv
from feedvib.envs.feedforward import FeedforwardVecEnv
from feedvib.plant.model import OUT_DEFLECTION
from feedvib.train.config import TrainConfig
from feedvib.train.settle_choice import plan_label, simulate_plans

GRID_MM = np.geomspace(20.0, 400.0, 6)


def _axis(freq_hz: float = 7.6, damping: float = 0.006):
    """Like family axis 205's first mode: 7.6 Hz, ζ 0.006, a 6 ms loop, 6 ms latency."""
    base = reference_rig()
    return base.replace(modes=(ModeParams(freq_hz=freq_hz, damping=damping, gain=1.0),),
                        axis=dataclasses.replace(base.axis, tau_v_s=0.006,
                                                 accel_limit_mm_s2=19590.0),
                        sensors=dataclasses.replace(base.sensors, camera_fps=120.0,
                                                    camera_latency_s=0.006),
                        randomize=RandomizeParams())


def _shifted(rig, factor: float):
    return rig.replace(modes=tuple(dataclasses.replace(m, freq_hz=m.freq_hz * factor)
                                   for m in rig.modes))


def test_scaled_predictions_are_the_model_with_its_frequencies_scaled() -> None:
    rig = _axis()
    move = MovePlanner(rig).planner.solve(150.0)
    n_cycles = len(move.deflection_mm) + 200  # past the plan's end: the ringing goes on
    scaled = scaled_deflections_mm(rig, move.commands_mm_s, np.array([0.8, 1.0, 1.2]),
                                   n_cycles)
    assert scaled.shape == (3, n_cycles + 1)
    np.testing.assert_allclose(scaled[1, :len(move.deflection_mm)], move.deflection_mm,
                               atol=1e-9)
    for row, factor in ((0, 0.8), (2, 1.2)):  # one plant of the shifted model, step by step
        plant = model_plant(_shifted(rig, factor))
        plant.reset(0.0)
        k = plant.cycles_per_step
        expected = [np.zeros(1)]
        for command in np.concatenate([move.commands_mm_s, np.zeros(-(-n_cycles // k))]):
            expected.append(plant.step(np.array([command]),
                                       np.arange(1, k + 1))[0, :, OUT_DEFLECTION])
        np.testing.assert_allclose(scaled[row], np.concatenate(expected)[:n_cycles + 1],
                                   atol=1e-9)
    # The model's plan leaves its own plant at rest, not the shifted ones.
    assert np.abs(scaled[1, -200:]).max() < 1e-3 < np.abs(scaled[0, -200:]).max()


def test_the_match_picks_the_least_squared_difference_and_the_model_on_a_tie() -> None:
    match = FrequencyMatch(np.array([0.9, 1.0, 1.1]), 3)
    assert list(match.best_scale()) == [1.0, 1.0, 1.0]  # nothing seen yet
    predicted = np.array([[1.0, 2.0, 3.0]] * 3)
    match.add(np.array([1.1, 2.9, np.nan]), predicted, np.array([True, True, True]))
    match.add(np.array([5.0, 5.0, 5.0]), predicted, np.array([False, False, False]))
    assert list(match.best_scale()) == [0.9, 1.1, 1.0]  # a NaN sample never counts
    match.reset(np.array([0]))
    assert match.best_scale()[0] == 1.0


def _estimates_and_settling(rig, factor: float, adapt: bool, n: int = 16
                            ) -> tuple[np.ndarray, float]:
    """Each move's estimate when its regulator starts, and the median settling, s."""
    gains = SettleGains.for_model(rig, 0.2, 4.0, lead=True, adapt=adapt)
    lead = rig.timing.command_lead_cycles
    planner = MovePlanner(rig, GRID_MM, settle=gains).with_command_lead(lead)
    env = FeedforwardVecEnv(FeedDriveVecEnv(_shifted(rig, factor), n, seed=1,
                                            distance_grid_mm=GRID_MM, randomize=False,
                                            command_lead_cycles=lead), planner, tell_rooms=True)
    env.reset()
    tracker = env.tracker
    estimates = np.full(n, np.nan)
    done_at = np.full(n, np.nan)
    for _ in range(rig.task.horizon_steps):
        acting = tracker.step >= tracker.n_steps + gains.quiet_steps
        if adapt:
            first = acting & np.isnan(estimates)
            estimates[first] = tracker.frequency_match.best_scale()[first]
        _, _, dones, infos = env.step(np.zeros((n, 1), dtype=np.float32))
        for i in np.flatnonzero(dones & np.isnan(done_at)):
            done_at[i] = infos[i]["settling_time_s"] if infos[i]["is_success"] else np.inf
        if not np.isnan(done_at).any():
            break
    env.close()
    return estimates, float(np.median(done_at))


@pytest.mark.parametrize("factor", [0.8, 1.0, 1.2])
def test_the_plan_shows_the_true_frequency_and_the_regulator_damps_at_it(factor: float) -> None:
    rig = _axis()
    estimates, adaptive_s = _estimates_and_settling(rig, factor, adapt=True)
    # Every move's estimate is the grid's factor nearest the truth, or its neighbour.
    assert np.all(np.abs(estimates - factor) <= 0.05 + 1e-9), estimates
    _, fixed_s = _estimates_and_settling(rig, factor, adapt=False)
    step_s = rig.timing.control_step_s
    if factor == 1.0:
        assert adaptive_s == pytest.approx(fixed_s, abs=step_s)
    else:  # measured: 2.14 → 1.41 s at −20 %, 1.52 → 1.20 s at +20 % on axis 205's model
        assert adaptive_s <= fixed_s - 0.2, (adaptive_s, fixed_s)


def test_an_adaptive_regulator_is_a_setting_the_choice_and_the_policy_file_carry() -> None:
    rig = _axis()
    gains = SettleGains.for_model(rig, 0.2, 4.0, lead=True, adapt=True)
    assert 1.0 in gains.frequency_scales and set(gains.frequency_scales) <= set(ADAPT_SCALES)
    assert SettleGains.for_model(rig, 0.2, 4.0, lead=True).frequency_scales == ()
    # A lead stays conditioned only where sin ωh ≥ 0.4: a 19 Hz mode loses the upper factors.
    fast = SettleGains.for_model(_axis(19.0), 0.1, 4.0, lead=True, adapt=True)
    assert max(fast.frequency_scales) < 1.25 and 1.0 in fast.frequency_scales
    settings = dataclasses.replace(TrainConfig(), feedforward="optimal", settle_damping=0.2,
                                   settle_bandwidth_per_s=4.0, settle_lead=True,
                                   settle_adapt=True).to_dict()
    assert planner_for(rig, settings).settle == gains
    settings.pop("settle_adapt")  # a policy file from before the setting
    assert planner_for(rig, settings).settle.frequency_scales == ()
    assert plan_label("optimal", 0.2, 4.0, True, 1.0, True) == \
        "optimal + settle ζ 0.2, 4/s, lead, adaptive"


def test_the_choice_simulates_the_adaptive_regulator_as_deployed() -> None:
    """``simulate_plans`` plays the tracker the deployed policy uses, so the adaptive
    candidate's numbers in the choice are the adaptive regulator's."""
    rig = _axis()
    planner = MovePlanner(rig, GRID_MM)
    fixed = simulate_plans(rig, planner.with_settle(
        SettleGains.for_model(rig, 0.2, 4.0, lead=True)), (0.8,), 16)
    adaptive = simulate_plans(rig, planner.with_settle(
        SettleGains.for_model(rig, 0.2, 4.0, lead=True, adapt=True)), (0.8,), 16)
    assert adaptive[0][0] >= 0.98
    assert adaptive[1][0] <= fixed[1][0] - 0.2, (adaptive, fixed)
