"""The safety envelope around any :class:`~feedvib.ads.axis.AxisIO` (docs/design.md §8).

:class:`SafeAxis` is itself an ``AxisIO``; every feedvib command that moves an axis goes
through it:

- every command is clamped by :func:`feedvib.safety.clamp_velocity` to the velocity limit and
  to a speed from which the axis still stops before the soft limit it heads for (reaction time:
  one control step, since the next command can come no sooner; the drive's acceleration from
  the PLC's sample buffer, or its limit toward either side without one);
- NaN, ±inf and anything that is not a number become 0 and a logged fault (:attr:`faults`);
- the heartbeat goes out with every command (the wrapped axis writes both in one request), so
  a caller that stops commanding trips the PLC's watchdog;
- leaving the ``with`` block — normally, on any exception, on Ctrl-C — commands zero and
  disables; an ``atexit`` hook does the same if the interpreter exits while the axis is open.

The PLC clamps again (docs/design.md §8): this envelope is the first of two.
"""

from __future__ import annotations

import atexit
import logging
import math
from typing import Any

from feedvib.ads.axis_io import AxisBase, AxisIO, AxisState
from feedvib.config import RigConfig
from feedvib.safety import Braking, clamp_velocity

log = logging.getLogger(__name__)

ACCELERATION_SPAN_CYCLES = 2
"""PLC cycles over which the sample buffer's velocities give the drive's acceleration: the
newest ones (a second-order loop's acceleration changes within τ_a, a few ms), over two
cycles to halve the velocity's noise."""


def measured_acceleration_mm_s2(state: AxisState, cycle_s: float) -> float | None:
    """The drive's acceleration from the newest velocities in ``state.samples``, mm/s²; None
    without a buffer (the envelope then assumes the worst toward either limit).

    :param state: a state read with the PLC's sample buffer.
    :param cycle_s: the PLC cycle, s.
    """
    samples = state.samples
    if samples is None or len(samples) <= ACCELERATION_SPAN_CYCLES:
        return None
    newest, older = samples[-1], samples[-1 - ACCELERATION_SPAN_CYCLES]
    cycles = float(newest[0] - older[0])
    if not cycles > 0:
        return None
    return float(newest[2] - older[2]) / (cycles * cycle_s)


class SafeAxis(AxisBase):
    """Clamp, refuse non-finite commands and always stop: the envelope around an axis.

    :param axis: the axis (a :class:`~feedvib.ads.axis.PyadsAxis` or
        :class:`~feedvib.ads.sim_axis.SimAxis`).
    :param config: the rig (limits, drive acceleration and lag, control step).
    """

    def __init__(self, axis: AxisIO, config: RigConfig) -> None:
        self.axis = axis
        self.config = config
        self.braking = Braking.of_axis(config.axis, config.timing.control_step_s)
        """The envelope's view of the drive (reaction: one control step, since the next command
        can come no sooner)."""
        self.faults: list[str] = []
        """Refused commands (NaN, inf, not a number), newest last."""
        self.n_commands = 0
        self.n_clamped = 0
        """Commands the envelope changed (clamped or refused)."""
        self._last: AxisState | None = None
        self._fresh = False
        self._atexit_registered = False

    @property
    def command_lead_cycles(self) -> int:
        """The wrapped axis's (see :attr:`AxisBase.command_lead_cycles`)."""
        return int(getattr(self.axis, "command_lead_cycles", 0))

    @property
    def read_lag_s(self) -> float | None:
        """The wrapped axis's (see :attr:`AxisBase.read_lag_s`)."""
        return getattr(self.axis, "read_lag_s", None)

    def __enter__(self) -> SafeAxis:
        if not self._atexit_registered:
            atexit.register(self._stop_at_exit)
            self._atexit_registered = True
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            super().__exit__(*exc)
        finally:
            if self._atexit_registered:
                atexit.unregister(self._stop_at_exit)
                self._atexit_registered = False

    def _stop_at_exit(self) -> None:
        try:
            self.stop()
        except Exception as err:  # noqa: BLE001 - last resort; the PLC watchdog remains
            log.warning("could not stop the axis at exit: %s", err)

    @property
    def last_state(self) -> AxisState | None:
        """The state of the last :meth:`read_state`."""
        return self._last

    def read_state(self) -> AxisState:
        self._last = self.axis.read_state()
        self._fresh = True
        return self._last

    def safe_command(self, velocity_mm_s: Any, state: AxisState) -> float:
        """The command that would be sent for ``velocity_mm_s`` with the axis in ``state``
        (its position, velocity and, from the sample buffer, acceleration)."""
        try:
            value = float(velocity_mm_s)
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            return 0.0
        return float(clamp_velocity(value, state.position_mm, self.config.limits, self.braking,
                                    state.velocity_mm_s, measured_acceleration_mm_s2(
                                        state, self.config.timing.plc_cycle_s)))

    def command(self, velocity_mm_s: Any) -> None:
        """Clamp and send; a non-finite or non-numeric command sends 0 and logs a fault."""
        try:
            value = float(velocity_mm_s)
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            fault = f"refused velocity command {velocity_mm_s!r}; sent 0"
            self.faults.append(fault)
            log.warning(fault)
        # Clamp against a state read since the last command (the loop reads once per step;
        # a caller that only commands gets a read here), never against an old position.
        state = self._last if self._fresh else self.read_state()
        safe = self.safe_command(value, state)
        self.n_commands += 1
        if safe != value:
            self.n_clamped += 1
        self._fresh = False
        self.axis.command(safe)

    def enable(self) -> None:
        self.axis.enable()
        self._fresh = False

    def stop(self) -> None:
        self.axis.stop()

    def close(self) -> None:
        self.axis.close()
