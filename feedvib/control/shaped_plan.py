"""The classical shaped trapezoid as a plan a residual policy corrects (:class:`ShapedPlanner`).

Where the model's band runs past the control rate's Nyquist frequency (a 24.6 Hz mode at
50 Hz control, ±20 %), the settle regulator has no usable lead and the robust optimal move
is slow to stay calm at every sampled plant (1.18× the limit on such an axis, where ZV on
the trapezoid took 1.06× and settled at ±20 % too). :func:`~feedvib.train.settle_choice.
choose_feedforward` therefore also plays the shaped trapezoids of :data:`SHAPED_PLAN_KINDS`,
planned exactly as the ``zv`` … ``ei`` baselines of :mod:`feedvib.control.policies` plan
them, and keeps one where it is faster than the other candidates at every shift.
"""

from __future__ import annotations

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.policies import ProfileShaperPolicy
from feedvib.errors import ConfigError

SHAPED_PLAN_KINDS = ("zv", "mzv", "zvd", "ei")
"""Shapers whose trapezoid can be a plan: positive ones (the velocity limit holds without a
lowered cruise), from the shortest to the most insensitive."""


class ShapedPlanner(OptimalPlanner):
    """Plans the ``kind`` shaper's trapezoid on the model, one shaper per mode convolved, at
    the acceleration chosen on the model (:func:`~feedvib.control.profiles.choose_accel`);
    :meth:`solve` returns it with the model's prediction like an optimal move's.

    The move is only nearly at rest when its commands end (the velocity loop still closes
    its lag, and a shaper leaves the model a little vibration where its taps fall between
    control steps); a shift of the room to a soft limit does not change it.

    :param config: the model.
    :param kind: one of :data:`SHAPED_PLAN_KINDS`.
    :raises ConfigError: another kind.
    """

    def __init__(self, config: RigConfig, kind: str = "zv") -> None:
        if kind not in SHAPED_PLAN_KINDS:
            raise ConfigError(f"a shaped plan's shaper must be one of "
                              f"{', '.join(SHAPED_PLAN_KINDS)}, got {kind!r}")
        super().__init__(config)
        self.kind = kind
        self._profile = ProfileShaperPolicy(config, kind)

    @property
    def profile_accel_mm_s2(self) -> float:
        """The trapezoid's acceleration, mm/s² (chosen on the model when first asked; the
        drive's limit is ``accel_mm_s2``)."""
        return self._profile.accel_mm_s2

    def _search(self, d: float, room: float | None) -> np.ndarray:
        return self._profile.plan(d) / self.velocity_mm_s
