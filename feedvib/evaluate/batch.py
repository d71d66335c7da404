"""Many simulated moves of one method at once, judged move by move (§7 of docs/design.md).

:func:`run_moves` steps one :class:`~feedvib.envs.core.FeedDriveBatch` holding every move
(its own start, target and TRUE plant) with a batched policy, records the true carriage
position, deflection and applied command at every control step, and judges each move with
:func:`feedvib.metrics.move_metrics`. It is the fast path of
:func:`feedvib.evaluate.compare.compare_methods` (one rollout per move and method) for
benchmarks over many moves and rigs: the same env physics, one numpy call per step.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.metrics import MoveMetrics, move_metrics
from feedvib.plant.params import PlantBatchParams
from feedvib.safety import rooms_ahead_mm


class PlannedCommands:
    """A batched open-loop policy that plays one given command sequence per move.

    For plans made with knowledge the observation lacks (the true plant, the absolute
    start): the physical limit of each move.

    :param commands_mm_s: one sequence per env, mm/s per control step.
    :param velocity_mm_s: the velocity limit that scales actions.
    """

    def __init__(self, commands_mm_s: Sequence[np.ndarray], velocity_mm_s: float) -> None:
        length = max((len(c) for c in commands_mm_s), default=0)
        self.table = np.zeros((len(commands_mm_s), length + 1))
        for i, c in enumerate(commands_mm_s):
            self.table[i, :len(c)] = np.asarray(c, dtype=np.float64) / velocity_mm_s
        self.step = np.zeros(len(commands_mm_s), dtype=np.int64)

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        if episode_start is not None:
            self.step[np.asarray(episode_start, dtype=bool).reshape(-1)] = 0
        k = np.minimum(self.step, self.table.shape[1] - 1)
        action = self.table[np.arange(len(k)), k]
        self.step += 1
        return action.reshape(-1, 1).astype(np.float32), state


def run_moves(policy: Any, truth: RigConfig, start_mm: np.ndarray, target_mm: np.ndarray,
              params: PlantBatchParams, seed: int = 0, command_lead_cycles: int = 0
              ) -> list[MoveMetrics]:
    """Run ``policy`` deterministically on every move for the task's horizon.

    :param policy: SB3's ``predict`` contract on a batch (trained agents, the baselines of
        :mod:`feedvib.control.policies`, :class:`PlannedCommands`, a residual policy).
    :param truth: the simulated rig (sensors, limits, task); its plant is ``params``.
    :param start_mm: (B,) start positions.
    :param target_mm: (B,) targets.
    :param params: (B rigs) the TRUE plant of every move.
    :param seed: seed of the sensor noise.
    :param command_lead_cycles: PLC cycles from a state to its command taking effect, as on a
        PLC with the command cycle (``truth.timing.command_lead_cycles``; 0: at once). A
        policy with ``set_command_lead`` (a residual policy) is told, as ``feedvib eval``'s
        runner tells it. A policy with ``set_move_rooms`` (one that plans) is told the room
        to the soft limit ahead of each move, as the runner tells it.
    """
    from feedvib.envs.core import FeedDriveBatch

    n = len(start_mm)
    rng = np.random.default_rng(seed)
    batch = FeedDriveBatch(truth, n, randomize=False, command_lead_cycles=command_lead_cycles)
    set_lead = getattr(policy, "set_command_lead", None)
    if command_lead_cycles and set_lead is not None:
        set_lead(command_lead_cycles)
    set_rooms = getattr(policy, "set_move_rooms", None)
    if callable(set_rooms):  # where each move starts, as the runner tells it
        set_rooms(rooms_ahead_mm(truth.limits, start_mm, target_mm))
    obs = batch.reset(rng, start_mm=np.asarray(start_mm, float),
                      target_mm=np.asarray(target_mm, float), params=params)
    horizon = truth.task.horizon_steps
    position = np.empty((horizon + 1, n))
    deflection = np.empty((horizon + 1, n))
    commands = np.empty((horizon, n))
    position[0], deflection[0] = batch.plant.position_mm, batch.plant.deflection_mm
    state = None
    episode_start = np.ones(n, dtype=bool)
    for k in range(horizon):
        action, state = policy.predict(obs, state=state, episode_start=episode_start,
                                       deterministic=True)
        result = batch.step(np.asarray(action, dtype=np.float64).reshape(n), rng)
        obs = result.observation
        episode_start = np.zeros(n, dtype=bool)
        position[k + 1], deflection[k + 1] = batch.plant.position_mm, batch.plant.deflection_mm
        commands[k] = result.command_mm_s
    time_s = np.arange(horizon + 1) * truth.timing.control_step_s
    return [move_metrics(time_s, position[:, i], deflection[:, i], float(start_mm[i]),
                         float(target_mm[i]), truth.task, commands[:, i]) for i in range(n)]
