"""An SB3 ``VecEnv`` that steps a whole batch of simulated rigs in one numpy call.

Equivalent to ``DummyVecEnv([FeedDriveEnv] * n)`` with auto-reset, without the Python loop
over environments: all rigs share one :class:`~feedvib.envs.core.FeedDriveBatch`. The
random stream is the VecEnv's own (seeded by :meth:`seed` or the constructor), so runs are
reproducible, though not draw-for-draw identical to ``n`` separately seeded envs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from feedvib.config import RigConfig
from feedvib.envs.core import FeedDriveBatch
from feedvib.envs.feed_drive import resolve_config
from feedvib.task import OBS_CLIP, observation_size


class FeedDriveVecEnv(VecEnv):
    """``n_envs`` feed-drive episodes stepped together (see ``FeedDriveEnv`` for the task).

    :param config: rig config or rig file (default: the reference rig).
    :param n_envs: number of rigs.
    :param seed: seed of the random stream (plant draws, moves, sensor noise).
    :param surrogate: a fitted surrogate file replacing the rig's plant and ranges.
    :param randomize: draw plant parameters per episode within ``config.randomize``.
    :param distance_grid_mm: draw move distances from these values only (see
        :class:`~feedvib.envs.core.FeedDriveBatch`).
    :param nominal_share: fraction of episodes on the nominal plant (see there).
    :param command_lead_cycles: PLC cycles before a command takes effect (see there; 0:
        at once, as in training).
    """

    def __init__(self, config: RigConfig | str | Path | None = None, n_envs: int = 16,
                 seed: int | None = None, surrogate: str | Path | None = None,
                 randomize: bool = True, distance_grid_mm: np.ndarray | None = None,
                 nominal_share: float = 0.0, command_lead_cycles: int = 0) -> None:
        self.config = resolve_config(config, surrogate)
        obs_dim = observation_size(self.config.task)
        self.render_mode = None
        super().__init__(
            n_envs,
            spaces.Box(-OBS_CLIP, OBS_CLIP, (obs_dim,), np.float32),
            spaces.Box(-1.0, 1.0, (1,), np.float32),
        )
        self.batch = FeedDriveBatch(self.config, n_envs, randomize=randomize,
                                    distance_grid_mm=distance_grid_mm,
                                    nominal_share=nominal_share,
                                    command_lead_cycles=command_lead_cycles)
        self.rng = np.random.default_rng(seed)
        self._actions = np.zeros(n_envs)

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def reset(self) -> np.ndarray:
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self.batch.reset(self.rng)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        batch = self.batch
        result = batch.step(self._actions, self.rng)
        dones = result.truncated
        obs = result.observation
        if not dones.any():
            return obs, result.reward, dones.copy(), [{} for _ in range(self.num_envs)]
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_idx = np.flatnonzero(dones)
        settling = batch.settling_time_s()
        for i in done_idx:
            infos[i] = {
                "terminal_observation": obs[i].copy(),
                "TimeLimit.truncated": True,
                "is_success": bool(result.goal[i]),
                "settling_time_s": float(settling[i]),
                # The carriage's true position against the target, as eval's metric has it.
                "final_error_mm": float(batch.plant.position_mm[i] - batch.target_mm[i]),
                "episode": {"r": float(batch.episode_return[i]), "l": int(batch.steps[i]),
                            "t": 0.0},
            }
        obs = obs.copy()
        obs[done_idx] = batch.reset(self.rng, index=done_idx)
        return obs, result.reward, dones.copy(), infos

    def close(self) -> None:
        pass

    # The batch has no per-env Python objects; attributes are the batch's.
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
