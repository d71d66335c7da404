"""``AxisIO``: the one small interface between feedvib and an axis.

Everything that moves an axis (jog, recording, evaluation) talks to an :class:`AxisIO`:

- :meth:`~AxisIO.read_state` — one sum-read of every PLC→PC symbol, as an :class:`AxisState`
  (with the PLC's optional sample buffer, ``ads.symbols.samples``, when it has one:
  :attr:`AxisState.samples`, rows by :func:`sample_rows`, see :mod:`feedvib.plc.symbols`);
- :meth:`~AxisIO.command` — write the velocity command and a new heartbeat (one sum-write);
- :meth:`~AxisIO.enable` / :meth:`~AxisIO.stop` — power the drive / command zero and disable;
- context-manager use, which always stops on exit (:class:`AxisBase`).

Two implementations: :class:`~feedvib.ads.axis.PyadsAxis` (a real ADS client) and
:class:`~feedvib.ads.sim_axis.SimAxis` (the simulated rig in-process). Neither clamps: wrap
them in :class:`~feedvib.ads.safety.SafeAxis`, which every feedvib command does.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from feedvib.ads.cycles import unwrap_cycles
from feedvib.plc.symbols import SAMPLE_COLUMNS, SAMPLE_SLOTS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AxisState:
    """What the PLC reports in one cycle (one sum-read), plus what the PC last commanded."""

    position_mm: float
    """Actual position (encoder), mm."""
    velocity_mm_s: float
    """Actual velocity, mm/s."""
    plc_cycle: int
    """PLC cycle counter (1 ms per count), unwrapped past the UDINT's wrap
    (:mod:`feedvib.ads.cycles`): the time base of logs."""
    deflection_mm: float
    """Deflection from the ADS sensor symbol, mm; NaN when the deflection comes from a camera."""
    error: bool
    """The PLC reports a fault (it has halted the axis)."""
    error_id: int
    """Fault id, see :mod:`feedvib.plc.symbols` (``ERROR_*``)."""
    command_mm_s: float
    """Velocity last commanded by this PC (after the envelope), mm/s."""
    enabled: bool
    """Whether this PC has enabled the drive."""
    samples: np.ndarray | None = None
    """The PLC's sample buffer read with this state (rows of
    :data:`~feedvib.plc.symbols.SAMPLE_COLUMNS`, (cycle, position, velocity, deflection,
    command), of its last :data:`~feedvib.plc.symbols.SAMPLE_SLOTS` cycles, oldest first), or
    None when the PLC has none."""


@runtime_checkable
class AxisIO(Protocol):
    """A velocity-controlled axis behind a PLC (real over ADS, or simulated)."""

    def read_state(self) -> AxisState:
        """Read every PLC→PC symbol at once."""
        ...

    def command(self, velocity_mm_s: float) -> None:
        """Send a velocity command together with a new heartbeat."""
        ...

    def enable(self) -> None:
        """Enable the drive (clears a latched PLC fault by disabling first)."""
        ...

    def stop(self) -> None:
        """Command zero velocity and disable the drive."""
        ...

    def close(self) -> None:
        """Release the connection (after :meth:`stop`)."""
        ...

    def __enter__(self) -> AxisIO: ...

    def __exit__(self, *exc: object) -> None: ...


class AxisBase:
    """Context-manager behaviour shared by the implementations: exit always stops."""

    @property
    def command_lead_cycles(self) -> int:
        """PLC cycles from the state a command answers to the cycle the drive takes it up: a
        policy that compares what it reads with a plan must read the plan that many cycles
        earlier (0: the command applies on arrival, within a cycle or two)."""
        return 0

    @property
    def read_lag_s(self) -> float | None:
        """How much earlier in the PLC's time than the command grid expects it the last state
        was read, s (see :meth:`~feedvib.ads.cycles.CommandSchedule.lag_cycles`): what
        :class:`~feedvib.ads.loop.ControlLoop` corrects to keep the PLC's time. None: no
        grid (a PLC without the command cycle, or before the first command)."""
        return None

    def stop(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        """Nothing to release by default."""

    def __enter__(self) -> AxisBase:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        except Exception as err:  # noqa: BLE001 - the link may be gone; the watchdog stops it
            log.warning("could not stop the axis on exit: %s", err)
        finally:
            self.close()


def sample_rows(flat: np.ndarray, near_cycle: int | None = None) -> np.ndarray:
    """The sample buffer as read (flat LREALs, ring order) → rows oldest first, unfilled
    slots dropped.

    :param near_cycle: the unwrapped cycle of the read the buffer came with: the rows' UDINT
        cycles are unwrapped against it (:mod:`feedvib.ads.cycles`); None: taken as they are.
    """
    rows = flat.reshape(SAMPLE_SLOTS, len(SAMPLE_COLUMNS))
    rows = rows[np.isfinite(rows[:, 0])]
    if near_cycle is not None:
        rows = rows.copy()
        rows[:, 0] = unwrap_cycles(rows[:, 0], near_cycle)
    return rows[np.argsort(rows[:, 0], kind="stable")]
