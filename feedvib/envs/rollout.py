"""Run one policy for one episode and keep the whole trajectory, for judging and plotting."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from feedvib.config import TaskParams
from feedvib.envs.feed_drive import FeedDriveEnv


class Policy(Protocol):
    """SB3's prediction contract, shared by trained agents, shapers and the optimal move."""

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = False
                ) -> tuple[np.ndarray, Any]: ...


@dataclass
class Trajectory:
    """One episode, sampled at the control step; index 0 is the move start."""

    time_s: np.ndarray
    """(T+1,) time since the move start, s."""
    position_mm: np.ndarray
    """(T+1,) true carriage position, mm."""
    velocity_mm_s: np.ndarray
    """(T+1,) true carriage velocity, mm/s."""
    deflection_mm: np.ndarray
    """(T+1,) true deflection, mm."""
    measured_deflection_mm: np.ndarray
    """(T+1,) deflection as the sensor reported it, mm."""
    command_mm_s: np.ndarray
    """(T,) command applied during each step (after the safety envelope), mm/s."""
    action: np.ndarray
    """(T,) the policy's raw action in [−1, 1]."""
    reward: np.ndarray
    """(T,) rewards."""
    observation: np.ndarray
    """(T+1, obs_dim) observations."""
    start_mm: float
    target_mm: float
    task: TaskParams

    @property
    def episode_return(self) -> float:
        return float(self.reward.sum())


def rollout(env: FeedDriveEnv, policy: Policy, options: dict[str, Any] | None = None,
            seed: int | None = None, deterministic: bool = True) -> Trajectory:
    """Run ``policy`` on ``env`` for one whole episode.

    :param env: a :class:`FeedDriveEnv` (unwrapped or wrapped).
    :param policy: anything with SB3's ``predict``; its recurrent state is carried across the
        steps and reset at the episode start.
    :param options: reset options (``start_mm``, ``target_mm``, ``params``).
    :param seed: reset seed.
    """
    obs, info = env.reset(seed=seed, options=options)
    observations, infos = [obs], [info]
    actions, rewards = [], []
    state = None
    episode_start = np.ones(1, dtype=bool)
    while True:
        action, state = policy.predict(obs[None], state=state, episode_start=episode_start,
                                       deterministic=deterministic)
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
        episode_start = np.zeros(1, dtype=bool)
        observations.append(obs)
        infos.append(info)
        actions.append(float(action[0]))
        rewards.append(reward)
        if terminated or truncated:
            break
    unwrapped: FeedDriveEnv = env.unwrapped  # type: ignore[assignment]
    dt = unwrapped.config.timing.control_step_s
    field = lambda key: np.array([i[key] for i in infos])  # noqa: E731
    return Trajectory(
        time_s=np.arange(len(infos)) * dt,
        position_mm=field("position_mm"),
        velocity_mm_s=field("velocity_mm_s"),
        deflection_mm=field("deflection_mm"),
        measured_deflection_mm=field("measured_deflection_mm"),
        command_mm_s=field("command_mm_s")[1:],
        action=np.array(actions),
        reward=np.array(rewards),
        observation=np.array(observations),
        start_mm=infos[0]["start_mm"],
        target_mm=infos[0]["target_mm"],
        task=unwrapped.config.task,
    )
