"""Where each of a batch of moves is in its plan: the residual policy's features and actions.

The training env (:class:`~feedvib.envs.feedforward.FeedforwardVecEnv`) and the deployed
policy (:class:`~feedvib.control.feedforward.FeedforwardPolicy`) share one
:class:`PlanTracker`, so both see the same features
(:data:`~feedvib.control.feedforward.FEATURE_NAMES`) for the same move, and both add the
settle regulator's command once a plan has ended (with ``settle_adapt``, at the frequency
the plan's ringing showed: :mod:`feedvib.control.frequency_match`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.frequency_match import FrequencyMatch
from feedvib.control.settle import SettleGains, SettleRegulator
from feedvib.task import (
    DEFLECTION_SCALE_MM,
    OBS_CLIP,
    deflection_window_from_observation,
    position_error_from_observation,
    position_tolerance_mm,
)


class Plans(Protocol):
    """What the tracker reads of a :class:`~feedvib.control.feedforward.MovePlanner`."""

    config: RigConfig
    settle: SettleGains | None

    def plan(self, distance_mm: float, room_mm: float | None = None) -> PlannedMoveLike: ...


class PlannedMoveLike(Protocol):
    """A :class:`~feedvib.control.feedforward.PlannedMove`'s tables."""

    commands_mm_s: np.ndarray
    sensed_deflection_mm: np.ndarray
    position_error_mm: np.ndarray
    scaled_deflection_mm: np.ndarray | None

    @property
    def n_steps(self) -> int: ...


