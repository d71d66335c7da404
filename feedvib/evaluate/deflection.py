"""Where the evaluation's deflection comes from, one reading per control step: the PLC's
sensor symbol (:class:`StateDeflection`) or a camera tracker on the newest frame
(:class:`TrackerDeflection`); anything with the :class:`DeflectionSource` protocol works.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from feedvib.ads.axis_io import AxisState


@dataclass(frozen=True)
class DeflectionReading:
    """One deflection value as the control step sees it."""

    deflection_mm: float
    """Newest measurement, mm; NaN when there is none (marker lost, sensor failed)."""
    quality: float = 1.0
    """0 = no measurement … 1 = good."""
    latency_s: float | None = None
    """Age of the measurement when read, s, if known."""


class DeflectionSource(Protocol):
    """Where the deflection comes from: an ADS sensor symbol, a camera, a simulation."""

    name: str

    def reset(self) -> None:
        """Forget the past (a new move)."""
        ...

    def read(self, state: AxisState) -> DeflectionReading:
        """The newest deflection at the time ``state`` was read."""
        ...


class StateDeflection:
    """The deflection the PLC reports (``MAIN.fDeflection``, or the simulated sensor).

    :param name: the source's name in the log.
    """

    def __init__(self, name: str = "MAIN.fDeflection") -> None:
        self.name = name

    def reset(self) -> None:
        pass

    def read(self, state: AxisState) -> DeflectionReading:
        value = float(state.deflection_mm)
        return DeflectionReading(value, 1.0 if math.isfinite(value) else 0.0)


class TrackerDeflection:
    """Deflection measured by a camera tracker on the newest frame.

    :param grab: returns ``(timestamp_s, frame)`` of the newest frame (a frame source's
        iterator wrapped in a callable, or a renderer of the virtual camera).
    :param tracker: a :class:`~feedvib.vision.track.DeflectionTracker` (anything with
        ``update(frame, t) -> sample`` where ``sample.deflection_mm`` is NaN when lost).
    :param name: the source's name in the log.
    """

    def __init__(self, grab: Callable[[], tuple[float, np.ndarray]], tracker: Any,
                 name: str = "camera") -> None:
        self.grab = grab
        self.tracker = tracker
        self.name = name

    def reset(self) -> None:
        pass

    def read(self, state: AxisState) -> DeflectionReading:
        t_s, frame = self.grab()
        sample = self.tracker.update(frame, t_s)
        value = float(sample.deflection_mm)
        return DeflectionReading(value, 1.0 if math.isfinite(value) else 0.0)
