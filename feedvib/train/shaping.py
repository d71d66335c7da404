"""Potential-based reward shaping for training on the sparse feed-drive reward.

The task's reward is −1 per step outside the goal and 0 inside (DESIGN.md §4). A fresh policy
commands about zero velocity and never reaches the goal by chance, so every return is
−horizon and PPO sees no gradient. Shaping with a potential Φ (Ng, Harada & Russell 1999)

    r' = r + γ·Φ(s') − Φ(s),     Φ(s) = −w_p·ln(1 + |e|/e_tol) − w_y·ln(1 + max|y|/y_tol)

rewards progress towards the target (``e`` the position error) and calming the attachment
(``y`` the last deflection samples) at every step, without changing which policy is optimal
for the discounted task. The tolerances ``e_tol`` (the smallest position tolerance) and
``y_tol`` (the vibration tolerance) set the scale, and the logarithm makes the last
millimetre count as much as the first hundred: halving the error is worth the same wherever
it happens, so the shaping keeps pulling towards the tolerance band instead of flattening out
just outside it, where a linear potential barely distinguishes 1 mm from 0.1 mm. The shaped reward is then multiplied by a constant ``scale``: returns of −150 make the critic's
gradient dwarf the actor's under PPO's global gradient-norm clipping; a scale of 0.1 keeps
both of order one (a constant scale changes no optimal policy either). The
episode statistics the env
reports (``info["episode"]``, ``is_success``, ``settling_time_s``) stay those of the unshaped
task: success and settling time are always judged on the real reward.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from feedvib.config import TaskParams
from feedvib.task import DEFLECTION_SCALE_MM, POSITION_SCALE_MM


def potential(obs: np.ndarray, task: TaskParams, position_weight: float,
              vibration_weight: float) -> np.ndarray:
    """Φ of feed-drive observations (…, 2 + history), see the module docstring.

    :param obs: observations as :func:`feedvib.task.make_observation` builds them (scaled
        position error at index 0, deflection samples at 2 … 2 + history).
    :param task: the task (tolerances, deflection history length).
    :param position_weight: w_p.
    :param vibration_weight: w_y.
    """
    obs = np.asarray(obs, dtype=np.float64)
    error_mm = np.abs(obs[..., 0]) * POSITION_SCALE_MM
    vibration_mm = np.max(np.abs(obs[..., 2:2 + task.deflection_history]),
                          axis=-1) * DEFLECTION_SCALE_MM
    return -(position_weight * np.log1p(error_mm / task.position_tol_min_mm)
             + vibration_weight * np.log1p(vibration_mm / task.vibration_tol_mm))


class PotentialShaping(VecEnvWrapper):
    """Rewards ``scale·(r + γ·Φ(s') − Φ(s))`` for a feed-drive VecEnv.

    At an episode's end ``s'`` is the terminal observation, not the next episode's first.

    :param venv: a VecEnv with feed-drive observations (not frame-stacked).
    :param gamma: the learner's discount factor.
    :param position_weight: w_p of :func:`potential`.
    :param vibration_weight: w_y of :func:`potential`.
    :param task: the task (tolerances, deflection history length).
    :param scale: factor applied to the shaped reward.
    """

    def __init__(self, venv: VecEnv, task: TaskParams, gamma: float, position_weight: float,
                 vibration_weight: float, scale: float = 1.0) -> None:
        super().__init__(venv)
        self.scale = scale
        self.task = task
        self.gamma = gamma
        self.position_weight = position_weight
        self.vibration_weight = vibration_weight
        self._last_potential = np.zeros(venv.num_envs)

    def _phi(self, obs: np.ndarray) -> np.ndarray:
        return potential(obs, self.task, self.position_weight, self.vibration_weight)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._last_potential = self._phi(obs)
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        next_obs = obs.copy()
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                next_obs[i] = terminal
        next_potential = self._phi(next_obs)
        shaped = self.scale * (rewards + self.gamma * next_potential - self._last_potential)
        # After a reset the next step starts from the new episode's first observation.
        self._last_potential = np.where(dones, self._phi(obs), next_potential)
        return obs, shaped.astype(np.float32), dones, infos
