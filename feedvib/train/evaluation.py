"""Judging a policy during training: many held-out moves at once, on the task's own reward.

All moves run as one :class:`~feedvib.envs.FeedDriveVecEnv` batch (one numpy call per step),
one whole episode per rig, with deterministic actions. Success and settling time follow
docs/design.md §7 as the env reports them at the episode's end (``is_success``: the goal holds at
the end; ``settling_time_s``: since when it has held for good).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.task import DEFLECTION_SCALE_MM, FINE_ERROR_INDEX, observation_size


@dataclass(frozen=True)
class TrainEvalResult:
    """Outcome of one evaluation over ``n_moves`` held-out moves."""

    n_moves: int
    """Moves run."""
    success_rate: float
    """Fraction of moves whose goal holds at the episode's end."""
    mean_settling_s: float
    """Mean settling time of the successful moves, s (NaN when none succeeded)."""
    median_settling_s: float
    """Median settling time over all moves, a failed move counting as never settled (inf
    when half or more failed), s."""
    mean_return: float
    """Mean undiscounted return of the task's reward (−steps outside the goal)."""
    settling_s: tuple[float, ...]
    """Settling time of every move, s (NaN where it failed)."""
    residual_mean_mm: float = float("nan")
    """Mean residual vibration (docs/design.md §7) as the observations show it: peak |measured
    deflection| at the control steps from the first step inside the position tolerance on,
    mm (moves that never arrive are left out; NaN when none arrived)."""
    final_error_abs_mean_mm: float = float("nan")
    """Mean |carriage position − target| at the episode's end over all moves, mm (NaN when
    the episodes did not report it)."""
    returns: tuple[float, ...] = ()
    """Undiscounted return of every move, in move order (the same seed, the same moves: two
    evaluations compare move by move)."""


def evaluate_policy_batch(model: Any, config: RigConfig, n_moves: int, seed: int,
                          frame_stack: int | None = None,
                          distance_grid_mm: np.ndarray | None = None,
                          nominal_share: float = 0.0, command_lead_cycles: int = 0
                          ) -> TrainEvalResult:
    """Run ``model`` deterministically on ``n_moves`` moves drawn with ``seed``.

    :param model: an SB3 model (recurrent or not); its ``predict`` is called once per step
        for the whole batch, carrying the LSTM state.
    :param config: the rig whose ``[randomize]`` ranges the plants are drawn from.
    :param n_moves: moves (and rigs) in the batch.
    :param seed: seed of the moves, plants and sensor noise (the same seed, the same moves).
    :param frame_stack: stack this many observations (for the frame-stacked baselines).
    :param distance_grid_mm: draw distances from these values only (as a residual policy's
        training does, so its plans are solved already).
    :param nominal_share: fraction of the moves on the nominal plant (as in training).
    :param command_lead_cycles: PLC cycles from a state to its command taking effect (as in
        training; a residual policy's planner must be timed for the same).
    """
    from stable_baselines3.common.vec_env import VecFrameStack

    from feedvib.envs import FeedDriveVecEnv

    env: Any = FeedDriveVecEnv(config, n_envs=n_moves, seed=seed,
                               distance_grid_mm=distance_grid_mm, nominal_share=nominal_share,
                               command_lead_cycles=command_lead_cycles)
    if frame_stack:
        env = VecFrameStack(env, frame_stack)
    obs = env.reset()
    state = None
    episode_start = np.ones(n_moves, dtype=bool)
    returns = np.zeros(n_moves)
    arrived = np.zeros(n_moves, dtype=bool)
    residual_mm = np.zeros(n_moves)
    newest = 1 + config.task.deflection_history  # the newest deflection sample's index
    for _ in range(config.task.horizon_steps):
        action, state = model.predict(obs, state=state, episode_start=episode_start,
                                      deterministic=True)
        obs, reward, dones, infos = env.step(action)
        returns += reward
        episode_start = dones
        seen = np.stack([infos[i]["terminal_observation"] if dones[i] else obs[i]
                         for i in range(n_moves)]) if dones.any() else obs
        seen = seen[:, -observation_size(config.task):]  # the newest frame if stacked
        arrived |= np.abs(seen[:, FINE_ERROR_INDEX]) <= 1.0
        residual_mm = np.where(arrived, np.maximum(residual_mm, np.abs(seen[:, newest])
                                                   * DEFLECTION_SCALE_MM), 0.0)
    # Every rig ends its episode on the same (last) step: the horizon is fixed.
    assert bool(np.all(dones)), "all evaluation episodes end together at the horizon"
    result = summarize_episodes(np.array([info["is_success"] for info in infos]),
                                np.array([info["settling_time_s"] for info in infos]), returns)
    residual = float(np.mean(residual_mm[arrived])) if arrived.any() else float("nan")
    final_error = float(np.mean([abs(info["final_error_mm"]) for info in infos]))
    return dataclasses.replace(result, residual_mean_mm=residual,
                               final_error_abs_mean_mm=final_error)


def summarize_episodes(success: np.ndarray, settling_s: np.ndarray, returns: np.ndarray
                       ) -> TrainEvalResult:
    """Condense per-move outcomes into a :class:`TrainEvalResult`."""
    success = np.asarray(success, dtype=bool)
    settling_s = np.where(success, np.asarray(settling_s, dtype=np.float64), np.nan)
    counted = np.where(success, settling_s, np.inf)
    return TrainEvalResult(
        n_moves=len(success),
        success_rate=float(success.mean()),
        mean_settling_s=float(np.mean(settling_s[success])) if success.any() else float("nan"),
        median_settling_s=float(np.median(counted)),
        mean_return=float(np.mean(returns)),
        settling_s=tuple(float(s) for s in settling_s),
        returns=tuple(float(r) for r in returns),
    )


def steps_to_success(steps: np.ndarray, success_rate: np.ndarray, level: float) -> int | None:
    """First evaluated step count at which the success rate reached ``level`` (None: never)."""
    reached = np.flatnonzero(np.asarray(success_rate) >= level)
    return int(np.asarray(steps)[reached[0]]) if len(reached) else None
