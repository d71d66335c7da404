"""Reward shaping, batch evaluation and the training config, on the real feed-drive env."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from feedvib.config import RandomizeParams, TaskParams, reference_rig
from feedvib.control.policies import make_policy
from feedvib.envs import FeedDriveEnv, FeedDriveVecEnv
from feedvib.envs.rollout import rollout
from feedvib.errors import ConfigError, InputError
from feedvib.task import position_tolerance_mm
from feedvib.train.config import TrainConfig, load_train_config, train_config_from_dict
from feedvib.train.evaluation import evaluate_policy_batch, steps_to_success, summarize_episodes
from feedvib.train.shaping import PotentialShaping, potential


def test_potential_closed_form() -> None:
    rig = reference_rig()
    obs = np.zeros((3, 9), np.float32)
    obs[1, 0] = -0.4  # 40 mm to go: 5 steps of 20 ms at 400 mm/s
    obs[2, 4] = -rig.task.vibration_tol_mm  # deflection = the tolerance: ln 2
    phi = potential(obs, rig, position_weight=2.0, vibration_weight=3.0)
    np.testing.assert_allclose(phi, [0.0, -2.0 * 5.0, -3.0 * math.log(2)], rtol=1e-6)


def test_shaping_telescopes_per_episode_and_keeps_the_task_statistics() -> None:
    """Σ γᵗ r'ₜ/scale − Σ γᵗ rₜ = γᵀ Φ(s_T) − Φ(s₀) over each episode (Ng et al. 1999)."""
    rig = reference_rig().replace(task=TaskParams(horizon_steps=12),
                                  randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    gamma, scale, wp, wy = 0.9, 0.1, 1.5, 0.7
    raw, shaped = FeedDriveVecEnv(rig, 3, seed=4), FeedDriveVecEnv(rig, 3, seed=4)
    shaped = PotentialShaping(shaped, rig, gamma, wp, wy, scale)
    obs_raw, obs_shaped = raw.reset(), shaped.reset()
    rng = np.random.default_rng(0)
    first = obs_raw.copy()
    disc_raw, disc_shaped, discount = np.zeros(3), np.zeros(3), np.ones(3)
    episodes = 0
    for _ in range(3 * rig.task.horizon_steps):
        action = rng.uniform(-1, 1, size=(3, 1)).astype(np.float32)
        obs_raw, r_raw, d_raw, i_raw = raw.step(action)
        obs_shaped, r_shaped, d_shaped, i_shaped = shaped.step(action)
        np.testing.assert_array_equal(obs_raw, obs_shaped)
        np.testing.assert_array_equal(d_raw, d_shaped)
        for a, b in zip(i_raw, i_shaped, strict=True):
            assert a.keys() == b.keys()
            assert all(np.array_equal(a[k], b[k], equal_nan=True) if k != "episode"
                       else a[k] == b[k] for k in a)
        disc_raw += discount * r_raw
        disc_shaped += discount * r_shaped / scale
        discount *= gamma
        if d_raw.any():
            assert d_raw.all()  # a fixed horizon ends every episode together
            terminal = np.stack([i["terminal_observation"] for i in i_raw])
            expected = (discount * potential(terminal, rig, wp, wy)
                        - potential(first, rig, wp, wy))
            np.testing.assert_allclose(disc_shaped - disc_raw, expected, rtol=1e-4, atol=1e-4)
            first = obs_raw.copy()
            disc_raw[:], disc_shaped[:], discount[:] = 0.0, 0.0, 1.0
            episodes += 1
    assert episodes == 3


def test_batch_evaluation_agrees_with_single_rollouts() -> None:
    """ZVD on the nominal rig (its design plant): every move settles; the batch's settling
    times equal those of one-by-one rollouts of the same moves (noise-free camera, so that
    both see the same deflection samples)."""
    base = reference_rig()
    rig = base.replace(sensors=dataclasses.replace(base.sensors, camera_noise_mm=0.0,
                                                   camera_drop_prob=0.0))
    zvd = make_policy("zvd", rig)
    n, seed = 8, 17
    result = evaluate_policy_batch(zvd, rig, n, seed)
    assert result.success_rate == 1.0 and result.n_moves == n
    moves = FeedDriveVecEnv(rig, n, seed=seed)
    moves.reset()
    env = FeedDriveEnv(rig)
    dt = rig.timing.control_step_s
    residuals = []
    for i in range(n):
        traj = rollout(env, zvd, options={"start_mm": moves.batch.start_mm[i],
                                          "target_mm": moves.batch.target_mm[i]}, seed=i)
        outside = np.flatnonzero(traj.reward < 0)
        settling = (outside[-1] + 1) * dt if len(outside) else 0.0
        assert result.settling_s[i] == pytest.approx(settling, abs=1e-9)
        # §7's residual on the sampled trajectory (after the first step, as the batch sees it).
        tol = position_tolerance_mm(rig.task, traj.target_mm - traj.start_mm)
        inside = np.flatnonzero(np.abs(traj.position_mm[1:] - traj.target_mm) <= tol)
        residuals.append(np.abs(traj.measured_deflection_mm[1:][inside[0]:]).max())
    assert result.residual_mean_mm == pytest.approx(np.mean(residuals), rel=1e-3)
    unshaped = evaluate_policy_batch(make_policy("unshaped", rig), rig, n, seed)
    assert unshaped.mean_return < result.mean_return
    assert unshaped.residual_mean_mm > 2 * result.residual_mean_mm


def test_summary_counts_failures_as_never_settled() -> None:
    r = summarize_episodes(np.array([True, True, False]), np.array([1.0, 2.0, 0.5]),
                  np.array([-50.0, -100.0, -150.0]))
    assert r.success_rate == pytest.approx(2 / 3)
    assert r.mean_settling_s == 1.5 and r.median_settling_s == 2.0
    assert math.isnan(r.settling_s[2]) and r.mean_return == -100.0
    assert math.isinf(summarize_episodes(np.array([True, False]), np.array([1.0, 1.0]),
                                np.zeros(2)).median_settling_s)
    assert steps_to_success(np.array([10, 20, 30]), np.array([0.2, 0.6, 0.95]), 0.5) == 20
    assert steps_to_success(np.array([10, 20]), np.array([0.2, 0.6]), 0.9) is None


def test_train_config_checks_and_round_trips(tmp_path) -> None:
    with pytest.raises(ConfigError, match="total_steps"):
        TrainConfig(total_steps=0).validate()
    with pytest.raises(ConfigError, match="algo"):
        TrainConfig(algo="dqn").validate()
    with pytest.raises(ConfigError, match="unknown training setting"):
        train_config_from_dict({"lr": 1.0})
    config = TrainConfig(seed=9, net_arch=[8, 8])
    assert train_config_from_dict(config.to_dict()) == config
    with pytest.raises(InputError, match="does not exist"):
        load_train_config(tmp_path / "config.json")


def test_exploration_schedule_caps_the_policy_noise() -> None:
    from feedvib.train.callbacks import ExplorationSchedule
    from feedvib.train.fast_recurrent import FastRecurrentPPO

    schedule = ExplorationSchedule(start=-1.0, final=-3.0, anneal_steps=1000)
    assert schedule.cap(0) == -1.0 and schedule.cap(500) == -2.0 and schedule.cap(5000) == -3.0
    env = FeedDriveVecEnv(reference_rig(), 4, seed=0)
    model = FastRecurrentPPO("MlpLstmPolicy", env, n_steps=150, batch_size=300, n_epochs=1,
                             seed=0, policy_kwargs=dict(lstm_hidden_size=8, net_arch=[8],
                                                        log_std_init=-1.0))
    model.learn(1200, callback=ExplorationSchedule(-1.0, -3.0, anneal_steps=600))
    # Capped to −3 before the last rollout; one small update may nudge it since.
    log_std = model.policy.log_std.detach().numpy()
    assert np.all(log_std < -2.9), log_std


def test_shaping_fades_to_the_task_reward() -> None:
    """With weight w the shaping term is w times the full one; at 0 the reward is the task's
    (times the scale). The schedule finds the wrapper under a frame stack and sets w."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecFrameStack

    from feedvib.train.callbacks import ShapingSchedule

    rig = reference_rig()
    full = PotentialShaping(FeedDriveVecEnv(rig, 3, seed=2), rig, 1.0, 1.0, 3.0, 0.5, 3.0)
    faded = PotentialShaping(FeedDriveVecEnv(rig, 3, seed=2), rig, 1.0, 1.0, 3.0, 0.5, 3.0)
    raw = FeedDriveVecEnv(rig, 3, seed=2)
    full.reset(), faded.reset(), raw.reset()
    actions = np.random.default_rng(1).uniform(-1, 1, (20, 3, 1)).astype(np.float32)
    for k, action in enumerate(actions):
        faded.weight = 0.25 if k < 10 else 0.0
        r_full, r_faded, r_raw = full.step(action)[1], faded.step(action)[1], raw.step(action)[1]
        expected = 0.5 * r_raw + faded.weight * (r_full - 0.5 * r_raw)
        np.testing.assert_allclose(r_faded, expected, rtol=1e-5, atol=1e-5)
    # At weight 0 the wrapper's sum is the scaled task reward (its arithmetic against this
    # product: float rounding).
    np.testing.assert_allclose(r_faded, 0.5 * r_raw, rtol=1e-6, atol=1e-9)

    schedule = ShapingSchedule(start_steps=100, fade_steps=200)
    assert [schedule.weight(s) for s in (0, 100, 200, 300, 900)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    stacked = PotentialShaping(FeedDriveVecEnv(rig, 2, seed=0), rig, 1.0, 1.0, 3.0)
    model = PPO("MlpPolicy", VecFrameStack(stacked, 2), n_steps=8, batch_size=8)
    model.set_logger(configure(None, []))
    schedule.init_callback(model)
    model.num_timesteps = 250
    schedule.on_rollout_start()
    assert stacked.weight == 0.25


def test_frequency_margin_widens_every_mode_range() -> None:
    from feedvib.train.ppo_lstm import resolve_rig, with_freq_margin

    rig = reference_rig()  # one 12 Hz mode, not randomised
    assert with_freq_margin(rig, 0.0) is rig
    assert with_freq_margin(rig, 0.25).randomize.freq_hz == pytest.approx((9.0, 15.0))
    wide = rig.replace(randomize=RandomizeParams(freq_hz=(8.0, 16.0)))
    assert with_freq_margin(wide, 0.25).randomize.freq_hz == (8.0, 16.0)  # already covers it
    fitted = rig.replace(randomize=RandomizeParams(mode_freq_hz=((11.99, 12.01),)))
    widened = with_freq_margin(fitted, 0.2).randomize
    assert widened.mode_freq_hz[0] == pytest.approx((9.6, 14.4))
    draws = FeedDriveVecEnv(with_freq_margin(fitted, 0.2), 256, seed=0)
    draws.reset()
    freq = draws.batch.plant.params.freq_hz[:, 0]
    assert 9.6 <= freq.min() < 10.0 and 14.0 < freq.max() <= 14.4
    assert resolve_rig(TrainConfig(mode_freq_margin=0.1)).randomize.freq_hz == \
        pytest.approx((10.8, 13.2))
    with pytest.raises(ConfigError, match="mode_freq_margin"):
        TrainConfig(mode_freq_margin=1.5).validate()


def test_time_like_potential_closed_form() -> None:
    """form="max": −max(travel, calming) − w_e·ln⁺(|e|/tol); under a step inside the goal."""
    from feedvib.task import make_observation, position_tolerance_mm

    rig = reference_rig()
    errors = np.array([-0.5, -80.0, -8.0, -1.0])  # mm; moves of 100 mm: tolerance 1 mm
    window = np.zeros((4, 5))
    window[:, 2] = [0.04, 0.2, 0.05 * math.e ** 2, 0.05 * math.e]  # mm
    tol = position_tolerance_mm(rig.task, np.full(4, 100.0))
    obs = make_observation(errors, np.zeros(4), window, 400.0, tol, np.zeros(4))
    phi = potential(obs, rig, position_weight=1.0, vibration_weight=3.0, precision_weight=2.0,
                    form="max")
    expected = [-0.5 / 8.0,  # in the goal: only the travel of 0.5 mm at 8 mm per step
                -(max(10.0, 3 * math.log(4.0)) + 2 * math.log(10.0)),  # travel wins; |e|/tol clipped at 10
                -(max(1.0, 6.0) + 2 * math.log(8.0)),  # calming (two e-folds) wins
                -(max(0.125, 3.0) + 0.0)]  # at the tolerance's edge: ln⁺ 1 = 0
    np.testing.assert_allclose(phi, expected, rtol=1e-5)


def test_precision_fraction_pulls_inside_the_tolerance() -> None:
    """With fraction c the precision term is w_e·ln⁺(|e|/(c·tol)): zero only within c·tol."""
    from feedvib.task import make_observation, position_tolerance_mm

    rig = reference_rig()
    errors = np.array([-0.2, -0.5, -1.0])  # mm; 100 mm moves: tolerance 1 mm
    tol = position_tolerance_mm(rig.task, np.full(3, 100.0))
    obs = make_observation(errors, np.zeros(3), np.zeros((3, 5)), 400.0, tol, np.zeros(3))
    phi = potential(obs, rig, 0.0, 0.0, precision_weight=2.0, form="max",
                    precision_fraction=0.25)
    np.testing.assert_allclose(phi, [0.0, -2 * math.log(2.0), -2 * math.log(4.0)], rtol=1e-5)
    unchanged = potential(obs, rig, 0.0, 0.0, precision_weight=2.0, form="max")
    np.testing.assert_allclose(unchanged, 0.0, atol=1e-12)
    with pytest.raises(ConfigError, match="shaping_precision_fraction"):
        TrainConfig(shaping_precision_fraction=0.0).validate()


def test_arrival_cost_charges_each_episode_its_residual_vibration_once() -> None:
    """Summed over an episode, the arrival cost is w_a × the peak |deflection| seen from the
    first step inside the position tolerance on (§7's residual), charged as the peak grows;
    episodes that never arrive pay nothing."""
    from feedvib.task import FINE_ERROR_INDEX

    rig = reference_rig().replace(task=TaskParams(horizon_steps=40))
    weight, n = 2.5, 6
    args = (rig, 1.0, 3.0, 3.0, 1.0, 3.0, "max")
    plain = PotentialShaping(FeedDriveVecEnv(rig, n, seed=3), *args)
    priced = PotentialShaping(FeedDriveVecEnv(rig, n, seed=3), *args, arrival_weight=weight)
    obs = plain.reset()
    priced.reset()
    gains = np.array([20.0, 20.0, 20.0, 0.0, 5.0, 20.0])  # env 3 never moves
    paid, arrived, peak = np.zeros(n), np.zeros(n, bool), np.zeros(n)
    episodes = 0
    for _ in range(3 * rig.task.horizon_steps):
        # A stiff P-controller: full speed to the target, a hard stop, ringing inside.
        action = np.clip(-gains[:, None] * obs[:, :1], -1, 1).astype(np.float32)
        obs, r_plain, done, infos = plain.step(action)
        _, r_priced, _, _ = priced.step(action)
        paid += (r_plain - r_priced) / weight
        ended = obs.copy()
        for i in np.flatnonzero(done):
            ended[i] = infos[i]["terminal_observation"]
        for i in range(n):
            arrived[i] |= abs(ended[i, FINE_ERROR_INDEX]) <= 1.0
            if arrived[i]:
                peak[i] = max(peak[i], float(np.max(np.abs(ended[i, 2:7]))))
        if done.any():
            episodes += 1
            np.testing.assert_allclose(paid, peak, rtol=1e-4, atol=1e-5)
            assert paid[3] == 0.0 and np.count_nonzero(peak > 0.05) >= 2
            paid[:], arrived[:], peak[:] = 0.0, False, 0.0
    assert episodes == 3


def test_best_model_ranking_by_return_or_by_success(tmp_path) -> None:
    """``return`` prefers the faster policy that fails one more validation move, as long as
    its mean time to settle (failures counting the horizon) is shorter; ``success`` the
    reverse. On resume the best so far is recomputed from eval.csv with the same rule."""
    from feedvib.train.callbacks import EVAL_FIELDS, PeriodicEval, _append_row

    careful = {"success_rate": 1.0, "mean_settling_s": 1.4, "mean_return": -70.0}
    brisk = {"success_rate": 0.98, "mean_settling_s": 0.9, "mean_return": -52.0}
    rig = reference_rig()
    by_return = PeriodicEval(tmp_path / "a", rig, 100, 4, 0, best_by="return")
    by_success = PeriodicEval(tmp_path / "b", rig, 100, 4, 0, best_by="success")
    for evaluator, better in ((by_return, brisk), (by_success, careful)):
        worse = careful if better is brisk else brisk
        assert evaluator._key(*better.values()) > evaluator._key(*worse.values())
    # Below the success floor success ranks first: the plan alone, fast on the nominal moves
    # but failing the detuned ones, does not outrank a policy that settles them.
    plan_alone = {"success_rate": 0.93, "mean_settling_s": 0.8, "mean_return": -45.0}
    assert by_return._key(*brisk.values()) > by_return._key(*plan_alone.values())
    no_floor = PeriodicEval(tmp_path / "d", rig, 100, 4, 0, best_by="return", success_floor=0.0)
    assert no_floor._key(*plan_alone.values()) > no_floor._key(*brisk.values())
    with pytest.raises(ConfigError, match="best_by"):
        PeriodicEval(tmp_path / "c", rig, 100, 4, 0, best_by="fastest")
    with pytest.raises(ConfigError, match="best_by"):
        TrainConfig(best_by="fastest").validate()
    run = tmp_path / "resumed"
    run.mkdir()
    for steps, row in ((1000, careful), (2000, brisk)):
        _append_row(run / "eval.csv", EVAL_FIELDS, {"steps": steps, "median_settling_s": 1.0,
                                                    "wall_s": 1.0, **row})
    resumed = PeriodicEval(run, rig, 100, 4, 0, best_by="return")
    assert resumed.best_key == resumed._key(*brisk.values())


def test_residual_policy_starts_at_its_plan(tmp_path) -> None:
    """With ``zero_init_correction`` a fresh residual model's correction is exactly 0, so its
    deployable policy commands the plan; without it the random head adds its own output."""
    from feedvib.envs.feedforward import FeedforwardVecEnv
    from feedvib.train.build import make_model, make_planner

    rig = reference_rig().replace(randomize=RandomizeParams())
    config = TrainConfig(n_envs=2, lstm_hidden_size=8, net_arch=[8], feedforward_grid=3,
                         feedforward="robust")
    planner = make_planner(config, rig)
    env = FeedforwardVecEnv(FeedDriveVecEnv(rig, 2, seed=0, distance_grid_mm=planner.grid_mm),
                            planner)
    obs = env.reset()
    for zero, expect_zero in ((True, True), (False, False)):
        model = make_model(dataclasses.replace(config, zero_init_correction=zero), env)
        action, _ = model.predict(obs, deterministic=True)
        assert np.all(action == 0.0) == expect_zero, action


def test_learning_rate_anneals_to_zero_over_the_run() -> None:
    from feedvib.train.build import make_model

    env = FeedDriveVecEnv(reference_rig(), 2, seed=0)
    config = TrainConfig(n_envs=2, n_steps=50, batch_size=100, n_epochs=1, lstm_hidden_size=8,
                         net_arch=[8], feedforward="none", total_steps=400)
    model = make_model(config, env)
    assert model.lr_schedule(1.0) == pytest.approx(config.learning_rate)
    assert model.lr_schedule(0.0) == 0.0
    model.learn(config.total_steps)
    # The last update ran at the rate of its remaining progress: a quarter of the start.
    assert model.policy.optimizer.param_groups[0]["lr"] <= 0.25 * config.learning_rate + 1e-12
    constant = make_model(dataclasses.replace(config, anneal_learning_rate=False), env)
    assert constant.lr_schedule(0.0) == pytest.approx(config.learning_rate)


def test_final_error_reported_at_an_episodes_end_is_the_carriages_distance_to_its_target(
        ) -> None:
    """An axis commanded to stand still ends where it started: its final error is exactly
    start − target for every move, and the batch evaluation averages its magnitude."""
    rig = reference_rig().replace(task=TaskParams(horizon_steps=15))
    env = FeedDriveVecEnv(rig, 4, seed=3)
    env.reset()
    start, target = env.batch.start_mm.copy(), env.batch.target_mm.copy()
    for _ in range(rig.task.horizon_steps):
        _, _, dones, infos = env.step(np.zeros(4))
    assert dones.all()
    np.testing.assert_allclose([info["final_error_mm"] for info in infos], start - target,
                               atol=1e-9)

    class StandStill:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(len(obs)), state

    result = evaluate_policy_batch(StandStill(), rig, 4, seed=3)
    assert result.final_error_abs_mean_mm == pytest.approx(float(np.mean(np.abs(start - target))))


def test_best_model_ranking_puts_models_that_stop_short_below_those_that_reach_the_target(
        tmp_path) -> None:
    """A model that enters the 1 %-of-distance tolerance early by braking short has the better
    return; above the final-error bound it still ranks below one that stops on target. An
    eval.csv from before the final-error column keeps its header when a resumed run appends."""
    import csv

    from feedvib.train.callbacks import EVAL_FIELDS, PeriodicEval, _append_row, read_csv

    short = {"success_rate": 1.0, "mean_settling_s": 0.8, "mean_return": -40.0,
             "final_error_mm": 0.37}
    on_target = {"success_rate": 1.0, "mean_settling_s": 0.9, "mean_return": -45.0,
                 "final_error_mm": 0.03}
    rig = reference_rig()
    bounded = PeriodicEval(tmp_path / "a", rig, 100, 4, 0, final_error_bound_mm=0.1)
    unbounded = PeriodicEval(tmp_path / "b", rig, 100, 4, 0)
    assert bounded._key(*on_target.values()) > bounded._key(*short.values())
    assert unbounded._key(*short.values()) > unbounded._key(*on_target.values())
    # Below the success floor, success still ranks first.
    failing = {**on_target, "success_rate": 0.5}
    assert bounded._key(*short.values()) > bounded._key(*failing.values())
    with pytest.raises(ConfigError, match="best_final_error_mm"):
        TrainConfig(best_final_error_mm=0.0).validate()

    run = tmp_path / "old"
    run.mkdir()
    old_fields = tuple(f for f in EVAL_FIELDS if f != "final_error_abs_mean_mm")
    _append_row(run / "eval.csv", old_fields, {"steps": 1000, "success_rate": 1.0,
                                               "mean_settling_s": 1.0, "median_settling_s": 1.0,
                                               "mean_return": -50.0, "wall_s": 1.0})
    _append_row(run / "eval.csv", EVAL_FIELDS, {"steps": 2000, "success_rate": 1.0,
                                                "mean_settling_s": 0.8, "median_settling_s": 0.8,
                                                "mean_return": -40.0, "wall_s": 2.0,
                                                "final_error_abs_mean_mm": 0.37})
    with (run / "eval.csv").open(newline="") as fh:
        assert tuple(next(csv.reader(fh))) == old_fields
    columns = read_csv(run / "eval.csv")
    np.testing.assert_array_equal(columns["mean_return"], [-50.0, -40.0])
    resumed = PeriodicEval(run, rig, 100, 4, 0, final_error_bound_mm=0.1)
    # The old rows carry no final error: they count as within the bound.
    assert resumed.best_key == resumed._key(1.0, 0.8, -40.0)


def test_a_gain_in_return_alone_replaces_the_kept_model_only_when_clear_of_noise(
        tmp_path, monkeypatch) -> None:
    """Scripted evaluations through :meth:`PeriodicEval.evaluate`: a network 0.06 steps better
    on average (9 moves a step sooner, 3 a step later: 1.7 standard errors), does not replace the plan at z = 3
    and does at z = 0; one a step better on every move does; one that settles more moves
    below the success floor does whatever its noise. A resumed run reads the kept returns
    back and judges by them."""
    from feedvib.train import callbacks
    from feedvib.train.callbacks import BEST_RETURNS_FILE, PeriodicEval

    rng = np.random.default_rng(3)
    plan = -35.0 - rng.integers(0, 10, 100).astype(float)
    noisy = plan.copy()
    noisy[:9] += 1.0   # the family axis's pattern: 9 moves a step sooner, 3 a step later
    noisy[9:12] -= 1.0
    clear = plan + 1.0
    saves: list[str] = []

    class Model:
        logger = type("Logger", (), {"record": staticmethod(lambda *a, **k: None)})()

        def save(self, path) -> None:
            saves.append(self.name)
            path.write_text(self.name)

    def scripted(success: float, returns: np.ndarray):
        def evaluate(*args, **kwargs):
            settling = np.where(np.arange(len(returns)) < success * len(returns), 0.8, np.nan)
            result = summarize_episodes(~np.isnan(settling), settling, returns)
            return dataclasses.replace(result, final_error_abs_mean_mm=0.01)
        return evaluate

    def run(evaluator: PeriodicEval, name: str, success: float, returns: np.ndarray) -> None:
        monkeypatch.setattr(callbacks, "evaluate_policy_batch", scripted(success, returns))
        model = Model()
        model.name = name
        evaluator.model = model
        evaluator.num_timesteps += 1000
        evaluator.evaluate()

    rig = reference_rig()
    strict = PeriodicEval(tmp_path / "strict", rig, 100, 100, 0, min_gain_z=3.0)
    lax = PeriodicEval(tmp_path / "lax", rig, 100, 100, 0, min_gain_z=0.0)
    for evaluator in (strict, lax):
        evaluator.run_dir.mkdir()
        run(evaluator, "plan", 1.0, plan)
        run(evaluator, "noisy", 1.0, noisy)
    gain = noisy - plan
    assert 1.0 < gain.mean() / (gain.std(ddof=1) / 10) < 3.0
    assert (strict.run_dir / "best_model.zip").read_text() == "plan"
    assert (lax.run_dir / "best_model.zip").read_text() == "noisy"
    run(strict, "clear", 1.0, clear)
    assert (strict.run_dir / "best_model.zip").read_text() == "clear"
    assert strict.best_key[2] == pytest.approx(clear.mean())

    # Below the floor success ranks first, and no noise test applies.
    floor = PeriodicEval(tmp_path / "floor", rig, 100, 100, 0, min_gain_z=3.0)
    floor.run_dir.mkdir()
    run(floor, "plan", 0.95, plan)
    run(floor, "settles more", 0.97, noisy)
    assert (floor.run_dir / "best_model.zip").read_text() == "settles more"

    # Resumed (from its eval.csv), the strict run compares with the row and returns it kept,
    # not with the higher-ranked row it turned down.
    run(strict, "noisy again", 1.0, clear + (noisy - plan))
    assert (strict.run_dir / "best_model.zip").read_text() == "clear"
    assert (strict.run_dir / BEST_RETURNS_FILE).is_file()
    resumed = PeriodicEval(strict.run_dir, rig, 100, 100, 0, min_gain_z=3.0)
    np.testing.assert_allclose(resumed.best_returns, clear)
    assert resumed.best_key == strict.best_key == pytest.approx((0.98, 1.0, clear.mean()))
    run(resumed, "noisy once more", 1.0, clear + (noisy - plan))
    assert (strict.run_dir / "best_model.zip").read_text() == "clear"
    with pytest.raises(ConfigError, match="best_gain_z"):
        TrainConfig(best_gain_z=-1.0).validate()
    with pytest.raises(ConfigError, match="best_gain_z"):
        TrainConfig(best_gain_z=math.nan).validate()
