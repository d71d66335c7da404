"""Parameters of a batch of simulated rigs (docs/design.md §3): the rig file's nominal values,
or values drawn for domain randomisation, one row per rig.

:class:`PlantBatchParams` is what :class:`feedvib.plant.dynamics.BatchPlant` steps, what the
env randomises per episode and what the model-based moves (:mod:`feedvib.control`) design on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError


@dataclass
class PlantBatchParams:
    """Per-rig plant parameters of a batch of ``B`` rigs with up to ``M`` modes.

    Absent modes have zero gain. All arrays are float64.
    """

    tau_v_s: np.ndarray
    """(B,) velocity-loop time constant, s."""
    accel_limit_mm_s2: np.ndarray
    """(B,) acceleration limit, mm/s²."""
    coulomb_mm_s2: np.ndarray
    """(B,) Coulomb friction deceleration, mm/s²."""
    viscous_1_s: np.ndarray
    """(B,) viscous friction coefficient, 1/s."""
    freq_hz: np.ndarray
    """(B, M) natural frequencies, Hz."""
    damping: np.ndarray
    """(B, M) damping ratios."""
    gain: np.ndarray
    """(B, M) participation factors (0 for an absent mode)."""
    tau_accel_s: np.ndarray = field(default=None)  # type: ignore[assignment]
    """(B,) lag of the drive's acceleration behind the velocity loop's demand, s; 0 (the
    default) for a first-order velocity loop. Either every rig of a batch has one or none."""

    def __post_init__(self) -> None:
        if self.tau_accel_s is None:
            self.tau_accel_s = np.zeros_like(self.tau_v_s)

    @property
    def second_order(self) -> bool:
        """Whether the velocity loops are second order (every ``tau_accel_s`` > 0).

        :raises ConfigError: when some rigs have an acceleration lag and others not.
        """
        lagged = self.tau_accel_s > 0
        if lagged.any() and not lagged.all():
            raise ConfigError("a batch mixes first- and second-order velocity loops "
                              f"(tau_accel_s from {self.tau_accel_s.min()} to "
                              f"{self.tau_accel_s.max()} s)")
        return bool(lagged.any())

    @property
    def batch_size(self) -> int:
        return int(self.tau_v_s.shape[0])

    @property
    def n_modes(self) -> int:
        return int(self.freq_hz.shape[1])

    def subset(self, index: np.ndarray | slice) -> PlantBatchParams:
        """The parameters of some rigs of the batch."""
        return PlantBatchParams(**{k: v[index] for k, v in self.__dict__.items()})

    def assign(self, index: np.ndarray, other: PlantBatchParams) -> None:
        """Overwrite rigs ``index`` with the rigs of ``other`` (same number of modes)."""
        for key, value in self.__dict__.items():
            value[index] = getattr(other, key)


def nominal_params(config: RigConfig, batch_size: int = 1, n_modes: int | None = None
                   ) -> PlantBatchParams:
    """The rig file's nominal parameters repeated for a batch.

    :param config: the rig.
    :param batch_size: number of identical rigs.
    :param n_modes: number of mode slots (≥ the rig's modes); defaults to ``config.max_modes``.
    """
    n_modes = n_modes or config.max_modes
    if n_modes < len(config.modes):
        raise ConfigError(f"n_modes={n_modes} is fewer than the rig's {len(config.modes)} modes")
    freq = np.ones((batch_size, n_modes))
    damping = np.full((batch_size, n_modes), 0.05)
    gain = np.zeros((batch_size, n_modes))
    for i, mode in enumerate(config.modes):
        freq[:, i], damping[:, i], gain[:, i] = mode.freq_hz, mode.damping, mode.gain
    axis = config.axis
    return PlantBatchParams(
        tau_v_s=np.full(batch_size, axis.tau_v_s),
        tau_accel_s=np.full(batch_size, axis.tau_accel_s),
        accel_limit_mm_s2=np.full(batch_size, axis.accel_limit_mm_s2),
        coulomb_mm_s2=np.full(batch_size, axis.coulomb_mm_s2),
        viscous_1_s=np.full(batch_size, axis.viscous_1_s),
        freq_hz=freq,
        damping=damping,
        gain=gain,
    )


def sample_params(config: RigConfig, rng: np.random.Generator, batch_size: int) -> PlantBatchParams:
    """Draw plant parameters within the rig's ``[randomize]`` ranges.

    Nominal values are kept where no range is given. Damping is drawn log-uniformly (it spans
    decades), everything else uniformly.
    """
    params = nominal_params(config, batch_size)
    rnd = config.randomize
    if rnd.freq_hz is not None:
        first = rng.uniform(*rnd.freq_hz, size=batch_size)
        # Higher configured modes keep their ratio to the first.
        ratio = params.freq_hz / params.freq_hz[:, :1]
        params.freq_hz[:, : len(config.modes)] = (first[:, None] * ratio)[:, : len(config.modes)]
    if rnd.damping is not None:
        lo, hi = np.log(rnd.damping[0]), np.log(rnd.damping[1])
        params.damping[:] = np.exp(rng.uniform(lo, hi, size=params.damping.shape))
    if rnd.gain is not None:
        params.gain[:, : len(config.modes)] = rng.uniform(
            *rnd.gain, size=(batch_size, len(config.modes)))
    if rnd.tau_v_s is not None:
        params.tau_v_s[:] = rng.uniform(*rnd.tau_v_s, size=batch_size)
    if rnd.tau_accel_s is not None:
        params.tau_accel_s[:] = rng.uniform(*rnd.tau_accel_s, size=batch_size)
    for name in ("accel_limit_mm_s2", "coulomb_mm_s2", "viscous_1_s"):
        value = getattr(rnd, name)
        if value is not None:
            getattr(params, name)[:] = rng.uniform(*value, size=batch_size)
    # Per-mode ranges (e.g. a fitted surrogate's confidence intervals) override the above.
    n_cfg = len(config.modes)
    if rnd.mode_freq_hz is not None:
        lo, hi = np.array(rnd.mode_freq_hz).T
        params.freq_hz[:, :n_cfg] = rng.uniform(lo, hi, size=(batch_size, n_cfg))
    if rnd.mode_damping is not None:
        lo, hi = np.log(np.array(rnd.mode_damping)).T
        params.damping[:, :n_cfg] = np.exp(rng.uniform(lo, hi, size=(batch_size, n_cfg)))
    if rnd.mode_gain is not None:
        lo, hi = np.array(rnd.mode_gain).T
        params.gain[:, :n_cfg] = rng.uniform(lo, hi, size=(batch_size, n_cfg))
    if rnd.second_mode_prob > 0 and len(config.modes) == 1:
        has_second = rng.random(batch_size) < rnd.second_mode_prob
        params.freq_hz[:, 1] = params.freq_hz[:, 0] * rng.uniform(
            *rnd.second_mode_freq_ratio, size=batch_size)
        params.gain[:, 1] = np.where(
            has_second, rng.uniform(*rnd.second_mode_gain, size=batch_size), 0.0)
    return params
