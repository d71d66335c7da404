"""The decision problem as Gymnasium environments.

Importing this package registers ``feedvib/FeedDrive-v0``::

    import gymnasium as gym
    import feedvib.envs  # noqa: F401
    env = gym.make("feedvib/FeedDrive-v0")
"""

from __future__ import annotations

import gymnasium as gym

from feedvib.envs.core import FeedDriveBatch
from feedvib.envs.feed_drive import FeedDriveEnv, resolve_config
from feedvib.envs.vec_env import FeedDriveVecEnv

ENV_ID = "feedvib/FeedDrive-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="feedvib.envs.feed_drive:FeedDriveEnv")

__all__ = ["ENV_ID", "FeedDriveBatch", "FeedDriveEnv", "FeedDriveVecEnv", "resolve_config"]
