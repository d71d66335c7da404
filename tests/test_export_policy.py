"""The exported ONNX policy computes what the torch policy computes, in onnxruntime.

Tiny RecurrentPPO models are trained here (a few hundred steps on the feed-drive env) so the
test does not depend on a training run; the graph is built from their weights-only policy
files, and compared over real episodes, each side carrying its own LSTM state, with the SB3
torch policy and with feedvib's numpy policy.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch as th
from sb3_contrib import RecurrentPPO
from stable_baselines3 import PPO

from feedvib.cli import main
from feedvib.config import reference_rig
from feedvib.envs import FeedDriveVecEnv
from feedvib.evaluate.inference import LstmPolicy
from feedvib.policy_file import load_policy
from feedvib.task import observation_size
from feedvib.train.export import (
    compare_with_numpy,
    compare_with_torch,
    export_onnx,
    feed_drive_observations,
    load_recurrent_policy,
)
from feedvib.train.fast_recurrent import FastRecurrentPPO
from feedvib.train.weights import policy_file_from_sb3, save_policy_file

OBS_DIM = observation_size(reference_rig().task)

TINY = dict(n_steps=32, batch_size=64, n_epochs=1, seed=3, device="cpu")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    # Tiny networks on a shared 2-core machine: more threads only oversubscribe the cores.
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def fast_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder holding a fast RecurrentPPO trained for 256 steps (``model.zip`` and its
    ``policy.json``)."""
    run = tmp_path_factory.mktemp("run")
    model = FastRecurrentPPO("MlpLstmPolicy", FeedDriveVecEnv(n_envs=4, seed=0), **TINY,
                             policy_kwargs=dict(lstm_hidden_size=16, net_arch=[32]))
    model.learn(256)
    model.save(run / "model.zip")
    save_policy_file(model, run / "model.zip", reference_rig(), None)
    return run


