"""``train(config) -> TrainResult``: one training run, from rig to saved policy.

Read top to bottom, a run is:

1. the rig: a rig file or a fitted surrogate (its uncertainty becomes the ``[randomize]``
   ranges: domain randomisation),
2. the run folder: ``config.json`` (the training settings and the resolved rig), or, with
   ``resume``, the settings and the latest checkpoint already there,
3. the training env: all rigs in one :class:`~feedvib.envs.FeedDriveVecEnv`, with
   potential-based reward shaping (:mod:`feedvib.train.shaping`) and, for the memoryless
   baselines, frame stacking,
4. the model: :class:`~feedvib.train.fast_recurrent.FastRecurrentPPO` with ``MlpLstmPolicy``
   (or SB3's PPO/SAC/DDPG), TensorBoard logs in ``tb/``,
5. learning with callbacks: statistics (``training.csv``), periodic evaluation on held-out
   moves (``eval.csv``, ``best_model.zip``), checkpoints, a progress bar; Ctrl-C saves a
   resumable checkpoint and ends the run cleanly,
6. the final model (``model.zip``), a last evaluation and the plots.

Next to each ``model.zip``/``best_model.zip`` of a ``ppo-lstm`` run goes its weights-only
policy file (``policy.json`` + ``policy.safetensors``, ``best_policy.*``;
:mod:`feedvib.policy_file`): what ``feedvib eval`` and ``export-policy`` read. The zips are
kept for ``--resume`` only. The frame-stacked baselines (ppo, sac, ddpg) are for the
comparison of training curves and are not deployable: they get no policy file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.config import RigConfig, rig_from_dict
from feedvib.errors import ConfigError, InputError, OutputError
from feedvib.policy_file import policy_path_for_model
from feedvib.train.build import (
    algo_class,
    command_lead_cycles,
    deployable_policy,
    make_model,
    make_planner,
    make_train_env,
    policy_saver,
    resolve_feedforward,
)
from feedvib.train.config import TrainConfig, load_train_config, train_config_from_dict
from feedvib.train.settle_choice import choice_trade, plan_label


@dataclass(frozen=True)
class TrainResult:
    """What a run produced."""

    run_dir: Path
    """The run folder."""
    algo: str
    """The algorithm trained."""
    steps: int
    """Env steps trained in total (including those before a resume)."""
    wall_time_s: float
    """Wall time of this call, s."""
    steps_per_s: float
    """Env steps per second of this call (training, evaluation and checkpoints included)."""
    success_rate: float
    """Success rate of the final model on the held-out moves."""
    mean_settling_s: float
    """Mean settling time of the final model's successful held-out moves, s."""
    median_settling_s: float
    """Median settling time over all held-out moves (inf when half or more failed), s."""
    best_success_rate: float
    """Best success rate seen by the periodic evaluations (and the final one)."""
    interrupted: bool
    """True when Ctrl-C ended the run early (a resumable checkpoint was saved)."""
    model_path: Path
    """``model.zip`` (or the interrupt checkpoint)."""
    policy_path: Path | None = None
    """``policy.json``, the weights-only final policy (None: interrupted, or a baseline)."""
    planning_s: float = 0.0
    """Wall time spent solving the feed-forward's grid plans before training, s (0 without
    a feed-forward; about a second a plan for ``feedforward=robust``)."""
    final_error_abs_mean_mm: float = float("nan")
    """Mean |final position error| of the final model's held-out moves, mm."""
    feedforward: str = ""
    """The plan the policy corrects, e.g. ``optimal + settle ζ 0.3, 8/s`` (empty: none)."""
    deployed_steps: int | None = None
    """Env steps of the evaluation the deployed ``best_policy.json`` is from (None: no
    evaluation kept)."""
    deployed_plan_alone: bool = False
    """The deployed policy is the plan alone: a residual policy's step-0 evaluation, whose
    zero-initialised correction is exactly 0."""
    feedforward_trade: str = ""
    """With ``feedforward=auto``: what the choice gave up on the model for speed off it
    (:func:`~feedvib.train.settle_choice.choice_trade`; empty: it took the fastest)."""

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()}


