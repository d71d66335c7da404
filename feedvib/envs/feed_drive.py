"""``feedvib/FeedDrive-v0``: move a flexible feed axis to a target and leave it calm."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from feedvib.config import RigConfig, load_rig
from feedvib.envs.core import FeedDriveBatch
from feedvib.plant.params import PlantBatchParams
from feedvib.task import OBS_CLIP, observation_size


def resolve_config(config: RigConfig | str | Path | None = None,
                   surrogate: str | Path | None = None) -> RigConfig:
    """The rig an env runs on: a config, a rig file, or a fitted surrogate (over ``config``)."""
    base = config if isinstance(config, RigConfig) else load_rig(config)
    if surrogate is None:
        return base
    from feedvib.surrogate.model import load_surrogate

    return load_surrogate(surrogate).to_rig_config(base)


class FeedDriveEnv(gym.Env):
    """Vibration-free point-to-point moves of a feed axis with a flexible attachment.

    ## Description

    A velocity-controlled linear drive (first-order velocity loop, acceleration limit,
    friction) carries a structure that rings after every fast move. Each episode asks for a
    move from a random start to a random target within the soft limits, on a plant whose
    parameters are drawn within the rig's ``[randomize]`` ranges. The agent sees no frequency:
    it has to infer the vibration from the last deflection samples (docs/design.md §4; Gulde et
    al., PPO-LSTM on a linear direct drive).

    ## Action Space

    ``Box(-1, 1, (1,), float32)``: the velocity command as a fraction of the velocity limit
    (default ±400 mm/s). It passes the safety envelope (``feedvib.safety``): clipped to the
    limit and to the speed that can still stop before the soft limits, NaN → 0.

    ## Observation Space

    ``Box(-10, 10, (9,), float32)`` (9 = 4 + ``task.deflection_history``), clipped to ±10:

    | index | observation                                  | scale                     |
    |-------|----------------------------------------------|---------------------------|
    | 0     | encoder position − target                    | ÷ 100 mm                  |
    | 1     | drive velocity                               | ÷ limit                   |
    | 2–6   | last 5 deflection samples, oldest first      | ÷ 1 mm                    |
    | 7     | encoder position − target (fine)             | ÷ the move's position tol |
    | 8     | last applied velocity command (0 at reset)   | ÷ limit                   |

    Index 7 resolves the last millimetres that index 0 can not (1.0 = the goal's edge); index
    8 is the command after the safety envelope, i.e. what the drive was told last.

    Deflection samples are the camera's: 120 fps, one frame of latency, 5 µm noise, dropped
    frames hold the last value; one sample per control step (20 ms).

    ## Rewards

    | condition                                                          | reward |
    |--------------------------------------------------------------------|--------|
    | ``|position − target| ≤ max(1 % of distance, 0.1 mm)`` **and**    | 0      |
    | ``max |deflection|`` over the last 5 samples ≤ 0.05 mm            |        |
    | otherwise                                                          | −1     |

    The return is −(steps outside the goal): a better policy settles sooner and stays settled.

    ## Starting State

    At rest (velocity and deflection 0) at a start drawn uniformly within the soft limits; the
    target lies 20–400 mm away (``task.min_move_mm``/``max_move_mm``) inside the soft limits.

    ## Episode End

    | end       | when                                                  |
    |-----------|-------------------------------------------------------|
    | truncated | after ``task.horizon_steps`` steps (default 150 = 3 s) |
    | terminated| never: the axis can not leave the envelope            |

    ## Arguments

    ``gymnasium.make("feedvib/FeedDrive-v0", config=None, surrogate=None, randomize=True)``:
    ``config`` is a :class:`~feedvib.config.RigConfig` or a rig TOML path (default: the
    reference rig); ``surrogate`` a fitted surrogate file whose plant and uncertainty replace
    the rig's; ``randomize=False`` keeps the nominal plant.

    ``reset(seed=..., options={"start_mm": .., "target_mm": .., "params": PlantBatchParams})``
    fixes the move and/or the plant of the next episode.

    ## Info

    ``position_mm``, ``velocity_mm_s``, ``deflection_mm`` (true), ``measured_deflection_mm``,
    ``command_mm_s`` (applied), ``goal``, ``start_mm``, ``target_mm``; at the episode's end also
    ``is_success`` (settled at the end) and ``settling_time_s`` (NaN when not settled).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: RigConfig | str | Path | None = None,
                 surrogate: str | Path | None = None, randomize: bool = True) -> None:
        self.config = resolve_config(config, surrogate)
        self.batch = FeedDriveBatch(self.config, batch_size=1, randomize=randomize)
        obs_dim = observation_size(self.config.task)
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        params: PlantBatchParams | None = options.get("params")
        obs = self.batch.reset(
            self.np_random,
            start_mm=_optional_array(options.get("start_mm")),
            target_mm=_optional_array(options.get("target_mm")),
            params=params,
        )
        return obs[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = action.item() if isinstance(action, np.ndarray) and action.size == 1 else \
            np.asarray(action, dtype=np.float64).reshape(-1)[0]
        b = self.batch
        obs, reward, goal, truncated, command = b.step_one(action, self.np_random)
        state = b.state_one
        info = {
            "position_mm": state[0],
            "velocity_mm_s": state[1],
            "deflection_mm": sum(state[2:2 + 2 * b.plant.n_modes:2]),
            "measured_deflection_mm": b.history_mm.item(0, -1),
            "command_mm_s": command,
            "goal": goal,
            "start_mm": b.start_mm.item(0),
            "target_mm": b.target_mm.item(0),
        }
        if truncated:
            info["is_success"] = goal
            info["settling_time_s"] = float(b.settling_time_s()[0])
        return obs, reward, False, truncated, info

    def _info(self) -> dict[str, Any]:
        b = self.batch
        state = b.plant.state[0].tolist()
        return {
            "position_mm": state[0],
            "velocity_mm_s": state[1],
            "deflection_mm": sum(state[2:2 + 2 * b.plant.n_modes:2]),
            "measured_deflection_mm": b.history_mm[0, -1].item(),
            "command_mm_s": 0.0,
            "goal": False,
            "start_mm": b.start_mm[0].item(),
            "target_mm": b.target_mm[0].item(),
        }


def _optional_array(value: Any) -> np.ndarray | None:
    return None if value is None else np.atleast_1d(np.asarray(value, dtype=np.float64))
