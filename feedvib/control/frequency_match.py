"""Which frequency the axis really has, judged from how it rang during the plan.

A plan made for the model makes the attachment swing in a way the model predicts exactly
when its frequencies are right. With the true frequencies a factor ``s`` off, the measured
deflection follows the model's prediction *at* ``s`` instead: on family axis 205 (7.6 Hz)
at ``s = 0.8`` the attachment swung by 10 mm mid-move where the model said 1.5 mm. So the
plan itself is the identification experiment. While a move plays its plan,
:class:`FrequencyMatch` adds up, for each factor of a small grid, the squared difference
between the measured deflection and the one the model with its frequencies scaled by that
factor predicts for the same plan (:func:`scaled_deflections_mm`); the factor with the
least sum is the estimate. The settle regulator (:mod:`feedvib.control.settle`) then damps
at that frequency, not the model's: tuned to the true frequency, its gain and lead settled
the moves of axis 205's model at −20 % in 1.41 s instead of 2.14 s and at +20 % in 1.20 s
instead of 1.52 s (ζ 0.2 with the whole lead; 32 moves).

Why a grid and not a fit: the prediction is non-linear in the frequency, the grid's
predictions are tabulated once per plan, and a step costs one subtraction per factor.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.moves import cycle_deflections_mm, model_plant
from feedvib.plant.params import nominal_params


def scaled_deflections_mm(config: RigConfig, commands_mm_s: np.ndarray,
                          scales: np.ndarray, n_cycles: int) -> np.ndarray:
    """(S, n_cycles + 1) the model's deflection at every PLC cycle of a plan (cycle 0: the
    start at rest), with every mode frequency multiplied by each of ``scales``; the
    commands are held one control step each from cycle 0, and 0 after the last.

    :param config: the model.
    :param commands_mm_s: (N,) the plan's commands.
    :param scales: (S,) frequency factors.
    :param n_cycles: PLC cycles to simulate (at least the plan's own are useful).
    """
    scales = np.asarray(scales, dtype=np.float64).reshape(-1)
    params = nominal_params(config, len(scales), n_modes=len(config.modes))  # the model's
    plant = model_plant(config, dataclasses.replace(
        params, freq_hz=params.freq_hz * scales[:, None]))
    steps = -(-n_cycles // plant.cycles_per_step)
    commands = np.zeros(steps)
    n = min(len(commands_mm_s), steps)
    commands[:n] = np.asarray(commands_mm_s, dtype=np.float64)[:n]
    return cycle_deflections_mm(plant, commands)[:, :n_cycles + 1]


class FrequencyMatch:
    """Per move of a batch, the frequency factor whose predicted deflection has matched
    the measured one best so far.

    :param scales: (S,) the factors, one of them 1 (the model's own frequencies).
    :param batch_size: moves tracked at once.
    """

    def __init__(self, scales: np.ndarray, batch_size: int) -> None:
        self.scales = np.asarray(scales, dtype=np.float64).reshape(-1)
        self._model = int(np.argmin(np.abs(self.scales - 1.0)))
        self.squared_error = np.zeros((batch_size, len(self.scales)))
        """(B, S) the sums of squared differences, mm²."""

    def reset(self, index: np.ndarray) -> None:
        """Forget what rows ``index`` have seen (their moves start now)."""
        self.squared_error[index] = 0.0

    def add(self, measured_mm: np.ndarray, predicted_mm: np.ndarray,
            learning: np.ndarray) -> None:
        """One step's samples.

        :param measured_mm: (B,) the newest measured deflection.
        :param predicted_mm: (B, S) what each factor's model predicts for that sample.
        :param learning: (B,) bool: rows whose sample counts (a NaN sample never does).
        """
        difference = np.asarray(measured_mm, dtype=np.float64)[:, None] - predicted_mm
        use = np.asarray(learning, dtype=bool) & np.isfinite(difference).all(axis=1)
        self.squared_error[use] += difference[use] ** 2

    def best_scale(self) -> np.ndarray:
        """(B,) each move's best factor so far (the model's, 1, where nothing was seen or
        several tie)."""
        best = np.argmin(self.squared_error, axis=1)
        tied = self.squared_error[np.arange(len(best)), best] >= \
            self.squared_error[:, self._model]
        return self.scales[np.where(tied, self._model, best)]
