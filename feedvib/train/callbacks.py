"""SB3 callbacks of a training run: statistics, periodic evaluation, checkpoints, progress.

Each callback does one thing and writes into the run folder:

* :class:`TrainingStats` → ``training.csv`` (episode reward, deflection, velocity commands,
  entropy loss over steps: the curves of the paper's Figure 4),
* :class:`PeriodicEval` → ``eval.csv`` and ``best_model.zip`` (with ``best_policy.json`` and
  ``best_returns.json``),
* :class:`Checkpoints` → ``checkpoints/step_<N>.zip`` (resumable),
* :class:`ProgressHook` → steps, steps/s and the latest success rate and settling time as
  dicts, for a progress display (the CLI's bar),
* :class:`ExplorationSchedule` → caps the Gaussian policy's standard deviation over training,
* :class:`ShapingSchedule` → fades the reward shaping out, leaving the task's own reward.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.task import DEFLECTION_SCALE_MM, LATEST_DEFLECTION_INDEX
from feedvib.train.config import BEST_BY
from feedvib.train.evaluation import TrainEvalResult, evaluate_policy_batch

EVAL_FIELDS = ("steps", "success_rate", "mean_settling_s", "median_settling_s", "mean_return",
               "final_error_abs_mean_mm", "wall_s")
BEST_RETURNS_FILE = "best_returns.json"
"""Per-move returns of the evaluation ``best_model.zip`` was saved at (and its step count)."""
TRAINING_FIELDS = ("steps", "episode_reward", "mean_abs_deflection_mm", "max_abs_deflection_mm",
                   "mean_abs_command_mm_s", "entropy_loss")


def _append_row(path: Path, fields: tuple[str, ...], row: dict[str, Any]) -> None:
    """Append one CSV row, writing the header when the file is new.

    An existing file keeps its own header (a run resumed from an older version of feedvib
    goes on with the columns it has), so the rows stay aligned with it.
    """
    new = not path.exists()
    if not new:
        with path.open(newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), None)
        fields = tuple(header) if header else fields
        new = not header
    with path.open("a", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerow({k: row.get(k, "") for k in fields})


def _read_best_returns(path: Path) -> tuple[int, np.ndarray] | None:
    """The step count and per-move returns in ``best_returns.json`` (None: no such file)."""
    if not path.is_file():
        return None
    kept = json.loads(path.read_text(encoding="utf-8"))
    return int(kept["steps"]), np.asarray(kept["returns"], dtype=np.float64)


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """A CSV written by these callbacks as columns of floats (empty when missing)."""
    if not path.exists():
        return {}
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r[k] not in ("", "None") else math.nan for r in rows])
            for k in rows[0]}


class TrainingStats(BaseCallback):
    """Aggregates what the agent does over windows of ``every_steps`` env steps.

    Deflection is the latest measured sample (:data:`~feedvib.task.LATEST_DEFLECTION_INDEX`
    of the observation, also of a frame-stacked one's last frame); the command is the clipped action times the velocity limit; the
    entropy loss is the learner's latest ``train/entropy_loss`` (NaN for algorithms that do
    not log one).

    :param path: ``training.csv``.
    :param every_steps: window length, env steps.
    :param velocity_limit_mm_s: action scale.
    """

    def __init__(self, path: Path, every_steps: int, velocity_limit_mm_s: float) -> None:
        super().__init__()
        self.path = path
        self.every_steps = every_steps
        self.velocity_limit_mm_s = velocity_limit_mm_s
        self._reset_window()
        self._next_row = 0

    def _reset_window(self) -> None:
        self._abs_deflection: list[float] = []
        self._max_deflection = 0.0
        self._abs_command: list[float] = []
        self._returns: list[float] = []

    def _on_training_start(self) -> None:
        self._next_row = self.num_timesteps + self.every_steps

    def _on_step(self) -> bool:
        obs = np.asarray(self.locals["new_obs"])
        deflection = np.abs(obs[..., LATEST_DEFLECTION_INDEX]) * DEFLECTION_SCALE_MM
        self._abs_deflection.append(float(deflection.mean()))
        self._max_deflection = max(self._max_deflection, float(deflection.max()))
        actions = np.clip(np.asarray(self.locals["actions"], dtype=np.float64), -1.0, 1.0)
        self._abs_command.append(float(np.abs(actions).mean()) * self.velocity_limit_mm_s)
        for info in self.locals["infos"]:
            if "episode" in info:
                self._returns.append(float(info["episode"]["r"]))
        if self.num_timesteps >= self._next_row:
            self._write_row()
        return True

    def _write_row(self) -> None:
        entropy = self.model.logger.name_to_value.get("train/entropy_loss", math.nan)
        _append_row(self.path, TRAINING_FIELDS, {
            "steps": self.num_timesteps,
            "episode_reward": float(np.mean(self._returns)) if self._returns else math.nan,
            "mean_abs_deflection_mm": float(np.mean(self._abs_deflection)),
            "max_abs_deflection_mm": self._max_deflection,
            "mean_abs_command_mm_s": float(np.mean(self._abs_command)),
            "entropy_loss": float(entropy),
        })
        self._reset_window()
        self._next_row = self.num_timesteps + self.every_steps


class PeriodicEval(BaseCallback):
    """Evaluates on held-out moves every ``every_steps``; keeps the best model.

    Better means, with ``best_by="return"`` (default), a higher success rate up to
    ``success_floor``, then a mean |final position error| within ``final_error_bound_mm``, then
    a higher mean return of the task's reward (−1 per step outside the goal: the time to
    settle, a failed move counting the whole horizon); with ``best_by="success"``, a higher
    success rate, ties broken by a shorter mean settling time.

    Where only the return ranks two evaluations (success at the floor or equal, precision
    equal), the later one replaces the kept one only if its gain is clear of the moves' noise:
    the mean of the per-move return gains (the same moves, so paired) at least
    ``min_gain_z`` standard errors above 0. Why: a residual policy's first evaluation is its
    plan, and networks that beat it by a few hundredths of a step were deployed. On family
    axis 43 (0.06 steps, 1.75 standard errors) that network settled within 1 % of its plan on
    the true plant, nominal and ±20 % off, and stopped 0.022 mm from the target where the
    plan stops 0.001 mm.

    :param run_dir: the run folder (``eval.csv``, ``best_model.zip``).
    :param config: the rig the moves are drawn on.
    :param every_steps: evaluation interval, env steps.
    :param n_moves: held-out moves per evaluation.
    :param seed: seed of the held-out moves.
    :param frame_stack: frames to stack for non-recurrent models (None: recurrent).
    :param deployable: ``(model, n_envs) -> policy`` that runs the moves (e.g. the plan plus
        the model's correction); None: the model itself.
    :param distance_grid_mm: draw the moves' distances from these values (as training does).
    :param nominal_share: fraction of the moves on the nominal plant (as training has).
    :param best_by: ``return`` or ``success``, see above.
    :param success_floor: with ``return``: the success rate from which precision and return rank.
    :param final_error_bound_mm: with ``return``: an evaluation whose moves stop further from
        their targets than this on average ranks below every one that stops closer.
    :param save_policy: ``save_policy(model, model_path)`` after each save of
        ``best_model.zip``: writes its weights-only file (``best_policy.json``), what
        deployment reads.
    :param min_gain_z: with ``return``: standard errors by which a gain in return alone must
        clear 0 (0: any gain).
    :param command_lead_cycles: PLC cycles from a state to its command taking effect (as
        training has them).
    """

    def __init__(self, run_dir: Path, config: RigConfig, every_steps: int, n_moves: int,
                 seed: int, frame_stack: int | None = None,
                 deployable: Callable[[Any, int], Any] | None = None,
                 distance_grid_mm: np.ndarray | None = None,
                 save_policy: Callable[[Any, Path], Any] | None = None,
                 nominal_share: float = 0.0, best_by: str = "return",
                 success_floor: float = 0.98, final_error_bound_mm: float = math.inf,
                 min_gain_z: float = 0.0, command_lead_cycles: int = 0) -> None:
        super().__init__()
        if best_by not in BEST_BY:
            raise ConfigError(f"best_by must be one of {', '.join(BEST_BY)}, got {best_by!r}")
        self.best_by = best_by
        self.success_floor = success_floor
        self.final_error_bound_mm = final_error_bound_mm
        self.nominal_share = nominal_share
        self.deployable = deployable
        self.distance_grid_mm = distance_grid_mm
        self.save_policy = save_policy
        self.run_dir = run_dir
        self.config = config
        self.every_steps = every_steps
        self.n_moves = n_moves
        self.seed = seed
        self.frame_stack = frame_stack
        self.last: TrainEvalResult | None = None
        self.last_steps = -1
        self.min_gain_z = min_gain_z
        self.command_lead_cycles = command_lead_cycles
        self.best_key: tuple[float, ...] = (-math.inf, -math.inf, -math.inf)
        # The kept evaluation's per-move returns (best_returns.json), to judge a gain by.
        self.best_returns: np.ndarray | None = None
        self.best_steps: int | None = None
        """Env steps of the evaluation ``best_model.zip`` is from (None: none yet, or an
        older run resumed)."""
        self._next_eval = 0
        self._start = time.perf_counter()
        previous = read_csv(run_dir / "eval.csv")
        if previous:
            # On resume the best so far is the kept row (best_returns.json names its step
            # count), else (an older run) the best of the rows already written.
            final_error = previous.get("final_error_abs_mean_mm",
                                       np.full(len(previous["steps"]), math.nan))
            keys = [self._key(*row) for row in
                    zip(previous["success_rate"], previous["mean_settling_s"],
                        previous["mean_return"], final_error, strict=True)]
            self.best_key = max(keys)
            kept = _read_best_returns(run_dir / BEST_RETURNS_FILE)
            rows = [] if kept is None else np.flatnonzero(previous["steps"] == kept[0])
            if len(rows):
                self.best_key, self.best_returns = keys[int(rows[-1])], kept[1]
                self.best_steps = kept[0]

    def _on_training_start(self) -> None:
        if self.deployable is not None and self.num_timesteps == 0:
            # A residual policy starts at its plan: judge that too, so that the best model
            # is never worse than the plan alone on the validation moves.
            self.evaluate()
        self._next_eval = self.num_timesteps + self.every_steps

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next_eval:
            self.evaluate()
            self._next_eval = self.num_timesteps + self.every_steps
        return True

    def evaluate(self) -> TrainEvalResult:
        """Evaluate now, log the row, save ``best_model.zip`` when it is the best so far."""
        policy = self.model if self.deployable is None else \
            self.deployable(self.model, self.n_moves)
        result = evaluate_policy_batch(policy, self.config, self.n_moves, self.seed,
                                       self.frame_stack, self.distance_grid_mm,
                                       self.nominal_share, self.command_lead_cycles)
        self.last, self.last_steps = result, self.num_timesteps
        _append_row(self.run_dir / "eval.csv", EVAL_FIELDS, {
            "steps": self.num_timesteps, "success_rate": result.success_rate,
            "mean_settling_s": result.mean_settling_s,
            "median_settling_s": result.median_settling_s, "mean_return": result.mean_return,
            "final_error_abs_mean_mm": round(result.final_error_abs_mean_mm, 4),
            "wall_s": round(time.perf_counter() - self._start, 2)})
        self.logger.record("eval/success_rate", result.success_rate)
        self.logger.record("eval/mean_settling_s", result.mean_settling_s)
        self.logger.record("eval/mean_return", result.mean_return)
        self.logger.record("eval/final_error_abs_mean_mm", result.final_error_abs_mean_mm)
        key = self._key(result.success_rate, result.mean_settling_s, result.mean_return,
                        result.final_error_abs_mean_mm)
        if key > self.best_key and self._clear_gain(key, result.returns):
            self.best_key = key
            self.best_returns = np.asarray(result.returns)
            self.best_steps = self.num_timesteps
            self.model.save(self.run_dir / "best_model.zip")
            if self.save_policy is not None:
                self.save_policy(self.model, self.run_dir / "best_model.zip")
            (self.run_dir / BEST_RETURNS_FILE).write_text(json.dumps(
                {"steps": self.num_timesteps, "returns": list(result.returns)}),
                encoding="utf-8")
        return result

    def _clear_gain(self, key: tuple[float, ...], returns: tuple[float, ...]) -> bool:
        """Whether an evaluation that ranks above the kept one does so by more than noise.

        Only a ranking by return alone is tested (see the class docstring); with no per-move
        returns to compare (an older run resumed, a different number of moves) any gain counts.
        """
        if (self.best_by != "return" or key[:-1] != self.best_key[:-1]
                or self.best_returns is None or len(returns) != len(self.best_returns)
                or len(returns) < 2):
            return True
        gain = np.asarray(returns) - self.best_returns
        standard_error = float(np.std(gain, ddof=1)) / math.sqrt(len(gain))
        return float(np.mean(gain)) > self.min_gain_z * standard_error


    def _key(self, success_rate: float, mean_settling_s: float, mean_return: float,
             final_error_mm: float = math.nan) -> tuple[float, ...]:
        """The ordering of evaluations (larger is better), see the class docstring.

        An unknown final error (a row from an older eval.csv) counts as within the bound.
        """
        settle = mean_settling_s if math.isfinite(mean_settling_s) else math.inf
        if self.best_by == "return":
            precise = not final_error_mm > self.final_error_bound_mm
            return (min(success_rate, self.success_floor), float(precise), mean_return)
        return (success_rate, -settle, 0.0)


class ExplorationSchedule(BaseCallback):
    """Caps the policy's log standard deviation, lowering the cap linearly over training.

    Why: the goal needs the attachment calm to 0.05 mm, and a velocity command that jitters
    by more than a few mm/s from step to step excites more than that. With PPO's own slowly
    shrinking noise the stochastic training policy then never reaches the goal, the task's
    reward is −1 everywhere, and the (policy-invariant) shaping alone cannot hold the
    deterministic policy at the target. Lowering the noise cap lets the training episodes
    reach the goal, so the real reward takes over. The cap is applied before each rollout,
    so the rollout's log-probabilities are those of the capped policy.

    :param start: cap at step 0 (log σ, σ in units of the full action range).
    :param final: cap from ``anneal_steps`` on.
    :param anneal_steps: env steps over which the cap falls linearly.
    """

    def __init__(self, start: float, final: float, anneal_steps: int) -> None:
        super().__init__()
        self.start, self.final, self.anneal_steps = start, final, anneal_steps

    def cap(self, steps: int) -> float:
        """The log-σ cap after ``steps`` env steps."""
        frac = min(1.0, steps / self.anneal_steps)
        return self.start + (self.final - self.start) * frac

    def _on_rollout_start(self) -> None:
        import torch as th

        with th.no_grad():
            self.model.policy.log_std.clamp_(max=self.cap(self.num_timesteps))

    def _on_step(self) -> bool:
        return True


class ShapingSchedule(BaseCallback):
    """Fades the potential shaping of the training env out: weight 1 → 0, linearly.

    Why: the shaping (:mod:`feedvib.train.shaping`) makes the goal findable but its dense
    cost rewards gentle, creeping approaches; with the weight at 0 the learner optimises the
    task's own return, the steps spent outside the goal. The weight is set before each
    rollout, so a rollout is scored with one reward throughout.

    :param start_steps: env steps at which the fade begins (weight 1 before).
    :param fade_steps: env steps over which the weight falls to 0.
    """

    def __init__(self, start_steps: int, fade_steps: int) -> None:
        super().__init__()
        self.start_steps, self.fade_steps = start_steps, max(1, fade_steps)

    def weight(self, steps: int) -> float:
        """The shaping weight after ``steps`` env steps."""
        return float(min(1.0, max(0.0, 1.0 - (steps - self.start_steps) / self.fade_steps)))

    def _on_rollout_start(self) -> None:
        from feedvib.train.shaping import PotentialShaping

        env = self.training_env
        # The shaping sits under the frame stacking of the baselines, if any.
        while env is not None and not isinstance(env, PotentialShaping):
            env = getattr(env, "venv", None)
        if env is not None:
            env.weight = self.weight(self.model.num_timesteps)
            self.logger.record("train/shaping_weight", env.weight)

    def _on_step(self) -> bool:
        return True


def checkpoint_path(run_dir: Path, steps: int) -> Path:
    """Where the checkpoint after ``steps`` env steps lives."""
    return run_dir / "checkpoints" / f"step_{steps:010d}.zip"


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the most steps in a run folder (None when there is none)."""
    found = sorted((run_dir / "checkpoints").glob("step_*.zip"))
    return found[-1] if found else None


class Checkpoints(BaseCallback):
    """Saves a resumable checkpoint every ``every_steps`` env steps.

    :param run_dir: the run folder (``checkpoints/``).
    :param every_steps: interval, env steps.
    """

    def __init__(self, run_dir: Path, every_steps: int) -> None:
        super().__init__()
        self.run_dir = run_dir
        self.every_steps = every_steps
        self._next = 0

    def _on_training_start(self) -> None:
        self._next = self.num_timesteps + self.every_steps

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self.save()
            self._next = self.num_timesteps + self.every_steps
        return True

    def save(self) -> Path:
        """Save a checkpoint now; return its path."""
        path = checkpoint_path(self.run_dir, self.num_timesteps)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.model.save(path)
        return path


class ProgressHook(BaseCallback):
    """Progress of the run as plain dicts, for a display outside the library (the CLI's bar).

    ``on_progress`` gets ``{"event", "steps", "total_steps", "steps_per_s", "success_rate",
    "mean_settling_s"}`` with ``event`` "start" (once), "step" (every 1 % of the run) and "end";
    the last two are the latest periodic evaluation's (None before the first).

    :param total_steps: the run's target step count.
    :param evaluator: the :class:`PeriodicEval` whose last result is reported.
    :param on_progress: called with each dict.
    """

    def __init__(self, total_steps: int, evaluator: PeriodicEval,
                 on_progress: Callable[[dict[str, Any]], None]) -> None:
        super().__init__()
        self.total_steps = total_steps
        self.evaluator = evaluator
        self.on_progress = on_progress

    def _report(self, event: str) -> None:
        last = self.evaluator.last
        rate = (self.num_timesteps - self._n0) / max(time.perf_counter() - self._t0, 1e-9)
        self.on_progress({"event": event, "steps": self.num_timesteps,
                          "total_steps": self.total_steps, "steps_per_s": rate,
                          "success_rate": None if last is None else last.success_rate,
                          "mean_settling_s": None if last is None else last.mean_settling_s})

    def _on_training_start(self) -> None:
        self._t0, self._n0 = time.perf_counter(), self.num_timesteps
        self._report("start")

    def _on_step(self) -> bool:
        # Redrawing every step would cost more than a step; every 1 % is plenty.
        if self.n_calls % max(1, self.total_steps // (100 * self.training_env.num_envs)):
            return True
        self._report("step")
        return True

    def _on_training_end(self) -> None:
        self._report("end")
