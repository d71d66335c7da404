"""Stand-ins for a trained network inside a residual policy (``FeedforwardPolicy``'s inner)."""

from __future__ import annotations

import numpy as np


class ZeroCorrection:
    """An inner policy that never corrects (what a fresh, zero-headed network's mean is):
    the plan, and the regulator where there is one, alone. Keeps every input it was shown."""

    def __init__(self) -> None:
        self.inputs: list[np.ndarray] = []

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.inputs.append(np.asarray(observation))
        return np.zeros((len(observation), 1), np.float32), state
