"""The residual policy's training env: a feed-drive VecEnv driven around its planned move.

:class:`FeedforwardVecEnv` wraps any VecEnv with the task's observations and actions (the
plain :class:`~feedvib.envs.FeedDriveVecEnv`, or one with a reward shaping around it). At each
episode's start it looks up the time-optimal plan of the move on the MODEL (the rig or
surrogate the policy is trained for, whatever plant the episode draws); its observations are
the task's followed by :data:`feedvib.control.feedforward.FEATURE_NAMES`, and its action is
the correction the policy adds to the plan (see :mod:`feedvib.control.feedforward`).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvStepReturn, VecEnvWrapper

from feedvib.control.feedforward import N_FEATURES, MovePlanner
from feedvib.control.plan_tracker import PlanTracker
from feedvib.task import OBS_CLIP


class FeedforwardVecEnv(VecEnvWrapper):
    """Observations extended by the plan's view, actions as corrections to the plan.

    :param venv: a VecEnv with the task's observations and actions (not frame-stacked).
    :param planner: the plans, on the policy's model.
    :param tell_rooms: plan each move for the room from its start to the soft limit ahead,
        as deployed (the choice of plan); False: for a target next to a limit, as the
        observation alone allows (training: one plan per grid distance).
    """

    def __init__(self, venv: VecEnv, planner: MovePlanner, tell_rooms: bool = False) -> None:
        size = venv.observation_space.shape[0] + N_FEATURES
        super().__init__(venv, observation_space=spaces.Box(-OBS_CLIP, OBS_CLIP, (size,),
                                                            np.float32))
        self.planner = planner
        self.tracker = PlanTracker(planner, venv.num_envs)
        self.tell_rooms = tell_rooms

    def _rooms(self) -> np.ndarray | None:
        if not self.tell_rooms:
            return None
        from feedvib.safety import rooms_ahead_mm

        batch = self.venv.batch
        return rooms_ahead_mm(batch.config.limits, batch.start_mm, batch.target_mm)

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self.tracker.start(obs, None, self._rooms())
        return self.tracker.features(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self.venv.step_async(self.tracker.action(np.asarray(actions).reshape(-1)))

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        done = np.flatnonzero(dones)
        if done.size:
            # The terminal observation belongs to the old plan; the new first one to the next.
            terminal = obs.copy()
            for i in done:
                terminal[i] = infos[i]["terminal_observation"]
            extended = self.tracker.features(terminal)
            for i in done:
                infos[i]["terminal_observation"] = extended[i]
            self.tracker.start(obs, done)
        return self.tracker.features(obs), rewards, dones, infos