@pytest.fixture(scope="module")
def stock_two_layer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A stock sb3-contrib RecurrentPPO with a two-layer LSTM."""
    path = tmp_path_factory.mktemp("stock") / "best_model.zip"
    model = RecurrentPPO("MlpLstmPolicy", FeedDriveVecEnv(n_envs=2, seed=1), **TINY,
                         policy_kwargs=dict(lstm_hidden_size=8, n_lstm_layers=2, net_arch=[16]))
    model.learn(128)
    model.save(path)
    return path


def test_cli_export_matches_torch_over_real_episodes(fast_run: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "policy.onnx"
    main(["export-policy", str(fast_run), "-o", str(out), "--check-episodes", "2", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert report["checked_steps"] == 300  # two whole 150-step episodes
    assert report["max_abs_diff"] <= 1e-5
    assert report["policy_path"].endswith("policy.json")

    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["obs", "h", "c", "episode_start"]
    assert [o.name for o in session.get_outputs()] == ["action", "h_out", "c_out"]
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["lstm_hidden"] == "16" and meta["obs_dim"] == str(OBS_DIM)

    # Independently of the command's own check: drive the ONNX graph over fresh episodes and
    # compare it with the SB3 torch policy of the zip (the test's own: safe to unpickle).
    # Tolerance 1e-5: float32 LSTMs of two runtimes, rounding differs in the last bits.
    policy = load_recurrent_policy(fast_run / "model.zip")
    obs, starts = feed_drive_observations(policy, episodes=2, seed=99)
    assert compare_with_torch(policy, out, obs, starts) <= 1e-5
    # The numpy policy eval deploys drives the same episodes as torch.
    assert compare_with_numpy(load_policy(fast_run), out, obs, starts) <= 1e-5


def test_stock_two_layer_lstm_batch_with_mid_sequence_starts(stock_two_layer: Path,
                                                             tmp_path: Path) -> None:
    policy = load_recurrent_policy(stock_two_layer)
    out = export_onnx(policy_file_from_sb3(policy), tmp_path / "stock.onnx")
    # A batch of 3 rigs whose episodes start at different times (resets mid-sequence).
    env = FeedDriveVecEnv(n_envs=3, seed=5)
    obs = env.reset()
    observations, starts = [], []
    start = np.ones(3, dtype=bool)
    state = None
    for t in range(200):
        if t in (40, 120):
            start[t % 3] = True  # force a reset of one rig in the middle
        observations.append(obs.copy())
        starts.append(start.astype(np.float32))
        action, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        obs, _, dones, _ = env.step(action)
        start = dones.copy()
    worst = compare_with_torch(policy, out, np.asarray(observations), np.asarray(starts))
    assert worst <= 1e-5
    # The numpy policy's two-layer LSTM, one instance per rig, against the same graph.
    assert compare_with_numpy(policy_file_from_sb3(policy), out, np.asarray(observations),
                              np.asarray(starts)) <= 1e-5


def test_episode_start_resets_the_state(fast_run: Path, tmp_path: Path) -> None:
    out = export_onnx(load_policy(fast_run), tmp_path / "p.onnx")
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, OBS_DIM)).astype(np.float32)
    h = rng.normal(size=(1, 2, 16)).astype(np.float32)
    c = rng.normal(size=(1, 2, 16)).astype(np.float32)
    zeros = np.zeros_like(h)
    reset = session.run(None, {"obs": obs, "h": h, "c": c,
                               "episode_start": np.ones(2, np.float32)})
    fresh = session.run(None, {"obs": obs, "h": zeros, "c": zeros,
                               "episode_start": np.zeros(2, np.float32)})
    carried = session.run(None, {"obs": obs, "h": h, "c": c,
                                 "episode_start": np.zeros(2, np.float32)})
    for a, b in zip(reset, fresh, strict=True):
        # Two routes to a zero state (the graph's multiply by 1 − start, or zeros given):
        # equal to float32 rounding.
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert np.abs(carried[1] - fresh[1]).max() > 1e-3  # the state does matter
    assert np.all(np.abs(reset[0]) <= 1.0)  # actions are clipped to the action box


def test_bad_runs_exit_2_with_one_line(tmp_path: Path, cli_error_line,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "p.onnx")
    assert "does not exist" in cli_error_line(["export-policy", str(tmp_path / "nope"),
                                                    "-o", out])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "holds no best_policy.json or policy.json" in cli_error_line(
        ["export-policy", str(empty), "-o", out])
    assert "-o FILE.onnx" in cli_error_line(["export-policy", str(empty)])
    junk = tmp_path / "junk.zip"
    junk.write_text("not a zip")
    assert "--weights-only" in cli_error_line(["export-policy", str(junk), "-o", out])
    # The conversion refuses what is not a recurrent SB3 model (after its warning line).
    assert "not an SB3 model" in _weights_only_error(junk, capsys)
    ppo = PPO("MlpPolicy", FeedDriveVecEnv(n_envs=1, seed=0), n_steps=16, batch_size=16,
              device="cpu")
    ppo.save(tmp_path / "ppo.zip")
    assert "not a recurrent" in _weights_only_error(tmp_path / "ppo.zip", capsys)


def _weights_only_error(path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """The conversion's error line, after its one warning line (both on stderr)."""
    with pytest.raises(SystemExit) as exc:
        main(["export-policy", str(path), "--weights-only"])
    warning, error = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and "unpickles" in warning and error.startswith("error: ")
    return error


def test_actions_beyond_the_box_are_clipped_like_predict(fast_run: Path, tmp_path: Path) -> None:
    policy = load_recurrent_policy(fast_run / "model.zip")
    with th.no_grad():  # push the Gaussian's mean far outside [-1, 1], both ways
        policy.action_net.bias.fill_(3.0)
    out = export_onnx(policy_file_from_sb3(policy), tmp_path / "big.onnx")
    obs, starts = feed_drive_observations(policy, episodes=1, seed=4)
    assert compare_with_torch(policy, out, obs, starts) <= 1e-5
    assert LstmPolicy(policy_file_from_sb3(policy)).step(obs[0, 0])[0] == 1.0
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    zeros = np.zeros((1, 1, 16), np.float32)
    action = session.run(None, {"obs": obs[0], "h": zeros, "c": zeros,
                                "episode_start": np.ones(1, np.float32)})[0]
    np.testing.assert_array_equal(action, np.ones((1, 1), np.float32))


def test_unsupported_opset_and_negative_check_exit_2(fast_run: Path, tmp_path: Path,
                                                     cli_error_line) -> None:
    out = str(tmp_path / "p.onnx")
    assert "opset 7 is not supported" in cli_error_line(
        ["export-policy", str(fast_run), "-o", out, "--opset", "7"])
    assert "--check-episodes" in cli_error_line(
        ["export-policy", str(fast_run), "-o", out, "--check-episodes", "-1"])
    assert not Path(out).exists()
