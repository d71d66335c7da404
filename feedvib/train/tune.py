"""Hyperparameter search for the PPO-LSTM agent with Optuna.

One *trial* trains the agent ``feedvib train`` trains (the env and model of
:mod:`feedvib.train.ppo_lstm`: fast RecurrentPPO, reward shaping, vectorised rigs) for a fixed
step budget, with the hyperparameters the TPE sampler proposes
(:func:`~feedvib.train.search_space.sample_hyperparameters`), into its own folder ``RUN/trials/<study>/<number>``. Every ``eval_every_steps`` the policy runs
a fixed set of held-out moves (:func:`~feedvib.train.evaluation.evaluate_policy_batch`, the
same moves in every evaluation of every trial, so the values compare); the success rate or the
mean return is reported to the trial, and the median pruner stops trials that fall below the
median of earlier trials at the same step.

Studies live in an Optuna storage (:mod:`feedvib.train.study_storage`). By default it is a journal file inside the run folder;
``storage="postgresql://user@host/db"`` (any SQLAlchemy URL) lets many worker processes on
many machines fill one study: each worker loads the study by name (``load_if_exists``) and
asks the shared storage for its next trial, so trial numbers never collide. Workers on a shared
storage draw their sampler seed from fresh entropy (two workers started with the same
``seed`` would otherwise propose the same first trials), and TPE's constant liar keeps
concurrent workers from proposing the point another one is still evaluating.

Outputs in the run folder: ``best_params.json`` (best value, its Optuna params and the
``TrainConfig`` settings that reproduce it), ``trials.csv``, ``optimization_history.png`` and,
when this worker ran the best trial, ``best_model.zip`` (for training on) and its weights-only
``best_policy.json`` (what ``feedvib export-policy`` and ``feedvib eval`` read).
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import socket
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from feedvib.errors import InputError, OutputError
from feedvib.policy_file import POLICY_FILES, read_policy_file, write_policy_file
from feedvib.train.search_space import TUNED_SETTINGS, sample_hyperparameters
from feedvib.train.study_storage import open_storage

if TYPE_CHECKING:
    import optuna

    from feedvib.config import RigConfig
    from feedvib.train.evaluation import TrainEvalResult

METRICS = ("return", "success")


#: Errors that fail one trial and let the study go on (diverging settings: NaN losses, NaN
#: distribution parameters, non-finite evaluations).
CAUGHT: tuple[type[Exception], ...] = (ValueError, FloatingPointError, RuntimeError)



@dataclass(frozen=True)
class TuneConfig:
    """Settings of one tuning worker.

    :param out_dir: run folder for the outputs (and the default journal storage).
    :param n_trials: trials this worker runs (a shared study holds all workers' trials).
    :param steps_per_trial: environment steps each trial trains for.
    :param rig: rig TOML file (default: the reference rig).
    :param surrogate: fitted surrogate file whose plant and uncertainty replace the rig's
        (the rig, or the reference rig, supplies everything else).
    :param storage: SQLAlchemy URL (``postgresql://…``, ``sqlite:///…``) or a ``.journal``
        file; default: ``out_dir/study.journal``.
    :param study_name: study to create or join (default: the run folder's name).
    :param seed: seeds the models and envs of trial ``k`` with ``seed + k``, and the sampler
        when the storage is the run folder's own.
    :param n_envs: rigs stepped together in training (default: ``TrainConfig``'s).
    :param eval_every_steps: environment steps between evaluations (default: a quarter of
        the budget).
    :param eval_episodes: held-out moves per evaluation (one batch).
    :param metric: ``"return"`` (mean episode return) or ``"success"`` (success rate).
    :param settings: training settings every trial keeps (``--set``): ``TrainConfig`` fields
        that neither the study tunes (:data:`TUNED_SETTINGS`) nor the options above set.
    """

    out_dir: Path
    n_trials: int = 20
    steps_per_trial: int = 50_000
    rig: Path | None = None
    surrogate: Path | None = None
    storage: str | None = None
    study_name: str | None = None
    seed: int = 0
    n_envs: int | None = None
    eval_every_steps: int | None = None
    eval_episodes: int = 32
    metric: str = "success"
    eval_seed: int = 1_000_003
    """Seed of the held-out moves, the same for every trial (``TrainConfig``'s default)."""
    settings: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> TuneConfig:
        if self.n_trials < 1:
            raise InputError(f"--trials must be at least 1, got {self.n_trials}")
        if self.steps_per_trial < 1:
            raise InputError(f"--steps-per-trial must be positive, got {self.steps_per_trial}")
        if self.n_envs is not None and self.n_envs < 1:
            raise InputError(f"--n-envs must be at least 1, got {self.n_envs}")
        if self.eval_episodes < 1:
            raise InputError(f"--eval-episodes must be at least 1, got {self.eval_episodes}")
        if self.eval_every_steps is not None and self.eval_every_steps < 1:
            raise InputError(f"--eval-every must be positive, got {self.eval_every_steps}")
        if self.metric not in METRICS:
            raise InputError(f"--metric must be one of {', '.join(METRICS)}, not {self.metric!r}")
        for name, path in (("rig", self.rig), ("surrogate", self.surrogate)):
            if path is not None and not Path(path).is_file():
                raise InputError(f"--{name} {str(path)!r} is not a file")
        for key in sorted(self.settings):
            if key in TUNED_SETTINGS:
                raise InputError(f"--set {key}: the study tunes it; leave it out")
            if key in _OPTION_SETTINGS:
                raise InputError(f"--set {key}: set it with {_OPTION_SETTINGS[key]}")
        from feedvib.train.config import train_config_from_dict

        train_config_from_dict(dict(self.settings))  # unknown keys, wrong types: ConfigError
        return self

    @property
    def eval_interval(self) -> int:
        return self.eval_every_steps or max(1, self.steps_per_trial // 4)

    @property
    def name(self) -> str:
        return self.study_name or Path(self.out_dir).resolve().name


@dataclass
class TuneResult:
    """What a tuning worker left behind."""

    study_name: str
    storage: str
    """The storage, with any password hidden."""
    metric: str
    n_trials: int
    """Trials in the whole study (all workers)."""
    n_complete: int
    n_pruned: int
    n_failed: int
    best_trial: int | None
    best_value: float | None
    best_params: dict[str, Any]
    """The sampler's parameters of the best trial."""
    best_train_config: dict[str, Any]
    """The best trial's ``TrainConfig`` settings (``TrainConfig(**these)`` trains it again)."""
    best_run_dir: str | None
    """The best trial's run folder (on the machine of the worker that ran it)."""
    paths: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_OPTION_SETTINGS = {
    "run_dir": "-o", "total_steps": "--steps-per-trial", "rig_path": "--rig",
    "surrogate_path": "--surrogate", "seed": "--seed", "n_envs": "--n-envs",
    "eval_every_steps": "--eval-every", "eval_episodes": "--eval-episodes",
    "eval_seed": "the study's fixed held-out moves"}
"""``TrainConfig`` fields a trial takes from the tuning options, and where they are set."""


# --- reporting to the trial -----------------------------------------------------------------

def metric_value(result: TrainEvalResult, metric: str) -> float:
    """The objective of one evaluation: success rate or mean return (higher is better)."""
    return result.success_rate if metric == "success" else result.mean_return


def trial_callback(trial: optuna.Trial, rig: RigConfig, config: TuneConfig,
                   planner: Any = None, command_lead_cycles: int = 0) -> Any:
    """The SB3 callback of a trial's ``model.learn``: evaluates every ``config.eval_interval``
    steps on the held-out moves, reports to ``trial``, stops learning when the pruner says so,
    and evaluates once more at the end (the trial's value).

    :param planner: a residual policy's plans (``build.make_planner``); None: none.
    :param command_lead_cycles: PLC cycles from a state to its command taking effect, as the
        trial's training env has them (``build.command_lead_cycles``)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from feedvib.train.build import deployable_policy
    from feedvib.train.evaluation import evaluate_policy_batch

    class OptunaTrialReport(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next_eval = config.eval_interval
            self.pruned = False
            self.last: TrainEvalResult | None = None
            self.last_step = -1

        def evaluate(self) -> None:
            policy = deployable_policy(self.model, config.eval_episodes, planner)
            self.last = evaluate_policy_batch(
                policy, rig, config.eval_episodes, config.eval_seed,
                distance_grid_mm=None if planner is None else planner.grid_mm,
                command_lead_cycles=command_lead_cycles)
            self.last_step = self.num_timesteps
            trial.report(metric_value(self.last, config.metric), step=self.num_timesteps)
            trial.set_user_attr("success_rate", self.last.success_rate)
            trial.set_user_attr("mean_return", self.last.mean_return)
            trial.set_user_attr("mean_settling_s", _finite_or_none(self.last.mean_settling_s))
            trial.set_user_attr("steps", self.num_timesteps)

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_eval:
                return True
            self.evaluate()
            while self.next_eval <= self.num_timesteps:
                self.next_eval += config.eval_interval
            if trial.should_prune():
                self.pruned = True
                return False  # ends model.learn
            return True

        def _on_training_end(self) -> None:
            if not self.pruned and self.last_step != self.num_timesteps:
                self.evaluate()

    return OptunaTrialReport()


# --- the search -----------------------------------------------------------------------------

def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _rig_config(config: TuneConfig) -> RigConfig:
    from feedvib.envs.feed_drive import resolve_config

    return resolve_config(config.rig, config.surrogate)


def make_objective(config: TuneConfig, rig: RigConfig) -> Callable[[optuna.Trial], float]:
    """The Optuna objective: train the trial's settings and return its last evaluation.

    The env and model come from :mod:`feedvib.train.ppo_lstm` (``make_train_env``,
    ``make_model``), so a trial trains exactly the agent ``feedvib train`` trains, without a
    run's TensorBoard logs, checkpoints and plots (a trial is not resumed, and those would
    cost more than a small trial's training). Each trial's folder
    ``RUN/trials/<study>/<number>`` holds ``config.json`` (as a training run writes it), the
    final ``model.zip`` and its weights-only ``policy.json``.
    """
    import optuna
    import torch as th

    from feedvib.train.build import command_lead_cycles
    from feedvib.train.config import TrainConfig

    worker = f"{socket.gethostname()}:{os.getpid()}"
    n_envs = config.n_envs or TrainConfig().n_envs

    def objective(trial: optuna.Trial) -> float:
        settings = sample_hyperparameters(trial, n_envs)
        run_dir = Path(config.out_dir) / "trials" / trial.study.study_name / f"{trial.number:04d}"
        trial.set_user_attr("worker", worker)
        trial.set_user_attr("train_config", {**config.settings, **settings, "n_envs": n_envs})
        trial.set_user_attr("run_dir", str(run_dir.resolve()))
        train_config = TrainConfig(
            run_dir=str(run_dir), total_steps=config.steps_per_trial,
            rig_path=None if config.rig is None else str(config.rig),
            surrogate_path=None if config.surrogate is None else str(config.surrogate),
            seed=config.seed + trial.number, n_envs=n_envs,
            eval_every_steps=config.eval_interval, eval_episodes=config.eval_episodes,
            eval_seed=config.eval_seed, **config.settings, **settings).validate()
        th.set_num_threads(train_config.torch_threads)
        try:
            # The residual policy's plans take seconds: inside, so a Ctrl-C there is recorded.
            train_config, planner = _plan(train_config, rig)
            report = trial_callback(trial, rig, config, planner,
                                    command_lead_cycles(train_config, rig))
            model = _learn(train_config, rig, report, planner)
        except KeyboardInterrupt:
            trial.set_user_attr("fail_reason", "interrupted (Ctrl-C)")
            raise
        except CAUGHT as exc:  # the study goes on; the reason stays with the trial
            trial.set_user_attr("fail_reason", f"{type(exc).__name__}: {exc}")
            raise
        _save_trial(run_dir, model, train_config, rig)
        if report.pruned:
            raise optuna.TrialPruned(f"pruned at step {report.last_step}")
        value = metric_value(report.last, config.metric)
        if not math.isfinite(value):
            trial.set_user_attr("fail_reason", f"evaluation gave {value}")
            raise FloatingPointError(f"trial {trial.number}: evaluation gave {value}")
        return value

    return objective


def _plan(train_config: Any, rig: RigConfig) -> tuple[Any, Any]:
    """The trial's settings with ``feedforward=auto`` resolved, and their planner (a worker's
    trials share one choice: it depends only on the rig and the plan's settings)."""
    from feedvib.train.build import resolve_feedforward

    resolved, planner, _ = resolve_feedforward(train_config, rig)
    return resolved, planner


def _learn(train_config: Any, rig: RigConfig, callback: Any, planner: Any = None) -> Any:
    """A fresh model of ``train_config`` trained for its ``total_steps`` with ``callback``."""
    from feedvib.train.build import make_model, make_train_env

    env = make_train_env(train_config, rig, planner)
    try:
        model = make_model(train_config, env)
        model.learn(train_config.total_steps, callback=callback)
    finally:
        env.close()
    return model


def _save_trial(run_dir: Path, model: Any, train_config: Any, rig: RigConfig) -> None:
    """``config.json`` (the layout of a training run's), ``model.zip`` and its weights-only
    ``policy.json`` (what ``export-policy`` and ``eval`` read) of a trial."""
    from feedvib.train.build import policy_saver

    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(
            {"train": train_config.to_dict(), "rig": rig.to_dict()}, indent=2) + "\n",
            encoding="utf-8")
        model.save(run_dir / "model.zip")
    except OSError as exc:
        raise OutputError(f"cannot write the trial folder {str(run_dir)!r}: "
                          f"{exc.strerror}") from exc
    policy_saver(train_config, rig)(model, run_dir / "model.zip")


def run_study(config: TuneConfig, on_trial: Callable[[Any], None] | None = None) -> TuneResult:
    """Run ``config.n_trials`` trials into the study and write the outputs.

    :param config: the worker's settings.
    :param on_trial: called with each finished ``FrozenTrial`` (progress output).
    :raises InputError: bad settings, rig or surrogate, malformed storage URL.
    :raises DeviceError: the storage cannot be reached.
    :raises OutputError: the run folder cannot be written.
    """
    import optuna

    config.validate()
    rig = _rig_config(config)  # a bad rig or surrogate fails before anything is written
    out_dir = Path(config.out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create run folder {str(out_dir)!r}: {exc.strerror}") from exc
    storage, shown, shared = open_storage(config.storage, out_dir)
    # Optuna logs every failed trial with a traceback; feedvib reports trials itself
    # (``on_trial``, the ``fail_reason`` user attribute, trials.csv).
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    sampler_seed = secrets.randbits(32) if shared else config.seed
    sampler = optuna.samplers.TPESampler(seed=sampler_seed, n_startup_trials=5,
                                         constant_liar=True)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=3,
                                         n_warmup_steps=config.eval_interval)
    try:
        study = optuna.create_study(storage=storage, sampler=sampler, pruner=pruner,
                                    study_name=config.name, direction="maximize",
                                    load_if_exists=True)
    except ValueError as exc:  # e.g. an existing study with another direction
        raise InputError(f"study {config.name!r} in {shown}: {exc}") from exc
    if "metric" not in study.user_attrs:
        study.set_user_attr("metric", config.metric)
    elif study.user_attrs["metric"] != config.metric:
        raise InputError(f"study {config.name!r} optimises {study.user_attrs['metric']!r}, not "
                         f"{config.metric!r}; use the same --metric or another --study")
    callbacks = [lambda _study, frozen: on_trial(frozen)] if on_trial else []
    interrupted = False
    try:
        study.optimize(make_objective(config, rig), n_trials=config.n_trials,
                       callbacks=callbacks, catch=CAUGHT, gc_after_trial=True)
    except KeyboardInterrupt:
        interrupted = True  # the finished trials are in the storage; write what there is
    result = summarize_study(study, shown, config.metric, interrupted)
    result.paths = write_outputs(study, result, out_dir)
    if interrupted:
        raise KeyboardInterrupt  # after the outputs: Ctrl-C still ends the program
    return result


def summarize_study(study: optuna.Study, storage: str, metric: str,
              interrupted: bool = False) -> TuneResult:
    """Counts and the best trial of ``study``."""
    import optuna

    trials = study.get_trials(deepcopy=False)
    state = optuna.trial.TrialState
    complete = [t for t in trials if t.state == state.COMPLETE]
    best = max(complete, key=lambda t: t.value) if complete else None
    return TuneResult(
        study_name=study.study_name, storage=storage, metric=metric, n_trials=len(trials),
        n_complete=len(complete),
        n_pruned=sum(t.state == state.PRUNED for t in trials),
        n_failed=sum(t.state == state.FAIL for t in trials),
        best_trial=best.number if best else None,
        best_value=best.value if best else None,
        best_params=dict(best.params) if best else {},
        best_train_config=dict(best.user_attrs.get("train_config", {})) if best else {},
        best_run_dir=best.user_attrs.get("run_dir") if best else None,
        interrupted=interrupted,
    )


def write_outputs(study: optuna.Study, result: TuneResult, out_dir: Path) -> dict[str, str]:
    """``best_params.json``, ``trials.csv`` and ``optimization_history.png`` in ``out_dir``."""
    paths = {"best_params": out_dir / "best_params.json", "trials": out_dir / "trials.csv",
             "history_plot": out_dir / "optimization_history.png"}
    try:
        paths["best_params"].write_text(json.dumps(
            {k: v for k, v in result.to_dict().items() if k != "paths"}, indent=2) + "\n")
        study.trials_dataframe().to_csv(paths["trials"], index=False)
        plot_history(study, paths["history_plot"], result.metric)
    except OSError as exc:
        raise OutputError(f"cannot write the tuning results to {str(out_dir)!r}: "
                          f"{exc.strerror}") from exc
    # The best trial's model, when this machine ran it (another worker's folder is elsewhere).
    best_model = Path(result.best_run_dir or "/nonexistent") / "model.zip"
    if best_model.is_file():
        try:
            shutil.copyfile(best_model, out_dir / "best_model.zip")
        except OSError as exc:
            raise OutputError(f"cannot copy the best model to {str(out_dir)!r}: "
                              f"{exc.strerror}") from exc
        paths["best_model"] = out_dir / "best_model.zip"
    best_policy = best_model.with_name(POLICY_FILES[-1])
    if best_policy.is_file():
        # Written anew rather than copied: the JSON names its tensor file, whose name changes.
        paths["best_policy"] = write_policy_file(read_policy_file(best_policy),
                                                 out_dir / POLICY_FILES[0])
    return {k: str(v) for k, v in paths.items()}


def plot_history(study: optuna.Study, path: Path, metric: str) -> None:
    """Objective value per trial (pruned trials at their last report), best so far as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from matplotlib.ticker import MaxNLocator

    state = optuna.trial.TrialState
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    done = [t for t in study.get_trials(deepcopy=False) if t.state == state.COMPLETE]
    pruned = [t for t in study.get_trials(deepcopy=False)
              if t.state == state.PRUNED and t.intermediate_values]
    if done:
        numbers = [t.number for t in done]
        values = [t.value for t in done]
        order = np.argsort(numbers)
        best = np.maximum.accumulate(np.asarray(values)[order])
        ax.plot(numbers, values, "o", label="complete")
        ax.step(np.asarray(numbers)[order], best, where="post", label="best so far")
    if pruned:
        ax.plot([t.number for t in pruned],
                [t.intermediate_values[max(t.intermediate_values)] for t in pruned],
                "x", color="grey", label="pruned (last report)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("success rate" if metric == "success" else "mean episode return")
    ax.set_title(f"Optuna study {study.study_name!r}")
    if done or pruned:
        ax.legend()
    fig.savefig(path, dpi=100)
    plt.close(fig)