def resolve_rig(config: TrainConfig, rig: RigConfig | None = None) -> RigConfig:
    """The rig to train on: ``rig`` if given, else the config's surrogate over its rig file.

    :raises InputError: a missing or malformed surrogate file.
    """
    from feedvib.envs import resolve_config

    base = rig if rig is not None else config.rig_path
    try:
        resolved = resolve_config(base, config.surrogate_path)
    except ImportError:
        raise InputError("training on a surrogate needs feedvib.surrogate, which is not "
                         "installed; train on a rig file with --rig instead") from None
    return with_freq_margin(resolved, config.mode_freq_margin)


def with_freq_margin(rig: RigConfig, margin: float) -> RigConfig:
    """``rig`` with every mode's frequency range covering at least ±``margin`` of nominal.

    Each range becomes the union of the rig's own and ``f·(1 ± margin)``; ``margin`` 0 returns
    ``rig`` unchanged.
    """
    if margin <= 0:
        return rig
    rnd = rig.randomize

    def widen(current: tuple[float, float] | None, freq_hz: float) -> tuple[float, float]:
        lo, hi = (freq_hz, freq_hz) if current is None else current
        return (min(lo, freq_hz * (1.0 - margin)), max(hi, freq_hz * (1.0 + margin)))

    if rnd.mode_freq_hz is not None:
        ranges = tuple(widen(r, m.freq_hz) for r, m in zip(rnd.mode_freq_hz, rig.modes,
                                                            strict=True))
        rnd = dataclasses.replace(rnd, mode_freq_hz=ranges, freq_hz=ranges[0])
    else:
        # freq_hz draws the first mode; the others keep their ratio to it.
        rnd = dataclasses.replace(rnd, freq_hz=widen(rnd.freq_hz, rig.modes[0].freq_hz))
    return rig.replace(randomize=rnd)


