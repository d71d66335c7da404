"""The vibration-compensation task for a batch of rigs, without any RL framework around it.

:class:`FeedDriveBatch` owns the plant, the deflection sensor and the per-rig episode state
(start, target, deflection history, step count) and advances all rigs in one numpy call. The
Gymnasium env (one rig) and the SB3 VecEnv (many rigs) are thin wrappers around it, so both
step the same physics in the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION
from feedvib.plant.params import PlantBatchParams, nominal_params, sample_params
from feedvib.plant.sensors import FrameSensor, quantize_position
from feedvib.safety import Braking, clamp_velocity, clamp_velocity_one
from feedvib.task import (
    goal_holds,
    make_observation,
    make_observation_one,
    position_tolerance_mm,
)


@dataclass
class StepResult:
    """What one step of the batch produced (arrays of length B)."""

    observation: np.ndarray
    """(B, obs_dim) float32 observations."""
    reward: np.ndarray
    """(B,) float32: 0 where the goal holds, −1 elsewhere."""
    goal: np.ndarray
    """(B,) bool: the goal holds after this step."""
    truncated: np.ndarray
    """(B,) bool: the horizon is reached."""
    command_mm_s: np.ndarray
    """(B,) the command actually applied (after the safety envelope)."""


class FeedDriveBatch:
    """A batch of feed-drive episodes sharing one rig description.

    :param config: the rig (nominal plant, sensors, limits, task, randomisation ranges).
    :param batch_size: number of rigs.
    :param randomize: draw plant parameters per episode within ``config.randomize``; when
        False every episode uses the nominal plant.
    :param distance_grid_mm: draw move distances from these values only (each drawn distance
        goes to the nearest); None: any distance in the task's range. A residual policy's
        training uses a grid so that it plans each distance once.
    :param nominal_share: see :attr:`nominal_share`.
    :param command_lead_cycles: PLC cycles from the state an action answers to the cycle the
        drive takes it up; the step's first cycles still run the last command. 0 (training):
        at once. A PLC with the command cycle takes ``timing.command_lead_cycles`` (half a
        step, docs/design.md §4 "The command lead"), and a feedback loop judged without that
        delay is judged too stable.
    """

    def __init__(self, config: RigConfig, batch_size: int = 1, randomize: bool = True,
                 distance_grid_mm: np.ndarray | None = None, nominal_share: float = 0.0,
                 command_lead_cycles: int = 0) -> None:
        k = config.timing.cycles_per_step
        if not 0 <= command_lead_cycles < k:
            raise ConfigError(f"command_lead_cycles must be in [0, {k}) PLC cycles, got "
                              f"{command_lead_cycles}")
        self.command_lead_cycles = int(command_lead_cycles)
        # With a lead the plant steps in sub-steps of the lead's and the step's common
        # divisor: the first ones hold the last command, the rest the new one.
        self._sub_cycles = math.gcd(k, self.command_lead_cycles) if command_lead_cycles else k
        self.config = config
        self.nominal_share = nominal_share
        """With ``randomize``: this fraction of the episodes (drawn per episode) runs the
        nominal plant instead of a randomised one."""
        self.distance_grid_mm = (None if distance_grid_mm is None
                                 else np.sort(np.abs(np.asarray(distance_grid_mm, float))))
        self.batch_size = batch_size
        self.randomize = randomize
        self.task = config.task
        self.velocity_limit_mm_s = config.limits.velocity_mm_s
        self.dt_s = config.timing.control_step_s
        self.plant = BatchPlant.from_config(config, nominal_params(config, batch_size),
                                            cycles_per_step=self._sub_cycles)
        self.sensor = FrameSensor(config.sensors, config.timing.plc_cycle_s,
                                  config.timing.cycles_per_step, batch_size)
        self.start_mm = np.zeros(batch_size)
        self.target_mm = np.zeros(batch_size)
        self.history_mm = np.zeros((batch_size, config.task.deflection_history))
        self.tolerance_mm = np.ones(batch_size)
        """Position tolerance of every rig's move (the goal's, and the fine error's scale)."""
        self.last_command_mm_s = np.zeros(batch_size)
        """Command applied during every rig's last step (0 after a reset); observed."""
        self.steps = np.zeros(batch_size, dtype=np.int64)
        self.last_unsettled_step = np.zeros(batch_size, dtype=np.int64)
        self.episode_return = np.zeros(batch_size)
        self.state_one: list[float] = []
        axis, task = config.axis, config.task
        # What step_one reads every step, looked up once.
        self.braking = Braking.of_axis(axis, self.dt_s)
        """The safety envelope's view of the rig file's drive."""
        self._constants_one = (
            config.limits, self.braking,
            self.velocity_limit_mm_s, config.sensors.encoder_resolution_mm,
            task.position_tol_frac, task.position_tol_min_mm, task.vibration_tol_mm,
            task.horizon_steps)
        """Rig 0's plant state after the last :meth:`step_one`, as floats."""

    # --- episodes -------------------------------------------------------------------------

    def sample_move(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Random start and target positions inside the soft limits, ``min_move ≤ |d| ≤ max``."""
        lim, task = self.config.limits, self.task
        margin = 1.0
        lo, hi = lim.soft_min_mm + margin, lim.soft_max_mm - margin
        longest = min(task.max_move_mm, hi - lo)
        distance = rng.uniform(min(task.min_move_mm, longest), longest, size=n)
        if self.distance_grid_mm is not None:
            grid = self.distance_grid_mm
            nearest = np.abs(grid[None, :] - distance[:, None]).argmin(axis=1)
            distance = np.minimum(grid[nearest], longest)
        start = rng.uniform(lo, hi, size=n)
        up = rng.random(n) < 0.5
        # Go the other way where the drawn direction leaves no room for the distance.
        up = np.where(start + distance > hi, False, np.where(start - distance < lo, True, up))
        target = np.where(up, start + distance, start - distance)
        # Both directions too short (start near the middle of a short stroke): move the start.
        start = np.where(target > hi, hi - distance, np.where(target < lo, lo + distance, start))
        target = np.clip(target, lo, hi)
        return start, target

    def reset(self, rng: np.random.Generator, index: np.ndarray | None = None,
              start_mm: np.ndarray | None = None, target_mm: np.ndarray | None = None,
              params: PlantBatchParams | None = None) -> np.ndarray:
        """Start new episodes for rigs ``index`` (all when None); return their observations.

        :param rng: the random source (the env's ``np_random``).
        :param start_mm: start positions (drawn when None).
        :param target_mm: targets (drawn when None).
        :param params: plant parameters for these rigs (drawn or nominal when None).
        """
        idx = np.arange(self.batch_size) if index is None else np.asarray(index)
        n = len(idx)
        if params is None:
            params = (sample_params(self.config, rng, n) if self.randomize
                      else nominal_params(self.config, n))
            if self.randomize and self.nominal_share > 0:
                params = _with_nominal(params, nominal_params(self.config, n),
                                       rng.random(n) < self.nominal_share)
        if params.n_modes < self.plant.n_modes:
            params = _pad_modes(params, self.plant.n_modes)
        if index is None:
            self.plant.set_params(params)
        else:
            self.plant.set_params(params, idx)
        if start_mm is None or target_mm is None:
            s, t = self.sample_move(rng, n)
            start_mm = s if start_mm is None else np.broadcast_to(start_mm, (n,))
            target_mm = t if target_mm is None else np.broadcast_to(target_mm, (n,))
        self.start_mm[idx] = start_mm
        self.target_mm[idx] = target_mm
        self.plant.reset(self.start_mm[idx], None if index is None else idx)
        if index is None:
            self.sensor.reset()
        else:
            self.sensor.reset(idx)
        self.history_mm[idx] = 0.0
        self.tolerance_mm[idx] = position_tolerance_mm(
            self.task, self.target_mm[idx] - self.start_mm[idx])
        self.last_command_mm_s[idx] = 0.0
        self.steps[idx] = 0
        self.last_unsettled_step[idx] = 0
        self.episode_return[idx] = 0.0
        return self.observe()[idx]

    # --- stepping -------------------------------------------------------------------------

    def command_from_action(self, action: np.ndarray) -> np.ndarray:
        """Map actions in [−1, 1] to safe velocity commands (mm/s)."""
        # The envelope clips to the velocity limit; NaN stays NaN and becomes a stop there.
        request = np.asarray(action, dtype=np.float64).reshape(self.batch_size) * \
            self.velocity_limit_mm_s
        return clamp_velocity(request, self.plant.position_mm, self.config.limits, self.braking,
                              self.plant.velocity_mm_s, self.plant.loop_acceleration_mm_s2)

    def step(self, action: np.ndarray, rng: np.random.Generator) -> StepResult:
        """Apply one action per rig for one control step."""
        command = self.command_from_action(action)
        cycles = self.sensor.request()
        if self.command_lead_cycles:
            samples = self._step_with_lead(command, cycles)
        else:
            samples = self.plant.step(command, cycles)
        measured = self.sensor.push(samples[:, :, 2], rng)
        self.history_mm[:, :-1] = self.history_mm[:, 1:]
        self.history_mm[:, -1] = measured
        self.steps += 1
        self.last_command_mm_s[:] = command
        error = self.measured_position_mm - self.target_mm
        goal = goal_holds(self.task, error, self.history_mm, self.target_mm - self.start_mm)
        self.last_unsettled_step = np.where(goal, self.last_unsettled_step, self.steps)
        reward = np.where(goal, 0.0, -1.0).astype(np.float32)
        self.episode_return += reward
        truncated = self.steps >= self.task.horizon_steps
        return StepResult(self._observation(error), reward, goal, truncated, command)

    def _step_with_lead(self, command: np.ndarray, cycles: np.ndarray) -> np.ndarray:
        """One control step in sub-steps: the last command until the lead has passed, then
        ``command``; the outputs at ``cycles`` (0…K of the step), in order."""
        g = self._sub_cycles
        held = self.command_lead_cycles // g
        parts = []
        for j in range(self.config.timing.cycles_per_step // g):
            # Cycle 0 (an episode's first sample) belongs to the first sub-step.
            inside = cycles[(cycles > j * g) & (cycles <= (j + 1) * g) | (cycles == 0) & (j == 0)]
            out = self.plant.step(self.last_command_mm_s if j < held else command,
                                  inside - j * g if len(inside) else None)
            if len(inside):
                parts.append(out)
        return np.concatenate(parts, axis=1) if parts else np.zeros((self.batch_size, 0, 3))

    def step_one(self, action: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, float, bool, bool, float]:
        """:meth:`step` for a batch of one rig in scalar arithmetic (same results, tested).

        :returns: observation (obs_dim,), reward, goal, truncated, applied command (mm/s).
        :raises ConfigError: the batch has a command lead (only :meth:`step` plays it).
        """
        if self.command_lead_cycles:
            raise ConfigError("step_one plays no command lead; use step")
        plant = self.plant
        state = plant.state
        (limits, braking, v_limit, resolution, tol_frac, tol_min, vibration_tol,
         horizon) = self._constants_one
        command = clamp_velocity_one(float(action) * v_limit, state.item(0), limits, braking,
                                     state.item(1),
                                     state.item(-1) if plant.second_order else 0.0)
        cycles = self.sensor.request()
        end, deflection = plant.advance_one(command, cycles, OUT_DEFLECTION)
        measured = self.sensor.push_one(deflection, rng)
        history = self.history_mm[0].tolist()
        del history[0]
        history.append(measured)
        self.history_mm[0] = history
        steps = self.steps.item(0) + 1
        self.steps[0] = steps
        target = self.target_mm.item(0)
        position, velocity = end[0], end[1]
        error = round(position / resolution) * resolution - target
        tolerance = self.tolerance_mm.item(0)
        goal = abs(error) <= tolerance and max(map(abs, history)) <= vibration_tol
        if not goal:
            self.last_unsettled_step[0] = steps
        reward = 0.0 if goal else -1.0
        self.episode_return[0] += reward
        truncated = steps >= horizon
        self.state_one = end
        self.last_command_mm_s[0] = command
        return (make_observation_one(error, velocity, history, v_limit, tolerance, command),
                reward, goal, truncated, command)

    # --- views ----------------------------------------------------------------------------

    @property
    def measured_position_mm(self) -> np.ndarray:
        """Encoder reading of every rig."""
        return quantize_position(self.plant.position_mm,
                                 self.config.sensors.encoder_resolution_mm)

    def observe(self) -> np.ndarray:
        """Observations of all rigs now."""
        return self._observation(self.measured_position_mm - self.target_mm)

    def _observation(self, error_mm: np.ndarray) -> np.ndarray:
        return make_observation(error_mm, self.plant.velocity_mm_s, self.history_mm,
                                self.velocity_limit_mm_s, self.tolerance_mm,
                                self.last_command_mm_s)

    def settling_time_s(self) -> np.ndarray:
        """Time until the goal held for good, for episodes whose goal holds now (else NaN)."""
        settled = self.last_unsettled_step < self.steps
        return np.where(settled, self.last_unsettled_step * self.dt_s, np.nan)


def _with_nominal(params: PlantBatchParams, nominal: PlantBatchParams, mask: np.ndarray
                  ) -> PlantBatchParams:
    """``params`` with the rigs where ``mask`` holds replaced by ``nominal``'s."""
    pick = lambda a, b: np.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
    return PlantBatchParams(**{name: pick(getattr(params, name), getattr(nominal, name))
                               for name in params.__dataclass_fields__})


def _pad_modes(params: PlantBatchParams, n_modes: int) -> PlantBatchParams:
    """Add zero-gain mode slots so that ``params`` fits a plant with ``n_modes`` slots."""
    extra = n_modes - params.n_modes
    pad = lambda a, value: np.concatenate(  # noqa: E731
        [a, np.full((a.shape[0], extra), value)], axis=1)
    return PlantBatchParams(
        tau_v_s=params.tau_v_s, accel_limit_mm_s2=params.accel_limit_mm_s2,
        coulomb_mm_s2=params.coulomb_mm_s2, viscous_1_s=params.viscous_1_s,
        freq_hz=pad(params.freq_hz, 1.0), damping=pad(params.damping, 0.05),
        gain=pad(params.gain, 0.0), tau_accel_s=params.tau_accel_s)