class PlanTracker:
    """Where each of a batch of moves is in its plan; builds features and actions.

    Used by the training env and by the deployed policy alike, so both see the same
    features for the same move.

    :param planner: the plans.
    :param batch_size: moves tracked at once.
    """

    TABLES = ("commands_mm_s", "sensed_deflection_mm", "position_error_mm")
    """The :class:`PlannedMove` tables kept per move, zero-padded to one width: past its
    end a plan commands 0 and the model rests at the target (with an adaptive regulator
    also ``scaled_deflection_mm``, one row per frequency factor)."""

    def __init__(self, planner: Plans, batch_size: int) -> None:
        self.planner = planner
        self.config = planner.config
        self.batch_size = batch_size
        self.velocity_mm_s = self.config.limits.velocity_mm_s
        self.step_s = self.config.timing.control_step_s
        self.sign = np.ones(batch_size)
        self.tolerance_mm = np.ones(batch_size)
        self.regulator = None if planner.settle is None else SettleRegulator(planner.settle)
        self._settle_action = np.zeros(batch_size)
        """The regulator's command (÷ velocity limit) for the last observations seen."""
        scales = () if planner.settle is None else planner.settle.frequency_scales
        self.frequency_match = FrequencyMatch(np.array(scales), batch_size) if scales else None
        """Each move's estimate of the true frequency factor (an adaptive regulator)."""
        self.step = np.zeros(batch_size, dtype=np.int64)
        self.n_steps = np.zeros(batch_size, dtype=np.int64)
        # (B, W) tables ((B, S, W) for the factors), looked up every step with one fancy
        # index instead of a loop.
        self._tables = {name: np.zeros((batch_size, 2)) for name in self.TABLES}
        if scales:
            self._tables["scaled_deflection_mm"] = np.zeros((batch_size, len(scales), 2))
        self._rows = np.arange(batch_size)

    def start(self, observation: np.ndarray, index: np.ndarray | None = None,
              room_mm: np.ndarray | None = None) -> None:
        """Start moves from their first observations (the distance is −position error).

        :param observation: (B, obs) task observations of the tracked batch (all rows).
        :param index: rows that start a move now (all when None).
        :param room_mm: (B,) every row's room to the soft limit ahead, where known
            (:func:`room_ahead_mm`); None: the worst case.
        """
        idx = np.arange(self.batch_size) if index is None else np.asarray(index)
        distance = -position_error_from_observation(np.asarray(observation)[idx])
        rooms = [None] * len(idx) if room_mm is None else np.asarray(room_mm, float)[idx]
        plans = [self.planner.plan(float(d), None if r is None else float(r))
                 for d, r in zip(distance, rooms, strict=True)]
        # The last column stays 0: a lookup past a plan's end lands there.
        width = max([getattr(plan, name).shape[-1] + 1 for plan in plans
                     for name in self._tables], default=0)
        for name, table in self._tables.items():
            if width > table.shape[-1]:
                pad = [(0, 0)] * (table.ndim - 1) + [(0, width - table.shape[-1])]
                table = np.pad(table, pad)
                self._tables[name] = table
            table[idx] = 0.0
            for i, plan in zip(idx, plans, strict=True):
                values = getattr(plan, name)
                table[i, ..., :values.shape[-1]] = values
        if self.frequency_match is not None:
            self.frequency_match.reset(idx)
        self.n_steps[idx] = [plan.n_steps for plan in plans]
        self.sign[idx] = np.where(distance >= 0, 1.0, -1.0)
        self.tolerance_mm[idx] = position_tolerance_mm(self.config.task, distance)
        self.step[idx] = 0

    def _at(self, name: str, offset: int) -> np.ndarray:
        """Every move's value of table ``name`` at its step + ``offset`` (0 past the end):
        (B,), or (B, S) for the factors' table."""
        table = self._tables[name]
        return table[self._rows, ..., np.minimum(self.step + offset, table.shape[-1] - 1)]

    def features(self, observation: np.ndarray) -> np.ndarray:
        """(B, obs + :data:`N_FEATURES`) float32: the observations with the plan's view."""
        obs = np.asarray(observation, dtype=np.float32)
        error = position_error_from_observation(obs)
        planned_error = self.sign * self._at("position_error_mm", 0)
        extra = np.stack([
            self.sign * self._at("commands_mm_s", 0) / self.velocity_mm_s,
            self.sign * self._at("commands_mm_s", 1) / self.velocity_mm_s,
            self.sign * self._at("sensed_deflection_mm", 0) / DEFLECTION_SCALE_MM,
            (error - planned_error) / self.tolerance_mm,
            np.maximum(self.n_steps - self.step, 0) * self.step_s,
        ], axis=1)
        np.clip(extra, -OBS_CLIP, OBS_CLIP, out=extra)
        if self.regulator is not None:
            # What rings is the deflection the plan did not predict: just after its end the
            # lagging sensor still shows the braking the plan meant.
            window = deflection_window_from_observation(obs, self.config.task)
            newest = window[:, -1] - self.sign * self._at("sensed_deflection_mm", 0)
            previous = (window[:, -2] - self.sign * self._at("sensed_deflection_mm", -1)
                        if window.shape[1] > 1 else None)
            acting = self.step >= self.n_steps + self.regulator.gains.quiet_steps
            scale: np.ndarray | float = 1.0
            if self.frequency_match is not None:
                # Until the regulator acts, the axis rings as the plan alone makes it.
                predicted = self.sign[:, None] * self._at("scaled_deflection_mm", 0)
                self.frequency_match.add(window[:, -1], predicted, ~acting)
                scale = self.frequency_match.best_scale()
            command = self.regulator.command_mm_s(newest, error, previous, self.step_s, scale)
            self._settle_action = np.where(acting, command, 0.0) / self.velocity_mm_s
        return np.concatenate([obs, extra.astype(np.float32)], axis=1)

    def action(self, correction: np.ndarray) -> np.ndarray:
        """(B,) task actions: the plan's command of this step plus the correction, in [−1, 1];
        then every tracked move advances one step. Once a plan has ended, the settle
        regulator's command for the observations last passed to :meth:`features` is added
        too. NaN stays NaN (the envelope stops it)."""
        planned = self.sign * self._at("commands_mm_s", 0) / self.velocity_mm_s
        if self.regulator is not None:
            planned = planned + self._settle_action
        action = np.clip(planned + np.asarray(correction, dtype=np.float64).reshape(-1), -1, 1)
        self.step += 1
        return action