def train(config: TrainConfig, rig: RigConfig | None = None, resume: bool = False,
          progress: Callable[[dict[str, Any]], None] | None = None,
          callbacks: list[Any] | None = None, init: Path | None = None,
          plan_rig: RigConfig | None = None) -> TrainResult:
    """Train a policy for the feed-drive task as ``config`` says.

    :param config: the run's settings (``run_dir`` is where everything lands).
    :param rig: train on this rig instead of ``config.rig_path``/``surrogate_path`` (for
        programmatic callers such as benchmarks and tuning).
    :param resume: continue the run in ``config.run_dir`` from its latest checkpoint, with
        the settings saved there (``config.total_steps`` may extend it).
    :param progress: called with the run's progress as dicts (see
        :class:`~feedvib.train.callbacks.ProgressHook`; the CLI passes its progress bar);
        None or False reports nothing.
    :param callbacks: extra SB3 callbacks (e.g. an Optuna pruner).
    :param init: start from the weights of this run folder's (or ``policy.json``'s)
        weights-only policy instead of a fresh network (:func:`init_settings` gives the
        settings it needs); nothing of that run is unpickled. Not with ``resume``.
    :param plan_rig: plan the feed-forward on this model instead of the training rig, and
        record it in the weights-only files: for learning on an axis (or a simulation of
        one), whose plant is the axis's while the plan stays its model's. Not with ``resume``.
    :raises OutputError: the run folder holds a run already and ``resume`` is false.
    :raises InputError: ``resume`` without a resumable run, or a bad surrogate file.
    :raises ConfigError: ``progress`` is neither callable nor None/False (``True``, the old
        "draw the bar" flag: the bar lives in ``feedvib.cli.live.RichProgress`` now).
    """
    if not (progress is None or progress is False or callable(progress)):
        raise ConfigError(f"progress must be a callable taking a dict, None or False, got "
                          f"{progress!r}; for the progress bar pass "
                          f"feedvib.cli.live.RichProgress()")
    import torch as th
    from stable_baselines3.common.callbacks import CallbackList

    from feedvib.train.callbacks import (
        Checkpoints,
        ExplorationSchedule,
        PeriodicEval,
        ProgressHook,
        ShapingSchedule,
        TrainingStats,
        checkpoint_path,
    )

    run_dir = Path(config.run_dir)
    if plan_rig is not None and resume:
        raise ConfigError("plan_rig applies to a new run; a resumed run plans on its own rig")
    if init is not None and (resume or config.algo != "ppo-lstm"):
        raise ConfigError("--init starts a new ppo-lstm run from a policy; it does not apply "
                          "to --resume or to the frame-stacked baselines")
    source = None
    if init is not None:
        from feedvib.policy_file import load_policy

        source = load_policy(init)  # plain JSON and tensors: read before anything is written
    # 1–2. Settings, rig and run folder.
    choice = None
    if resume:
        config, rig, checkpoint = _resume_state(run_dir, config.total_steps)
        run_dir = Path(config.run_dir)
    else:
        config.validate()
        rig = resolve_rig(config, rig)
        checkpoint = None
        _refuse_existing_run(run_dir)  # before the choice's half minute, not after it
        # The plan (feedforward=auto: chosen on the model) is part of the saved settings.
        config, planner, choice = resolve_feedforward(config, plan_rig or rig)
        _new_run_dir(run_dir, config, rig)
        if choice is not None:
            _write_choice(run_dir, choice)
    th.set_num_threads(config.torch_threads)
    stacked = config.algo != "ppo-lstm"

    # 3–4. Env and model.
    if resume:
        planner = make_planner(config, rig)
    planning_s = (choice.choosing_s if choice is not None
                  else 0.0 if planner is None else planner.solve_s)
    plan_text = "" if planner is None else _plan_label(config)
    trade = "" if choice is None else choice_trade(choice.candidates, choice.chosen)
    lead_cycles = command_lead_cycles(config, rig)
    if planner is not None:  # timed as the episodes run, whichever rig it plans on
        planner = planner.with_command_lead(lead_cycles)
    env = make_train_env(config, rig, planner)

    def plan_alone(steps: int | None) -> bool:
        return (steps == 0 and planner is not None and config.zero_init_correction
                and source is None)

    model = (_load_model(config, checkpoint, env) if checkpoint is not None
             else make_model(config, env, tensorboard_log=str(run_dir / "tb")))
    if source is not None:
        from feedvib.train.weights import load_policy_weights

        load_policy_weights(model.policy, source)
    if model.num_timesteps >= config.total_steps:
        raise InputError(f"{run_dir} already trained {model.num_timesteps} steps; pass more "
                         f"--steps to continue it")

    # 5. Learn.
    save_policy = None if stacked else policy_saver(config, plan_rig or rig)
    best_zip = run_dir / "best_model.zip"
    if (save_policy is not None and best_zip.is_file()
            and not policy_path_for_model(best_zip).is_file()):
        # A run from before the weights-only format: resuming unpickles this run's own zips
        # anyway, so give its best model the file deployment reads (else eval would silently
        # fall back to the final model).
        save_policy(algo_class(config.algo).load(best_zip, device="cpu"), best_zip)
    evaluator = PeriodicEval(run_dir, rig, config.eval_every_steps, config.eval_episodes,
                             config.eval_seed, config.frame_stack if stacked else None,
                             deployable=None if planner is None else
                             partial(deployable_policy, planner=planner),
                             distance_grid_mm=None if planner is None else planner.grid_mm,
                             save_policy=save_policy, nominal_share=config.nominal_share,
                             best_by=config.best_by, success_floor=config.best_success_floor,
                             final_error_bound_mm=config.best_final_error_mm,
                             min_gain_z=config.best_gain_z,
                             command_lead_cycles=lead_cycles)
    checkpoints = Checkpoints(run_dir, config.checkpoint_every_steps)
    stats_every = config.n_steps * config.n_envs if config.algo in ("ppo-lstm", "ppo") \
        else 10 * config.n_envs * rig.task.horizon_steps
    all_callbacks = [TrainingStats(run_dir / "training.csv", stats_every,
                                   rig.limits.velocity_mm_s),
                     evaluator, checkpoints,
                     *([ProgressHook(config.total_steps, evaluator, progress)] if progress
                       else []),
                     *(callbacks or [])]
    if config.log_std_final is not None and config.algo in ("ppo-lstm", "ppo"):
        all_callbacks.append(ExplorationSchedule(config.log_std_init, config.log_std_final,
                                                 config.log_std_anneal_steps))
    if config.shaping_fade_start_steps is not None:
        all_callbacks.append(ShapingSchedule(config.shaping_fade_start_steps,
                                             config.shaping_fade_steps))
    start_steps, t0 = model.num_timesteps, time.perf_counter()
    interrupted = False
    try:
        model.learn(config.total_steps - model.num_timesteps, callback=CallbackList(all_callbacks),
                    reset_num_timesteps=checkpoint is None, tb_log_name=config.algo)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        env.close()
    wall = time.perf_counter() - t0

    if interrupted:
        # A checkpoint is the state to resume from; the final-model files are left alone.
        path = checkpoint_path(run_dir, model.num_timesteps)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
        last = evaluator.last
        return TrainResult(run_dir, config.algo, model.num_timesteps, wall,
                           (model.num_timesteps - start_steps) / max(wall, 1e-9),
                           last.success_rate if last else math.nan,
                           last.mean_settling_s if last else math.nan,
                           last.median_settling_s if last else math.nan,
                           _best(evaluator), True, path, planning_s=planning_s,
                           feedforward=plan_text, deployed_steps=evaluator.best_steps,
                           deployed_plan_alone=plan_alone(evaluator.best_steps),
                           feedforward_trade=trade)

    # 6. Final model, a checkpoint to extend the run from, last evaluation, plots.
    model.save(run_dir / "model.zip")
    policy_path = None if save_policy is None else save_policy(model, run_dir / "model.zip")
    if not checkpoint_path(run_dir, model.num_timesteps).exists():
        checkpoints.save()
    final = evaluator.last
    if final is None or evaluator.last_steps != model.num_timesteps:
        final = evaluator.evaluate()
    # The traces' env and baselines act at once: so does the plan drawn there.
    _write_plots(run_dir, deployable_policy(
        model, 1, None if planner is None else planner.with_command_lead(0)), rig, config)
    return TrainResult(run_dir, config.algo, model.num_timesteps, wall,
                       (model.num_timesteps - start_steps) / max(wall, 1e-9),
                       final.success_rate, final.mean_settling_s, final.median_settling_s,
                       _best(evaluator), False, run_dir / "model.zip", policy_path,
                       planning_s, final.final_error_abs_mean_mm, plan_text,
                       evaluator.best_steps, plan_alone(evaluator.best_steps), trade)


