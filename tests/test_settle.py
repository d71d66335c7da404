"""The settle regulator (feedvib.control.settle) and feedforward=auto's choice
(feedvib.train.settle_choice): closed-form gains, the damping it adds measured on the
simulated plant, the tracker's use of it, and the choice on a slow and a fast axis."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import ModeParams, RandomizeParams, reference_rig
from feedvib.control.feedforward import MovePlanner, distance_grid_mm, planner_for
from feedvib.control.plan_tracker import PlanTracker
from feedvib.control.settle import (
    LIMIT_FRACTION,
    MIN_LEAD_CONDITION,
    SettleGains,
    SettleRegulator,
    lead_is_usable,
)
from feedvib.errors import ConfigError
from feedvib.train.config import TrainConfig
from feedvib.train.settle_choice import (
    DEFAULT_SLACK,
    CandidateResult,
    choice_shifts,
    choice_trade,
    choose_feedforward,
    pick_candidate,
    plan_label,
    simulate_plans,
)


def _rig(freq_hz: float, damping: float, latency_s: float = 0.004, tau_s: float = 0.004,
         gain: float = 1.0):
    base = reference_rig()
    return base.replace(modes=(ModeParams(freq_hz=freq_hz, damping=damping, gain=gain),),
                        axis=dataclasses.replace(base.axis, tau_v_s=tau_s),
                        sensors=dataclasses.replace(base.sensors, camera_latency_s=latency_s),
                        randomize=RandomizeParams())


def _detuned(rig, factor: float):
    return rig.replace(modes=tuple(dataclasses.replace(m, freq_hz=m.freq_hz * factor)
                                   for m in rig.modes))


def test_gains_follow_the_closed_form_for_the_slowest_mode() -> None:
    rig = _rig(5.0, 0.01, gain=0.8).replace(
        modes=(ModeParams(freq_hz=31.0, damping=0.02, gain=0.3),
               ModeParams(freq_hz=5.0, damping=0.01, gain=0.8)))
    gains = SettleGains.for_model(rig, 0.25, 6.0)
    assert gains.deflection_gain_per_s == pytest.approx(2 * 0.25 * 2 * math.pi * 5.0 / 0.8)
    assert gains.position_gain_per_s == 6.0
    assert gains.limit_mm_s == pytest.approx(LIMIT_FRACTION * rig.limits.velocity_mm_s)


@pytest.mark.parametrize("damping, bandwidth", [(-0.1, 4.0), (0.2, -1.0), (math.nan, 4.0),
                                                (0.2, math.inf)])
def test_bad_gains_are_refused(damping: float, bandwidth: float) -> None:
    with pytest.raises(ConfigError, match="settle_"):
        SettleGains.for_model(_rig(5.0, 0.01), damping, bandwidth)


def test_the_command_is_the_law_clipped_to_its_limit() -> None:
    regulator = SettleRegulator(SettleGains(10.0, 4.0, 30.0))
    command = regulator.command_mm_s(np.array([1.0, 0.0, 5.0, -5.0, np.nan]),
                                     np.array([0.5, -2.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(command[:4], [10.0 - 2.0, 8.0, 30.0, -30.0])
    assert math.isnan(command[4])


def _ring_after_plan(rig, truth, settle: SettleGains | None, n: int = 8):
    """Moves planned on ``rig`` played on ``truth`` (no correction): the true deflection
    after each plan has ended, and the final position errors."""
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.envs.feedforward import FeedforwardVecEnv

    grid = np.array([150.0])
    planner = MovePlanner(rig, grid, settle=settle)
    env = FeedforwardVecEnv(FeedDriveVecEnv(truth, n, seed=3, distance_grid_mm=grid,
                                            randomize=False), planner)
    env.reset()
    n_plan = planner.plan(150.0).n_steps
    batch = env.venv.batch
    deflection = []
    for _ in range(rig.task.horizon_steps - 1):
        env.step(np.zeros((n, 1), dtype=np.float32))
        deflection.append(batch.plant.deflection_mm.copy())
    error = batch.plant.position_mm - batch.target_mm
    return np.array(deflection)[n_plan + 2:], error


def _decay_ratio(deflection: np.ndarray, freq_hz: float, step_s: float) -> float:
    """The damping ratio fitted to the RMS envelope over successive periods (all moves)."""
    per_period = max(1, int(round(1 / (freq_hz * step_s))))
    n_periods = len(deflection) // per_period
    rms = [np.sqrt(np.mean(deflection[k * per_period:(k + 1) * per_period] ** 2))
           for k in range(n_periods)]
    slope = np.polyfit(np.arange(n_periods), np.log(rms), 1)[0]  # log amplitude per period
    return -slope / (2 * math.pi)


def test_the_regulator_adds_about_the_damping_it_is_asked_for() -> None:
    # A 2 Hz mode: the loop's delay (≈ 25 ms) is 0.3 rad of its period, so the added damping
    # should be close to the asked-for one (cos 0.3 ≈ 0.95); the plan made for 2.4 Hz leaves
    # the 2 Hz plant ringing after the move.
    model = _rig(2.4, 0.005)
    truth = _detuned(model, 1 / 1.2)
    step_s = model.timing.control_step_s
    free, _ = _ring_after_plan(model, truth, None)
    assert _decay_ratio(free[:100], 2.0, step_s) == pytest.approx(0.005, abs=0.004)
    damped, error = _ring_after_plan(model, truth, SettleGains.for_model(model, 0.05, 2.0))
    # Asked for relative to the model's 2.4 Hz: 2·0.05·ω_model / ω_true more at 2 Hz.
    expected = 0.005 + 0.05 * 1.2
    measured = _decay_ratio(damped[:100], 2.0, step_s)
    assert 0.7 * expected <= measured <= 1.15 * expected
    # The position term brought the carriage back to the target it was pushed from.
    assert np.max(np.abs(error)) < 0.5


def test_the_tracker_plays_the_plan_then_the_regulator_on_the_unplanned_deflection() -> None:
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.task import deflection_window_from_observation, position_error_from_observation

    model = _rig(8.0, 0.01)
    truth = _detuned(model, 0.85)
    grid = np.array([120.0])
    gains = SettleGains.for_model(model, 0.3, 8.0, lead=True)
    plain = MovePlanner(model, grid)
    tracked = {"off": PlanTracker(plain, 4), "on": PlanTracker(plain.with_settle(gains), 4)}
    env = FeedDriveVecEnv(truth, 4, seed=1, distance_grid_mm=grid, randomize=False)
    obs = env.reset()
    sign = -np.sign(position_error_from_observation(obs))
    for tracker in tracked.values():
        tracker.start(obs)
    plan = plain.plan(120.0)
    n_plan = plan.n_steps
    sensed = np.append(plan.sensed_deflection_mm, 0.0)  # the model rests after the plan
    regulator = SettleRegulator(gains)
    for step in range(n_plan + 30):
        for tracker in tracked.values():
            tracker.features(obs)
        off = tracked["off"].action(np.zeros(4))
        on = tracked["on"].action(np.zeros(4))
        if step < n_plan + gains.quiet_steps:
            # Silent during the plan, and until its samples were all taken after the end.
            np.testing.assert_array_equal(on, off)
        else:
            window = deflection_window_from_observation(obs, model.task)
            expected = regulator.command_mm_s(
                window[:, -1] - sign * sensed[min(step, len(sensed) - 1)],
                position_error_from_observation(obs),
                window[:, -2] - sign * sensed[min(step - 1, len(sensed) - 1)],
                model.timing.control_step_s) / model.limits.velocity_mm_s
            np.testing.assert_allclose(on, np.clip(off + expected, -1, 1), atol=1e-12)
        obs, _, _, _ = env.step(on)
    assert np.abs(off).max() == 0.0  # the plan alone commands nothing after its end
    assert gains.quiet_steps == 2  # 4 ms latency + a 120 fps frame: 1 step, and the lead's 1


@pytest.mark.parametrize("freq_hz, lead_s", [(4.0, 0.03), (12.0, 0.03), (18.0, 0.01)])
def test_the_lead_predicts_a_sinusoid_at_the_model_frequency_exactly(freq_hz: float,
                                                                     lead_s: float) -> None:
    omega, h = 2 * math.pi * freq_hz, 0.02
    regulator = SettleRegulator(SettleGains(1.0, 0.0, 1e9, omega, lead_s))
    phase = np.linspace(0, 2 * math.pi, 7)
    now = 1.7 * np.cos(phase)
    before = 1.7 * np.cos(phase - omega * h)
    ahead = 1.7 * np.cos(phase + omega * lead_s)
    predicted = regulator.command_mm_s(now, np.zeros(7), before, h)
    np.testing.assert_allclose(predicted, ahead, atol=1e-9)
    with pytest.raises(ValueError, match="previous deflection"):
        regulator.command_mm_s(now, np.zeros(7))


def test_a_lead_is_refused_where_the_two_samples_can_not_give_it() -> None:
    # sin ωh at 20 ms steps: 24 Hz 0.13, 3.0 Hz 0.37 (under the floor), 4.1 Hz 0.49, 12 Hz 0.95.
    for freq_hz in (24.0, 3.0):
        assert not lead_is_usable(_rig(freq_hz, 0.01))
        with pytest.raises(ConfigError, match="settle lead"):
            SettleGains.for_model(_rig(freq_hz, 0.01), 0.1, 4.0, lead=True)
    for freq_hz in (4.1, 12.0):
        assert SettleGains.for_model(_rig(freq_hz, 0.01), 0.1, 4.0, lead=True).lead_s > 0
    assert math.sin(2 * math.pi * 3.0 * 0.02) < MIN_LEAD_CONDITION < math.sin(
        2 * math.pi * 4.1 * 0.02)


def test_planner_for_reads_the_settle_gains_and_old_files_have_none() -> None:
    model = _rig(8.0, 0.01)
    settings = {**TrainConfig(feedforward="optimal", settle_damping=0.3,
                              settle_bandwidth_per_s=8.0, settle_lead=True).to_dict()}
    planner = planner_for(model, settings)
    assert planner.settle == SettleGains.for_model(model, 0.3, 8.0, lead=True)
    old = {"feedforward": "optimal"}
    assert planner_for(model, old).settle is None


@pytest.mark.parametrize("settings, match", [
    ({"settle_damping": -0.1, "feedforward": "optimal"}, "settle_damping"),
    ({"settle_bandwidth_per_s": math.nan}, "settle_bandwidth"),
    ({"settle_damping": 0.2, "feedforward": "none"}, "settle_damping applies"),
    ({"settle_damping": 0.2}, "settle_damping applies"),  # auto chooses it itself
    ({"feedforward_choice_slack": -0.1}, "feedforward_choice_slack"),
    ({"feedforward_choice_slack": math.inf}, "feedforward_choice_slack"),
])
def test_train_config_refuses_bad_settle_settings(settings: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TrainConfig(**settings).validate()


def test_choice_shifts_span_the_detune() -> None:
    assert choice_shifts(0.2) == pytest.approx((0.8, 0.9, 1.0, 1.1, 1.2))


SHIFTS = (0.8, 0.9, 1.0, 1.1, 1.2)


def _candidate(medians: tuple[float, ...], success: float = 1.0, damping: float = 0.1
               ) -> CandidateResult:
    return CandidateResult("optimal" if damping else "robust", damping, 4.0 if damping else 0.0,
                           False, 1.0, SHIFTS, (success,) * len(SHIFTS), medians)


def test_pick_candidate_trades_nominal_speed_for_speed_off_the_model_within_the_slack() -> None:
    robust = _candidate((1.06,) * 5, damping=0.0)  # calm everywhere, 23 % slower nominal
    quick = _candidate((1.29, 1.46, 0.86, 1.79, 2.01))  # fastest nominal, mean 1.48
    steady = _candidate((1.44, 1.32, 0.88, 1.40, 1.46))  # a step slower, mean 1.30
    fastest_but_fails = _candidate((0.80,) * 5, success=0.9)
    candidates = [robust, quick, steady, fastest_but_fails]
    # 3 %: 0.86 + max(0.02, 0.026) → quick and steady count, steady is faster off the model.
    assert pick_candidate(candidates, 0.03, 0.02) == 2
    # 25 %: the robust move is within 1.075 s and has the lowest mean of all.
    assert pick_candidate(candidates, 0.25, 0.02) == 0
    # No slack and a shorter step: only the fastest nominal counts.
    assert pick_candidate(candidates, 0.0, 0.001) == 1
    # None eligible: all of them are judged, the failing one too.
    failing = [dataclasses.replace(c, success_rate=(0.5,) * 5) for c in candidates]
    assert pick_candidate(failing, 0.03, 0.02) == 3
    with pytest.raises(ValueError, match="no feed-forward candidates"):
        pick_candidate([], 0.03, 0.02)


def test_the_default_slack_buys_calm_off_the_model_for_a_few_percent_on_it() -> None:
    # Family axis 42's choice table (18 Hz, a 2nd-order loop): the regulator is 3 steps
    # faster on the model and more than twice as slow at −20 %.
    robust = _candidate((0.82,) * 5, damping=0.0)
    regulator = _candidate((1.76, 1.16, 0.76, 1.00, 1.14), damping=0.05)
    assert TrainConfig().feedforward_choice_slack == DEFAULT_SLACK
    assert pick_candidate([robust, regulator], DEFAULT_SLACK, 0.02) == 0
    assert pick_candidate([robust, regulator], 0.03, 0.02) == 1  # the old default
    # A robust move 12 % slower than the regulator stays out of the window.
    slower = _candidate((0.76 * 1.12,) * 5, damping=0.0)
    assert pick_candidate([slower, regulator], DEFAULT_SLACK, 0.02) == 1


def test_choice_trade_says_what_the_pick_gave_up_on_the_model() -> None:
    robust = _candidate((0.82,) * 5, damping=0.0)
    regulator = _candidate((1.76, 1.16, 0.76, 1.00, 1.14), damping=0.05)
    failing = _candidate((0.70,) * 5, success=0.5)  # faster, but not eligible
    text = choice_trade([robust, regulator, failing], robust)
    # 0.82 / 0.76 − 1 = 7.9 %; mean 1.164 / 0.82 = 1.42×.
    assert text == ("8 % slower on the model than optimal + settle ζ 0.05, 4/s, 1.42× faster "
                    "on average with its frequencies × 0.8–1.2")
    assert choice_trade([robust, regulator, failing], regulator) == ""
    assert choice_trade([failing], failing) == ""


def test_pick_candidate_counts_a_move_that_blew_up_as_never_settling() -> None:
    # On a surrogate far from its truth a regulator gain can blow up on the model: NaN.
    robust = _candidate((1.2,) * 5, success=0.5, damping=0.0)
    blown = _candidate((float("nan"),) * 5, success=0.0)
    settles = _candidate((1.5, 1.4, 1.3, 1.4, 1.5), success=0.5)
    assert pick_candidate([robust, blown, settles], 0.03, 0.02) == 0
    assert pick_candidate([blown, settles], 0.03, 0.02) == 1
    assert pick_candidate([blown, blown], 0.03, 0.02) == 0


_medians = st.lists(st.floats(0.5, 3.0), min_size=5, max_size=5).map(tuple)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(_medians, st.booleans()), min_size=1, max_size=8),
       st.floats(0.0, 0.5), st.floats(0.0, 0.5))
def test_pick_candidate_takes_the_best_mean_in_the_window_and_more_slack_never_hurts_it(
        drawn: list, slack: float, more: float) -> None:
    candidates = [_candidate(m, 1.0 if ok else 0.5) for m, ok in drawn]
    chosen = pick_candidate(candidates, slack, 0.02)
    pool = [c for c in candidates if c.eligible] or candidates
    assert candidates[chosen] in pool
    fastest = min(c.nominal_settling_s for c in pool)
    window = [c for c in pool
              if c.nominal_settling_s <= fastest + max(0.02, slack * fastest)]
    assert candidates[chosen] in window
    mean = float(np.mean(candidates[chosen].median_settling_s))
    assert all(mean <= float(np.mean(c.median_settling_s)) for c in window)
    wider = pick_candidate(candidates, slack + more, 0.02)
    assert float(np.mean(candidates[wider].median_settling_s)) <= mean


def test_auto_chooses_the_regulator_on_a_slow_axis_and_the_robust_move_on_a_fast_one() -> None:
    slow = _rig(4.0, 0.01)
    choice = choose_feedforward(slow, 0.2, distance_grid_mm(slow, 6), n_moves=24)
    by_label = {c.label: c for c in choice.candidates}
    robust = by_label["robust"]
    assert robust.eligible  # calm over ±20 % by construction
    assert choice.chosen.kind == "optimal" and choice.chosen.settle_damping > 0
    assert choice.planner.settle is not None
    # Faster than the robust move on the model, and settling every shift.
    assert choice.chosen.nominal_settling_s < 0.9 * robust.nominal_settling_s
    assert min(choice.chosen.success_rate) >= 0.98
    # A 22 Hz mode behind a 7 ms camera and an 11 ms velocity loop: feedback excites it.
    fast = _rig(22.0, 0.006, latency_s=0.007, tau_s=0.011)
    choice = choose_feedforward(fast, 0.2, distance_grid_mm(fast, 6), n_moves=24)
    assert choice.chosen.kind == "robust" and choice.planner.settle is None
    assert not any(c.eligible for c in choice.candidates if c.settle_damping > 0)


def test_make_planner_refuses_an_unresolved_auto_and_resolve_resolves_it() -> None:
    from feedvib.train import build
    from feedvib.train.build import make_planner, resolve_feedforward

    build._CHOICES.clear()  # another test may have made this choice in this process
    model = _rig(4.0, 0.01)
    config = TrainConfig(feedforward_grid=4, feedforward_choice_moves=8)
    with pytest.raises(ConfigError, match="resolved"):
        make_planner(config, model)
    resolved, planner, choice = resolve_feedforward(config, model)
    assert resolved.feedforward == choice.chosen.kind == planner.kind
    assert resolved.settle_damping == choice.chosen.settle_damping
    # Timed for the model's command delay, as training runs (command_lead).
    assert planner.command_lead_cycles == model.timing.command_lead_cycles > 0
    assert planner_for(model, resolved.to_dict()).with_command_lead(
        planner.command_lead_cycles).settle == planner.settle
    assert not choice.reused and choice.choosing_s > 0
    # The same model and choice settings again (another training seed): the first choice,
    # taken without solving anything.
    again, planner_again, reused = resolve_feedforward(
        dataclasses.replace(config, seed=config.seed + 1), model)
    assert reused.reused and reused.choosing_s == 0.0 and planner_again is planner
    assert reused.chosen == choice.chosen and again.feedforward == resolved.feedforward
    # Another model, or another slack, is chosen anew; the slack reaches the pick.
    _, _, other = resolve_feedforward(config, _rig(4.4, 0.01))
    assert not other.reused
    _, _, wider = resolve_feedforward(dataclasses.replace(config, feedforward_choice_slack=1.0),
                                      model)
    assert not wider.reused
    assert wider.candidates[pick_candidate(wider.candidates, 1.0, 0.02)] == wider.chosen
    assert np.mean(wider.chosen.median_settling_s) <= np.mean(choice.chosen.median_settling_s)
    # Settings that are not auto pass through, with their planner.
    fixed = TrainConfig(feedforward="robust", feedforward_grid=4)
    same, robust, none = resolve_feedforward(fixed, model)
    assert same is fixed and robust.kind == "robust" and none is None


def test_a_lead_fraction_scales_the_prediction_and_a_bad_one_is_refused() -> None:
    model = _rig(8.0, 0.01)
    whole = SettleGains.for_model(model, 0.2, 4.0, lead=True)
    half = SettleGains.for_model(model, 0.2, 4.0, lead=True, lead_fraction=0.5)
    assert half.lead_s == pytest.approx(0.5 * whole.lead_s)
    assert half.deflection_gain_per_s == whole.deflection_gain_per_s
    # Without a lead the fraction has nothing to scale.
    assert SettleGains.for_model(model, 0.2, 4.0, lead_fraction=0.5).lead_s == 0.0
    for fraction in (0.0, 1.5, math.nan):
        with pytest.raises(ConfigError, match="settle_lead_fraction"):
            SettleGains.for_model(model, 0.2, 4.0, lead=True, lead_fraction=fraction)
        with pytest.raises(ConfigError, match="settle_lead_fraction"):
            TrainConfig(settle_lead_fraction=fraction).validate()


def test_planner_for_reads_the_lead_fraction_and_old_files_lead_over_the_whole_delay() -> None:
    model = _rig(8.0, 0.01)
    settings = {"feedforward": "optimal", "settle_damping": 0.2,
                "settle_bandwidth_per_s": 4.0, "settle_lead": True}
    assert planner_for(model, settings).settle == SettleGains.for_model(model, 0.2, 4.0, True)
    halved = planner_for(model, {**settings, "settle_lead_fraction": 0.5}).settle
    assert halved == SettleGains.for_model(model, 0.2, 4.0, True, 0.5)


def test_the_plan_label_names_the_lead_fraction() -> None:
    assert plan_label("robust", 0.0, 0.0, False) == "robust"
    assert plan_label("optimal", 0.2, 4.0, True) == "optimal + settle ζ 0.2, 4/s, lead"
    assert plan_label("optimal", 0.2, 4.0, True, 0.5) == "optimal + settle ζ 0.2, 4/s, lead × 0.5"
    assert plan_label("optimal", 0.2, 4.0, False, 0.5) == "optimal + settle ζ 0.2, 4/s"


def _family_axis(mode: ModeParams, tau_s: float, tau_accel_s: float, accel_limit_mm_s2: float,
                 latency_s: float):
    """A family axis's true plant: one mode, a velocity loop (second order if
    ``tau_accel_s`` > 0), a 120 fps camera."""
    base = reference_rig()
    return base.replace(modes=(mode,),
                        axis=dataclasses.replace(base.axis, tau_v_s=tau_s, tau_accel_s=tau_accel_s,
                                                 accel_limit_mm_s2=accel_limit_mm_s2),
                        sensors=dataclasses.replace(base.sensors, camera_fps=120.0,
                                                    camera_latency_s=latency_s),
                        randomize=RandomizeParams())


def test_half_the_lead_keeps_a_slow_axis_calm_on_both_sides_of_its_frequency() -> None:
    """Family axis 22 (4.9 Hz, ζ 0.011, a 9.6 + 3.8 ms second-order loop, 8 ms camera
    latency), the optimal move with ζ 0.2, 4/s on the PLC's timing: without a lead the
    loop's delay turns the damping into excitation at +20 %; a lead over the whole delay
    damps +20 % but rings on at −20 % (2.2 s here; 91 % settled on the axis's fitted model,
    under the choice's 98 % floor); half the delay settles both, −20 % in 1.7 s."""
    rig = _family_axis(ModeParams(4.933, 0.0105, 1.0), 0.0096, 0.0038, 13610.0, 0.0081)
    optimal = MovePlanner(rig, np.geomspace(20.0, 400.0, 8))

    def settled(lead: bool, fraction: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        gains = SettleGains.for_model(rig, 0.2, 4.0, lead, fraction)
        return simulate_plans(rig, optimal.with_settle(gains), (0.8, 1.2), 16)

    (none, _), (_, whole_s), (half, half_s) = settled(False, 1.0), settled(True, 1.0), \
        settled(True, 0.5)
    assert min(half) >= 0.98, half
    assert none[1] <= 0.5, none
    assert half_s[0] <= whole_s[0] - 0.3, (half_s, whole_s)


def test_a_slow_mode_under_the_old_floor_settles_both_shifts_with_the_half_lead() -> None:
    """Family axis 102 (4.1 Hz, ζ 0.006, a 10.3 + 4.2 ms second-order loop, 6.4 ms camera
    latency; sin ωh 0.49, under the lead's old floor of 0.5), the optimal move with ζ 0.3,
    4/s on the PLC's timing: without a lead +20 % rings on (3 % settled on the axis's fitted
    model), so the choice fell back on the robust move at 1.37× the limit; with half the lead
    every ±20 % move settles (1.2–1.5 s on the model)."""
    rig = _family_axis(ModeParams(4.138, 0.0057, 1.0), 0.0103, 0.00416, 9300.0, 0.0064)
    optimal = MovePlanner(rig, np.geomspace(20.0, 400.0, 8))

    def success(lead: bool) -> tuple[float, ...]:
        gains = SettleGains.for_model(rig, 0.3, 4.0, lead, 0.5)
        return simulate_plans(rig, optimal.with_settle(gains), (0.8, 1.2), 16)[0]

    none, half = success(False), success(True)
    assert min(half) >= 0.98, half
    assert none[1] <= 0.5, none


def test_the_regulator_waits_for_samples_taken_after_the_plan() -> None:
    """Family axis 0 (5.6 Hz, ζ 0.025, τ 7.7 ms, 5.5 ms latency) as its own model, the optimal
    move with ζ 0.1, 8/s and the half lead on the PLC's timing: read at the plan's end, the
    braking samples' frame-phase error is taken for ringing and the first command kicks the
    mode (0.1–0.18 s later on 11 of 16 moves here); after the quiet steps the regulator leaves
    the nominal moves to the plan."""
    from inner_policies import ZeroCorrection

    from feedvib.control.feedforward import FeedforwardPolicy
    from feedvib.envs.core import FeedDriveBatch
    from feedvib.evaluate.batch import run_moves
    from feedvib.plant.params import nominal_params

    rig = _family_axis(ModeParams(5.552, 0.0245, 1.0), 0.0077, 0.0, 10560.0, 0.0055)
    optimal = MovePlanner(rig, np.geomspace(20.0, 400.0, 8))
    gains = SettleGains.for_model(rig, 0.1, 8.0, lead=True, lead_fraction=0.5)
    assert gains.quiet_steps == 2  # 5.5 ms + a frame < one step, and the lead's sample before
    start, target = FeedDriveBatch(rig, 16, randomize=False).sample_move(
        np.random.default_rng(5), 16)

    def settling_s(settle: SettleGains | None) -> np.ndarray:
        policy = FeedforwardPolicy(ZeroCorrection(), optimal.with_settle(settle), 16)
        metrics = run_moves(policy, rig, start, target, nominal_params(rig, 16),
                            command_lead_cycles=rig.timing.command_lead_cycles)
        return np.array([m.settling_time_s for m in metrics])

    step_s = rig.timing.control_step_s
    alone, quiet = settling_s(None), settling_s(gains)
    at_end = settling_s(dataclasses.replace(gains, quiet_steps=0))
    assert np.isfinite(alone).all()
    np.testing.assert_allclose(quiet, alone, atol=0.5 * step_s)
    assert np.sum(at_end >= alone + 2 * step_s) >= 8, at_end - alone
