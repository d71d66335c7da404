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
from feedvib.train.config import TrainConfig, load_train_config, train_config_from_dict
from feedvib.train.evaluation import evaluate_policy_batch, steps_to_success, summarize
from feedvib.train.shaping import PotentialShaping, potential


def test_potential_closed_form() -> None:
    rig = reference_rig()
    obs = np.zeros((3, 7), np.float32)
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
    for i in range(n):
        traj = rollout(env, zvd, options={"start_mm": moves.batch.start_mm[i],
                                          "target_mm": moves.batch.target_mm[i]}, seed=i)
        outside = np.flatnonzero(traj.reward < 0)
        settling = (outside[-1] + 1) * dt if len(outside) else 0.0
        assert result.settling_s[i] == pytest.approx(settling, abs=1e-9)
    unshaped = evaluate_policy_batch(make_policy("unshaped", rig), rig, n, seed)
    assert unshaped.mean_return < result.mean_return


def test_summary_counts_failures_as_never_settled() -> None:
    r = summarize(np.array([True, True, False]), np.array([1.0, 2.0, 0.5]),
                  np.array([-50.0, -100.0, -150.0]))
    assert r.success_rate == pytest.approx(2 / 3)
    assert r.mean_settling_s == 1.5 and r.median_settling_s == 2.0
    assert math.isnan(r.settling_s[2]) and r.mean_return == -100.0
    assert math.isinf(summarize(np.array([True, False]), np.array([1.0, 1.0]),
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