def _write_choice(run_dir: Path, choice: Any) -> None:
    """``feedforward_choice.json``: the candidates of ``feedforward=auto`` and their moves."""
    from feedvib.jsonsafe import to_jsonable

    document = {"chosen": choice.chosen.label, "choosing_s": choice.choosing_s,
                "reused": choice.reused,
                "candidates": [{"label": c.label, **dataclasses.asdict(c)}
                               for c in choice.candidates]}
    try:
        (run_dir / "feedforward_choice.json").write_text(
            json.dumps(to_jsonable(document), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"cannot write {run_dir}/feedforward_choice.json: {exc}") from None


def _plan_label(config: TrainConfig) -> str:
    """What the policy corrects, in words (``robust``, ``optimal + settle ζ 0.3, 8/s``)."""
    return plan_label(config.feedforward, config.settle_damping,
                      config.settle_bandwidth_per_s, config.settle_lead,
                      config.settle_lead_fraction, config.settle_adapt)


def train_from_options(run_dir: Path, rig_path: Path | None = None,
                       surrogate_path: Path | None = None, steps: int | None = None,
                       seed: int = 0, resume: bool = False, algo: str = "ppo-lstm",
                       n_envs: int | None = None,
                       progress: Callable[[dict[str, Any]], None] | None = None,
                       settings: dict[str, Any] | None = None,
                       init: Path | None = None) -> TrainResult:
    """``feedvib train``'s options → :func:`train` (defaults of :class:`TrainConfig`).

    With ``resume`` the settings saved in the run folder apply; ``steps`` may extend them.
    With ``init`` the run starts from that run's weights-only policy, with its settings
    (:func:`init_settings`) under ``settings``.

    :param settings: further :class:`TrainConfig` fields by name (``--set KEY=VALUE``).
    :raises ConfigError: zero or negative ``steps`` or ``n_envs``, an unknown setting, or
        ``settings`` together with ``resume``.
    """
    if steps is not None and steps < 1:
        raise ConfigError(f"--steps must be at least 1, got {steps}")
    if n_envs is not None and n_envs < 1:
        raise ConfigError(f"--n-envs must be at least 1, got {n_envs}")
    if resume and settings:
        raise ConfigError("--set does not apply to --resume: a resumed run keeps its settings")
    if resume:
        saved = load_train_config(Path(run_dir) / "config.json")
        saved.run_dir = str(run_dir)
        if steps is not None:
            saved.total_steps = steps
        return train(saved, resume=True, progress=progress)
    fields = {}
    if init is not None:
        from feedvib.policy_file import load_policy

        fields.update(init_settings(load_policy(init).meta))
    fields.update(settings or {})
    fields.update(run_dir=str(run_dir), rig_path=None if rig_path is None else str(rig_path),
                  surrogate_path=None if surrogate_path is None else str(surrogate_path),
                  algo=algo, seed=seed)
    config = train_config_from_dict(fields)
    if steps is not None:
        config.total_steps = steps
    if n_envs is not None:
        config.n_envs = n_envs
    return train(config, progress=progress, init=init)


#: Settings of the policy's own run that say nothing about a new run's network or task.
_NOT_INHERITED = ("run_dir", "rig_path", "surrogate_path", "seed", "total_steps", "algo")


def init_settings(meta: dict[str, Any]) -> dict[str, Any]:
    """The :class:`TrainConfig` fields a run continuing from a weights-only policy starts with.

    The policy's own training settings (its ``train`` document), its network's sizes (from
    ``architecture``, which every file has), and exploration starting where that run's
    schedule ended (its final log σ: the policy is already good, and the early, wider noise
    would first undo it). A file without training settings is a network that commands the
    axis alone (``feedforward=none``), as :func:`feedvib.evaluate.inference.deployed_policy`
    reads it.

    :param meta: the ``policy.json`` document.
    """
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    train = meta.get("train") or {}
    fields = {k: v for k, v in train.items() if k in names and k not in _NOT_INHERITED}
    if not train:
        fields["feedforward"] = "none"
    arch = meta.get("architecture") or {}
    if "lstm_hidden_size" in arch:
        fields["lstm_hidden_size"] = int(arch["lstm_hidden_size"])
    pi = (arch.get("net_arch") or {}).get("pi")
    if pi:
        fields["net_arch"] = [int(n) for n in pi]
    log_std = meta.get("log_std")
    final = fields.get("log_std_final", TrainConfig.log_std_final)
    if final is not None:
        fields["log_std_init"] = float(final)
    elif log_std:
        fields["log_std_init"] = float(np.mean(log_std))
    return fields


def _load_model(config: TrainConfig, checkpoint: Path, env: Any) -> Any:
    cls = algo_class(config.algo)
    return cls.load(checkpoint, env=env, device="cpu",
                    tensorboard_log=str(Path(config.run_dir) / "tb"))


def _refuse_existing_run(run_dir: Path) -> None:
    """:raises OutputError: ``run_dir`` holds a training run already."""
    if (run_dir / "config.json").exists():
        raise OutputError(f"{run_dir} holds a training run already; pass --resume to continue "
                          f"it or choose another -o folder")


def _new_run_dir(run_dir: Path, config: TrainConfig, rig: RigConfig) -> None:
    """Create the run folder and write ``config.json``; refuse to overwrite a run."""
    _refuse_existing_run(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(
            json.dumps({"train": config.to_dict(), "rig": rig.to_dict()}, indent=2) + "\n",
            encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"cannot write the run folder {run_dir}: {exc}") from None


def _resume_state(run_dir: Path, total_steps: int) -> tuple[TrainConfig, RigConfig, Path]:
    """Settings, rig and latest checkpoint of an existing run."""
    from feedvib.train.callbacks import latest_checkpoint

    saved = load_train_config(run_dir / "config.json")
    try:
        rig = rig_from_dict(json.loads((run_dir / "config.json").read_text())["rig"],
                            source=str(run_dir / "config.json"))
    except (KeyError, ConfigError) as exc:
        raise InputError(f"{run_dir}/config.json holds no usable rig ({exc})") from None
    checkpoint = latest_checkpoint(run_dir)
    if checkpoint is None:
        raise InputError(f"{run_dir} has no checkpoint to resume from "
                         f"(checkpoints/step_*.zip)")
    saved.total_steps = total_steps
    saved.run_dir = str(run_dir)
    return saved.validate(), rig, checkpoint


def _best(evaluator: Any) -> float:
    return evaluator.best_key[0] if math.isfinite(evaluator.best_key[0]) else math.nan


def _write_plots(run_dir: Path, policy: Any, rig: RigConfig, config: TrainConfig) -> None:
    from feedvib.train.plots import plot_eval_traces, plot_training

    plot_training(run_dir / "training.csv", run_dir / "eval.csv", run_dir / "training.png")
    if config.plot_moves:
        plot_eval_traces(policy, rig, run_dir / "eval_traces.png", n_moves=config.plot_moves,
                         frame_stack=config.frame_stack if config.algo != "ppo-lstm" else None,
                         seed=config.eval_seed)
