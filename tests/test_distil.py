"""``export-policy --distil``: the frame-stacked MLP student (feedvib/train/distil.py)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from feedvib.config import reference_rig, to_toml
from feedvib.envs import FeedDriveVecEnv
from feedvib.errors import OutputError
from feedvib.policy_file import read_policy_file, write_policy_file
from feedvib.train.distil import _make_net, dagger
from feedvib.train.student import (
    ALLOWED_OPS,
    DistilConfig,
    Student,
    check_tf3810_ops,
    compare_student,
    export_student_onnx,
    onnx_op_types,
    student_policy_file,
)

REF = reference_rig()
# A short task keeps the end-to-end run small (as tests/test_eval_cli.py does).
CFG = REF.replace(task=dataclasses.replace(REF.task, horizon_steps=50, max_move_mm=100.0))


# Tiny networks on a shared 2-core machine: more threads only oversubscribe the cores.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class LinearWindowTeacher:
    """A known teacher: a fixed linear function of the last ``frames`` observations (zeros
    before an episode's start), the student's own input."""

    def __init__(self, weight: np.ndarray, frames: int, obs_dim: int) -> None:
        self.weight, self.frames, self.obs_dim = weight, frames, obs_dim
        self.window: np.ndarray | None = None

    def windows(self, obs: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        if self.window is None or len(self.window) != len(obs):
            self.window = np.zeros((len(obs), self.frames, self.obs_dim))
        self.window[np.asarray(episode_start, bool)] = 0.0
        self.window = np.roll(self.window, -1, axis=1)
        self.window[:, -1] = obs
        return self.window.reshape(len(obs), -1)

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return (self.windows(obs, episode_start) @ self.weight)[:, None], state


def _linear_teacher(frames: int, seed: int) -> LinearWindowTeacher:
    obs_dim = FeedDriveVecEnv(n_envs=1).observation_space.shape[0]
    # Small weights: the actions stay well inside [−1, 1] (no clipping: exactly linear).
    weight = np.random.default_rng(seed).normal(0.0, 0.01, frames * obs_dim)
    return LinearWindowTeacher(weight, frames, obs_dim)


def _rollout_windows(teacher: LinearWindowTeacher, steps: int, seed: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Windows and the teacher's actions over fresh episodes (another seed than training)."""
    env = FeedDriveVecEnv(n_envs=4, seed=seed)
    obs, starts = env.reset(), np.ones(4, bool)
    xs, ys = [], []
    for _ in range(steps):
        action, _ = teacher.predict(obs, episode_start=starts)
        xs.append(teacher.window.reshape(4, -1).copy())
        ys.append(action[:, 0])
        obs, _, starts, _ = env.step(action.astype(np.float32))
    return np.concatenate(xs), np.concatenate(ys)


def test_a_linear_teacher_of_the_window_is_recovered() -> None:
    frames = 4
    teacher = _linear_teacher(frames, seed=3)
    config = DistilConfig(frames=frames, net_arch=(), rounds=2, n_envs=8, steps_per_round=150,
                          gradient_steps=2000, learning_rate=3e-3, seed=0)
    student = dagger(teacher, FeedDriveVecEnv(n_envs=8, seed=0), config)
    policy = student_policy_file(student)
    weight, bias = policy.tensor("action.weight"), policy.tensor("action.bias")
    windows, actions = _rollout_windows(_linear_teacher(frames, seed=3), 150, seed=11)
    predicted = windows @ weight[0].astype(np.float64) + bias[0]
    # The student is one linear layer, the teacher linear: least squares finds it up to the
    # optimiser's residual, here well under 2 % of the actions' spread on unseen episodes.
    spread = float(actions.std())
    assert spread > 1e-3
    np.testing.assert_allclose(predicted, actions, rtol=0, atol=0.02 * spread)
    # The deployed runner builds the same window as training did: on the teacher's own
    # episodes it acts as the teacher does (the same 2 % of the spread).
    from feedvib.evaluate.framestack import FrameStackMlpPolicy

    runner, known = FrameStackMlpPolicy(policy), _linear_teacher(frames, seed=3)
    env = FeedDriveVecEnv(n_envs=4, seed=12)
    obs, starts = env.reset(), np.ones(4, bool)
    for _ in range(200):  # across an episode end (150 steps)
        action, _ = known.predict(obs, episode_start=starts)
        mine, _ = runner.predict(obs, episode_start=starts)
        np.testing.assert_allclose(mine, action, rtol=0, atol=0.02 * spread)
        obs, _, starts, _ = env.step(action.astype(np.float32))
    # A student with a shorter window cannot see what the teacher uses: it must miss.
    short = dagger(_linear_teacher(frames, seed=3), FeedDriveVecEnv(n_envs=8, seed=0),
                   dataclasses.replace(config, frames=1))
    short_policy = student_policy_file(short)
    one_frame = windows[:, -short.obs_dim:]
    miss = one_frame @ short_policy.tensor("action.weight")[0] + short_policy.tensor(
        "action.bias")[0]
    assert np.abs(miss - actions).max() > 0.1 * spread


def test_dagger_is_deterministic_given_the_seed() -> None:
    config = DistilConfig(frames=2, net_arch=(8,), rounds=2, n_envs=4, steps_per_round=40,
                          gradient_steps=50, seed=5)
    runs = [student_policy_file(dagger(_linear_teacher(2, seed=1),
                                       FeedDriveVecEnv(n_envs=4, seed=0), config))
            for _ in range(2)]
    for name, tensor in runs[0].tensors.items():
        # The same code path with the same seeds: identical weights.
        np.testing.assert_array_equal(tensor, runs[1].tensors[name])
    other = student_policy_file(dagger(_linear_teacher(2, seed=1),
                                       FeedDriveVecEnv(n_envs=4, seed=0),
                                       dataclasses.replace(config, seed=6)))
    assert not np.array_equal(other.tensors["action.weight"], runs[0].tensors["action.weight"])


def _random_student(activation: str, frames: int = 3, obs_dim: int = 14) -> Student:
    th.manual_seed(0)
    config = DistilConfig(frames=frames, net_arch=(16, 12), activation=activation)
    rng = np.random.default_rng(0)
    return Student(net=_make_net(config, frames * obs_dim, 1).eval(), config=config,
                   obs_dim=obs_dim, input_mean=rng.normal(size=frames * obs_dim),
                   input_std=rng.uniform(0.5, 2.0, frames * obs_dim),
                   label_mean=np.array([0.01]), label_std=np.array([0.05]))


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_onnx_torch_and_numpy_forward_agree(activation: str, tmp_path: Path) -> None:
    student = _random_student(activation)
    policy = read_policy_file(write_policy_file(student_policy_file(student),
                                                tmp_path / "student" / "policy.json"))
    onnx_path = export_student_onnx(policy, tmp_path / "student.onnx")
    assert onnx_op_types(onnx_path) <= ALLOWED_OPS
    assert "Gemm" in onnx_op_types(onnx_path)
    windows = np.random.default_rng(1).uniform(-10, 10, (200, 3 * 14)).astype(np.float32)
    diffs = compare_student(policy, onnx_path, windows)
    # Three float32 implementations of a 3-layer MLP on inputs up to 10: rounding only.
    assert max(diffs.values()) <= 1e-5, diffs
    # And the folded file is the same function as the network on standardised inputs.
    with th.no_grad():
        x = (windows - student.input_mean) / student.input_std
        reference = student.net(th.as_tensor(x, dtype=th.float32)).numpy() * 0.05 + 0.01
    from feedvib.evaluate.framestack import mlp_forward, mlp_layers

    # Folding the scaling into float32 weights rounds differently: a few ulps of the outputs.
    np.testing.assert_allclose(mlp_forward(mlp_layers(policy), windows, activation),
                               reference, rtol=0, atol=1e-5)


def test_a_student_file_that_does_not_fit_its_architecture_is_refused(tmp_path: Path) -> None:
    from feedvib.errors import InputError

    policy = student_policy_file(_random_student("tanh"))
    policy.meta["architecture"]["frames"] = 4  # the tensors were made for 3
    with pytest.raises(InputError, match="do not fit|float32"):
        write_policy_file(policy, tmp_path / "policy.json")
    policy.meta["architecture"]["frames"] = 0
    with pytest.raises(InputError, match="frames must be a positive integer"):
        write_policy_file(policy, tmp_path / "policy.json")


def test_the_op_check_refuses_an_lstm_graph(tmp_path: Path) -> None:
    from feedvib.train.export import export_onnx
    from feedvib.train.fast_recurrent import FastRecurrentPPO
    from feedvib.train.weights import policy_file_from_sb3

    model = FastRecurrentPPO("MlpLstmPolicy", FeedDriveVecEnv(n_envs=2, seed=0), n_steps=8,
                             batch_size=16, device="cpu",
                             policy_kwargs=dict(lstm_hidden_size=4, net_arch=[4]))
    lstm_onnx = export_onnx(policy_file_from_sb3(model.policy, rig=REF), tmp_path / "lstm.onnx")
    assert "LSTM" in onnx_op_types(lstm_onnx)
    with pytest.raises(OutputError, match="LSTM"):
        check_tf3810_ops(lstm_onnx)


# --- the command ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def residual_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A residual policy as `feedvib train` writes it, trained for a few hundred steps."""
    from feedvib.train.config import TrainConfig
    from feedvib.train.ppo_lstm import train

    run = tmp_path_factory.mktemp("runs") / "residual"
    train(TrainConfig(run_dir=str(run), total_steps=400, n_envs=4, n_steps=50, batch_size=100,
                      n_epochs=1, lstm_hidden_size=16, net_arch=[16], eval_every_steps=400,
                      eval_episodes=4, checkpoint_every_steps=400, plot_moves=0,
                      feedforward_grid=8, feedforward_choice_moves=8),
          rig=CFG, progress=False)
    return run


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> Any:
    """``feedvib ARGS --json`` in-process: its JSON (exit code 0 asserted)."""
    from feedvib.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
        raise SystemExit(0)
    out = capsys.readouterr()
    assert exc.value.code in (0, None), out.err
    return json.loads(out.out)


def test_distil_end_to_end(residual_run: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    from feedvib.control.feedforward import FeedforwardPolicy
    from feedvib.evaluate.framestack import FrameStackMlpPolicy
    from feedvib.evaluate.inference import load_deployed_policy

    onnx_path = tmp_path / "student.onnx"
    rig_file = tmp_path / "short.toml"
    rig_file.write_text(to_toml(CFG))
    result = _cli(capsys, "export-policy", str(residual_run), "--distil", "--frames", "4",
                  "--rounds", "2", "--moves", "10", "--rig", str(rig_file), "-o",
                  str(onnx_path), "--json")
    assert set(result["onnx_ops"]) <= ALLOWED_OPS
    assert result["max_abs_diff"] <= 1e-5 and result["checked_steps"] == CFG.task.horizon_steps
    # The student replaces only the network: deployed inside the same plan.
    student = load_deployed_policy(tmp_path / "student")
    assert isinstance(student, FeedforwardPolicy)
    assert isinstance(student.inner, FrameStackMlpPolicy) and student.inner.frames == 4
    teacher, pupil = result["teacher"], result["student"]
    assert pupil["success_rate"] >= teacher["success_rate"] - 0.1
    # A barely trained teacher's correction is small and smooth: the student tracks it to
    # within 5 % of the median settling time.
    assert pupil["settling_median_s"] == pytest.approx(teacher["settling_median_s"], rel=0.05)
    # `feedvib eval` runs the student folder like any policy.
    rows = _cli(capsys, "eval", "--sim", "--rig", str(rig_file), "--policy",
                str(tmp_path / "student"), "--methods", "rl", "--moves", "2",
                "--json")["tables"][0]["methods"]
    assert rows["rl"]["n_moves"] == 2


@pytest.mark.parametrize(("args", "needle"), [
    (["--frames", "0"], "frames must be a positive integer"),
    (["--rounds", "0"], "rounds must be a positive integer"),
    (["--moves", "-1"], "--moves must be ≥ 0"),
    (["--opset", "3"], "opset 3 is not supported"),
    (["--rig", "missing.toml"], "missing.toml does not exist"),
])
def test_bad_distil_options_give_one_line(args: list[str], needle: str, residual_run: Path,
                                          tmp_path: Path, cli_error_line: Any) -> None:
    err = cli_error_line(["export-policy", str(residual_run), "--distil", *args, "-o",
                          str(tmp_path / "s.onnx")])
    assert needle in err


def test_distil_needs_an_output_and_a_recurrent_policy(residual_run: Path, tmp_path: Path,
                                                       cli_error_line: Any) -> None:
    assert "-o" in cli_error_line(["export-policy", str(residual_run), "--distil"])
    student = _random_student("tanh", obs_dim=9)
    path = write_policy_file(student_policy_file(student), tmp_path / "mlp" / "policy.json")
    err = cli_error_line(["export-policy", str(path), "--distil", "-o", str(tmp_path / "x.onnx")])
    assert "recurrent" in err
