"""Distil the recurrent policy into a frame-stacked MLP that TwinCAT's real-time runtime runs.

TwinCAT's hard-real-time ML runtime (TF3810) documents multi-layer perceptrons (ONNX ``Gemm``
or ``MatMul`` + ``Add``, then an activation) and no recurrent layers (plc/README.md). So the
LSTM of a trained policy is replaced by a **student**: a plain MLP on the last ``K``
observations (:class:`DistilConfig`), taught by DAgger (Ross et al., 2011) on the env the
policy was trained on:

1. round 0 rolls out the teacher alone; every later round rolls out a mixture (each env and
   step acts with the teacher with probability ``β_i = beta_decay**i``, else with the
   current student), so the student also sees the states its own mistakes lead to;
2. every visited observation window is labelled with the teacher's deterministic action
   (the teacher runs on every step of every trajectory, keeping its LSTM state on the
   trajectory actually flown);
3. the labels are aggregated over rounds and the student is fitted to all of them (MSE,
   warm-started from the previous round).

A residual policy's student replaces only its network: the env is the training env with its
feed-forward (:class:`~feedvib.envs.feedforward.FeedforwardVecEnv`), so the student sees the
same plan channels and its output is the same correction; deployed, it sits inside the same
:class:`~feedvib.control.feedforward.FeedforwardPolicy` (:func:`feedvib.evaluate.inference.
deployed_policy`).

The student is written weights-only (kind ``mlp-framestack``, :mod:`feedvib.policy_file`;
run by :class:`feedvib.evaluate.framestack.FrameStackMlpPolicy`) and to ONNX with
:data:`ALLOWED_OPS` only (:func:`export_student_onnx`). Its input standardisation and output
scale are folded into the first and last layers, so the file is the bare MLP.
Everything is seeded: the same seed gives the same student.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from feedvib.errors import ConfigError, InputError, OutputError
from feedvib.policy_file import PolicyFile
from feedvib.train.student import (
    DistilConfig,
    Student,
    compare_student,
    export_student_onnx,
    onnx_op_types,
    student_policy_file,
)

if TYPE_CHECKING:
    import torch as th

Progress = Callable[[dict[str, Any]], None]
"""Called after every round with ``round``, ``rounds``, ``beta``, ``samples``, ``loss``
(the last fit's mean MSE on standardised labels) and ``student_share`` (of the steps flown)."""


# --- the teacher ---------------------------------------------------------------------------


class TorchTeacher:
    """A weights-only ``lstm`` policy's deterministic actor for a batch of envs (torch).

    SB3's ``predict`` contract on a batch, the LSTM states kept inside; the same step as the
    exported ONNX graph (:func:`feedvib.train.export.actor_module`), which
    ``tests/test_export_policy.py`` holds to the numpy :class:`~feedvib.evaluate.inference.
    LstmPolicy` that ``feedvib eval`` deploys.

    :param policy: the teacher's policy file.
    """

    def __init__(self, policy: PolicyFile) -> None:
        from feedvib.train.export import actor_module

        self.module = actor_module(policy)
        arch = policy.architecture
        self.obs_dim = int(arch["observation_size"])
        self.layers, self.hidden = int(arch["lstm_layers"]), int(arch["lstm_hidden_size"])
        self.source = policy
        self.last_value = math.nan
        self.h: Any = None
        self.c: Any = None

    def reset(self) -> None:
        self.h = self.c = None

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        import torch as th

        obs = th.as_tensor(np.asarray(observation, np.float32).reshape(-1, self.obs_dim))
        n = obs.shape[0]
        if self.h is None or self.h.shape[1] != n:
            self.h = th.zeros(self.layers, n, self.hidden)
            self.c = th.zeros_like(self.h)
            starts = th.ones(n)
        else:
            starts = (th.ones(n) if episode_start is None else
                      th.as_tensor(np.asarray(episode_start, np.float32).reshape(-1)))
        with th.no_grad():
            action, self.h, self.c = self.module(obs, self.h, self.c, starts)
        return action.numpy(), state


# --- DAgger --------------------------------------------------------------------------------


def _make_net(config: DistilConfig, n_in: int, n_out: int) -> th.nn.Module:
    from torch import nn

    activation = nn.Tanh if config.activation == "tanh" else nn.ReLU
    layers: list[nn.Module] = []
    width = n_in
    for size in config.net_arch:
        layers += [nn.Linear(width, size), activation()]
        width = size
    head = nn.Linear(width, n_out)
    # Zero output at the start, as the teacher's own head starts: a residual student then
    # plays the plan until the labels say otherwise (and stays on it for a teacher that has
    # not moved off it, whose labels are all 0).
    nn.init.zeros_(head.weight)
    nn.init.zeros_(head.bias)
    layers.append(head)
    return nn.Sequential(*layers)


def _student_actions(student: Student | None, windows: np.ndarray) -> np.ndarray:
    import torch as th

    assert student is not None
    x = (windows - student.input_mean) / student.input_std
    with th.no_grad():
        y = student.net(th.as_tensor(x, dtype=th.float32)).numpy()
    return y * student.label_std + student.label_mean


def _fit(student: Student, inputs: np.ndarray, labels: np.ndarray, round_index: int) -> float:
    """``gradient_steps`` Adam steps on the aggregated labels; the mean loss of the last
    tenth of the steps."""
    import torch as th

    config = student.config
    x = th.as_tensor(((inputs - student.input_mean) / student.input_std).astype(np.float32))
    y = th.as_tensor(((labels - student.label_mean) / student.label_std).astype(np.float32))
    generator = th.Generator().manual_seed(config.seed * 1009 + round_index)
    optimiser = th.optim.Adam(student.net.parameters(), lr=config.learning_rate)
    steps = config.gradient_steps
    losses: list[float] = []
    student.net.train()
    for step in range(steps):
        # Cosine from lr to lr/20 over the round.
        scale = 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * step / steps))
        for group in optimiser.param_groups:
            group["lr"] = config.learning_rate * scale
        index = th.randint(0, len(x), (min(config.batch_size, len(x)),), generator=generator)
        loss = th.mean((student.net(x[index]) - y[index]) ** 2)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step >= steps - max(1, steps // 10):
            losses.append(float(loss.detach()))
    student.net.eval()
    return float(np.mean(losses))


def dagger(teacher: Any, env: Any, config: DistilConfig,
           progress: Progress | None = None) -> Student:
    """Fit a frame-stacked MLP to ``teacher`` by DAgger on ``env``.

    :param teacher: SB3's ``predict`` contract on a batch of ``env.num_envs`` (deterministic
        actions, its own recurrent state; ``episode_start`` resets it).
    :param env: a VecEnv (auto-reset) whose observations the teacher takes.
    :param config: the student's shape and the schedule (validated here).
    :param progress: called after every round (see :data:`Progress`).
    """
    import torch as th

    config.validate()
    threads = th.get_num_threads()
    th.set_num_threads(config.torch_threads)
    try:
        return _dagger(teacher, env, config, progress)
    finally:
        th.set_num_threads(threads)


def _dagger(teacher: Any, env: Any, config: DistilConfig, progress: Progress | None) -> Student:
    import torch as th

    th.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    n_envs = env.num_envs
    k = config.frames
    obs = np.asarray(env.reset(), np.float32)
    obs_dim = obs.shape[1]
    window = np.zeros((n_envs, k, obs_dim), np.float32)
    starts = np.ones(n_envs, dtype=bool)
    inputs: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    student: Student | None = None
    history: list[dict[str, Any]] = []
    for round_index in range(config.rounds):
        beta = 1.0 if student is None else config.beta_decay ** round_index
        round_x = np.empty((config.steps_per_round, n_envs, k * obs_dim), np.float32)
        round_y: list[np.ndarray] = []
        flown_by_student = 0
        for t in range(config.steps_per_round):
            window[starts] = 0.0
            window = np.roll(window, -1, axis=1)
            window[:, -1] = obs
            flat = window.reshape(n_envs, -1)
            round_x[t] = flat
            label, _ = teacher.predict(obs, episode_start=starts, deterministic=True)
            label = np.asarray(label, np.float64).reshape(n_envs, -1)
            round_y.append(label)
            action = label
            if student is not None:
                use_student = rng.random(n_envs) >= beta
                if use_student.any():
                    action = label.copy()
                    action[use_student] = _student_actions(student, flat[use_student])
                    flown_by_student += int(use_student.sum())
            obs, _, dones, _ = env.step(action.astype(np.float32))
            obs = np.asarray(obs, np.float32)
            starts = np.asarray(dones, dtype=bool)
        inputs.append(round_x.reshape(-1, k * obs_dim))
        labels.append(np.stack(round_y).reshape(-1, round_y[0].shape[1]))
        if student is None:
            # The scaling is fixed from the teacher's own round, so later rounds refine the
            # same network. Constant channels (std 0) keep scale 1.
            x0, y0 = inputs[0].astype(np.float64), labels[0]
            in_std = x0.std(axis=0)
            out_std = y0.std(axis=0)
            student = Student(net=_make_net(config, k * obs_dim, y0.shape[1]), config=config,
                              obs_dim=obs_dim, input_mean=x0.mean(axis=0),
                              input_std=np.where(in_std > 1e-6, in_std, 1.0),
                              label_mean=y0.mean(axis=0),
                              label_std=np.where(out_std > 1e-9, out_std, 1.0))
        loss = _fit(student, np.concatenate(inputs), np.concatenate(labels), round_index)
        report = {"round": round_index + 1, "rounds": config.rounds, "beta": beta,
                  "samples": int(sum(len(x) for x in inputs)), "loss": loss,
                  "student_share": flown_by_student / (n_envs * config.steps_per_round)}
        history.append(report)
        if progress:
            progress(report)
    assert student is not None
    student.history = history
    return student


# --- from a run folder ---------------------------------------------------------------------


def _train_settings(teacher: PolicyFile) -> Any:
    """The teacher's :class:`~feedvib.train.config.TrainConfig` (defaults without one)."""
    from feedvib.train.config import TrainConfig, train_config_from_dict

    train = teacher.meta.get("train")
    if not isinstance(train, dict):
        return dataclasses.replace(TrainConfig(), feedforward="none")
    try:
        return train_config_from_dict(train)
    except ConfigError as exc:
        raise InputError(f"{teacher.path}: its training settings are unusable ({exc})") \
            from None


def distil_env(teacher: PolicyFile, rig: Any, n_envs: int, seed: int) -> Any:
    """The teacher's training env (its rig's randomisation, nominal share and, for a residual
    policy, the feed-forward on the same plan grid; the command delay as deployed), without
    the reward shaping (DAgger needs no rewards)."""
    from feedvib.envs import FeedDriveVecEnv
    from feedvib.train.build import command_lead_cycles, make_planner

    settings = _train_settings(teacher)
    planner = make_planner(dataclasses.replace(settings, algo="ppo-lstm"), rig)
    env: Any = FeedDriveVecEnv(rig, n_envs=n_envs, seed=seed,
                               distance_grid_mm=None if planner is None else planner.grid_mm,
                               nominal_share=settings.nominal_share,
                               command_lead_cycles=command_lead_cycles(settings, rig))
    if planner is not None:
        from feedvib.envs.feedforward import FeedforwardVecEnv

        env = FeedforwardVecEnv(env, planner)
    expected = int(teacher.architecture["observation_size"])
    if env.observation_space.shape != (expected,):
        raise InputError(f"{teacher.path}: the policy takes {expected} observations, its "
                         f"training env gives {env.observation_space.shape[0]}")
    return env


def compare_on_moves(policies: dict[str, Any], truth: Any, n_moves: int = 50,
                     seed: int = 0, freq_scale: float = 1.0) -> dict[str, dict[str, Any]]:
    """Each policy on the same seeded moves on the ``truth`` plant
    (:func:`feedvib.evaluate.batch.run_moves`): success rate and median settling time.

    :param policies: name → a batched policy (SB3's ``predict`` contract) or a factory.
    :param freq_scale: the true mode frequencies are the rig's times this (1: nominal).
    """
    from feedvib.envs.core import FeedDriveBatch
    from feedvib.evaluate.batch import run_moves
    from feedvib.metrics import summarize
    from feedvib.plant.params import nominal_params

    start, target = FeedDriveBatch(truth, n_moves, randomize=False).sample_move(
        np.random.default_rng(seed), n_moves)
    params = nominal_params(truth, n_moves, n_modes=len(truth.modes))
    params.freq_hz = params.freq_hz * freq_scale
    out: dict[str, dict[str, Any]] = {}
    for name, policy in policies.items():
        metrics = run_moves(policy() if callable(policy) else policy, truth, start, target,
                            params, seed=seed)
        row = summarize(metrics)
        out[name] = {"success_rate": row["success_rate"],
                     "settling_median_s": row["settling_median_s"],
                     "settling_median_all_s": row["settling_median_all_s"],
                     "residual_mean_mm": row["residual_mean_mm"],
                     "settling_s": [m.settling_time_s for m in metrics]}
    return out


def deployed_teacher(teacher: PolicyFile, rig: Any) -> Any:
    """The teacher as ``deployed_policy`` runs it, batched: the torch actor, inside the plan
    of a residual policy."""
    from feedvib.control.feedforward import FeedforwardPolicy, planner_for

    network = TorchTeacher(teacher)
    # The same planner and detune as the deployed policy's (and the training env's).
    planner = planner_for(rig, teacher.meta.get("train"))
    return network if planner is None else FeedforwardPolicy(network, planner)


@dataclass(frozen=True)
class DistilResult:
    """What :func:`distil_policy` wrote and measured."""

    onnx_path: Path
    student_path: Path
    """The student's ``policy.json``."""
    teacher_path: Path
    frames: int
    net_arch: list[int]
    onnx_ops: list[str]
    checked_steps: int
    """Steps of the whole move over which ONNX, torch and numpy were compared."""
    max_abs_diff: float
    """Largest |ONNX − torch| (and ONNX − numpy) of the student's output over that move."""
    n_moves: int
    teacher: dict[str, Any]
    student: dict[str, Any]
    rounds: list[dict[str, Any]]

    def to_dict(self) -> dict[str, Any]:
        return {k: str(v) if isinstance(v, Path) else v
                for k, v in dataclasses.asdict(self).items()}


def distil_policy(run: str | Path, onnx_path: str | Path, student_dir: str | Path | None = None,
                  config: DistilConfig | None = None, n_moves: int = 50, opset: int = 17,
                  tolerance: float = 1e-5, progress: Progress | None = None,
                  truth: Any = None) -> DistilResult:
    """``feedvib export-policy RUN --distil``: distil, write, check, compare.

    :param run: a run folder or its policy file (kind ``lstm``).
    :param onnx_path: the student's ONNX file.
    :param student_dir: folder of the student's ``policy.json`` (default: the ONNX path
        without its suffix).
    :param config: the distillation (default :class:`DistilConfig`).
    :param n_moves: seeded moves on which student and teacher are compared (0: none).
    :param tolerance: largest accepted |ONNX − torch| over the checked move.
    :param truth: the rig (config or TOML file) whose nominal plant teacher and student are
        compared on (default: the rig the policy file records, its model). The student is
        always taught on the policy's own training env.
    :raises InputError: no or a broken policy file, not an ``lstm`` one, a policy file without
        its rig.
    :raises OutputError: files that cannot be written, or an ONNX graph that does not match.
    """
    from feedvib.evaluate.inference import deployed_policy
    from feedvib.policy_file import find_policy_file, read_policy_file, write_policy_file
    from feedvib.train.export import check_opset, policy_rig

    config = (config or DistilConfig()).validate()
    check_opset(opset)
    if n_moves < 0:
        raise InputError(f"--moves must be ≥ 0, got {n_moves}")
    teacher_path = find_policy_file(run)
    teacher = read_policy_file(teacher_path)
    if teacher.kind != "lstm":
        raise InputError(f"{str(teacher_path)!r} is a {teacher.kind!r} policy; --distil "
                         "distils a recurrent (kind 'lstm') one")
    rig = policy_rig(teacher)
    if rig is None:
        raise InputError(f"{str(teacher_path)!r} records no rig to distil on; write it again "
                         "with `feedvib train` or `export-policy --weights-only`")
    if truth is not None:
        from feedvib.envs import resolve_config

        truth = resolve_config(truth)
    onnx_path = Path(onnx_path)
    student_dir = Path(student_dir) if student_dir is not None else onnx_path.with_suffix("")
    env = distil_env(teacher, rig, config.n_envs, config.seed)
    teacher_actor = TorchTeacher(teacher)
    student = dagger(teacher_actor, env, config, progress)
    student_file = student_policy_file(student, teacher)
    student_path = write_policy_file(student_file, student_dir / "policy.json")
    out = export_student_onnx(student_file, onnx_path, opset=opset)
    # A whole move of the deployed student: the windows its network saw, step by step.
    deployed = deployed_policy(student_file)
    windows = _move_windows(deployed, rig, seed=config.seed)
    diffs = compare_student(student_file, out, windows)
    worst = max(diffs["onnx_vs_torch"], diffs["onnx_vs_numpy"])
    if not worst <= tolerance:
        raise OutputError(f"the student's ONNX graph differs from torch by {worst:.3g} "
                          f"(> {tolerance:g}); {str(out)!r} should not be deployed")
    rows: dict[str, dict[str, Any]] = {}
    if n_moves:
        rows = compare_on_moves({"teacher": lambda: deployed_teacher(teacher, rig),
                                 "student": lambda: deployed_policy(student_file)},
                                rig if truth is None else truth, n_moves, seed=config.seed)
    return DistilResult(onnx_path=out, student_path=student_path, teacher_path=teacher_path,
                        frames=config.frames, net_arch=list(config.net_arch),
                        onnx_ops=sorted(onnx_op_types(out)), checked_steps=len(windows),
                        max_abs_diff=worst, n_moves=n_moves, teacher=rows.get("teacher", {}),
                        student=rows.get("student", {}), rounds=student.history)


def _move_windows(deployed: Any, rig: Any, seed: int) -> np.ndarray:
    """The student network's input windows over one whole seeded move on the nominal rig."""
    from feedvib.envs.core import FeedDriveBatch
    from feedvib.evaluate.batch import run_moves
    from feedvib.plant.params import nominal_params

    network = getattr(deployed, "inner", deployed)
    seen: list[np.ndarray] = []
    stacked = network.stacked

    def spy(observation: np.ndarray, episode_start: np.ndarray | None = None) -> np.ndarray:
        seen.append(stacked(observation, episode_start).copy())
        return seen[-1]

    network.stacked = spy
    start, target = FeedDriveBatch(rig, 1, randomize=False).sample_move(
        np.random.default_rng(seed), 1)
    run_moves(deployed, rig, start, target, nominal_params(rig, 1, n_modes=len(rig.modes)),
              seed=seed)
    return np.concatenate(seen)
