"""A fixed-rate control loop over an :class:`~feedvib.ads.axis.AxisIO`, measuring itself.

Every control step (default 20 ms) the loop reads the state (one sum-read), calls the
callback, and sends its command (one sum-write, carrying the heartbeat). Deadlines are absolute
(``t₀ + k·step``), so timing errors do not accumulate. A step that starts more than a whole
step late is *missed*: its deadline is skipped rather than run in a burst, because a burst of
stale commands is worse than one lost step. :class:`LoopStats` reports the jitter (start time
minus deadline), late and missed steps, and the time spent in I/O and in the callback.

On a PLC with the command cycle the deadlines keep the PLC's time, not the PC's: each command
drives the axis for one step of PLC cycles, and a loop on the PC's clock would read further
and further off that grid as the two clocks drift apart (two crystals, tens of ppm; a virtual
PLC that a loaded host stalls pauses its time). After each command the loop compares its next
deadline with the moment the PLC reaches the grid's next read, as the read just made places
it; more than :data:`PLC_CLOCK_TOLERANCE` of a step apart, beyond the read's round trip,
``t₀`` moves by the difference once two steps in a row say so. A read that came early (the
PLC behind its grid) is repeated at the PLC's time (every step at most) until the PLC has
caught up, before the step commands, since the PLC may not yet have taken up the last
command, which the new one would overwrite. A PLC that answers while its cycle counter
stands still for :data:`FROZEN_PLC_S` has stopped its task, and the loop raises
:class:`~feedvib.errors.DeviceError`.

The loop does not stop the axis at its end: the ``with`` block around the axis does (see
:class:`~feedvib.ads.safety.SafeAxis`). SIGTERM is turned into ``KeyboardInterrupt`` while
the loop runs in the main thread, so ``kill`` stops the axis the same way Ctrl-C does.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from feedvib.ads.axis_io import AxisIO, AxisState
from feedvib.errors import ConfigError, DeviceError, SafetyError
from feedvib.plc.symbols import describe_error
from feedvib.realtime import realtime_process

Callback = Callable[[AxisState, int], Any]
"""``callback(state, step_index) -> velocity command (mm/s)``."""

TIMELINE_COLUMNS = ("deadline_s", "start_s", "read_done_s", "callback_done_s", "end_s")
"""Columns of :attr:`ControlLoop.timeline`: the deadline of a step, when it started, when its
sum-read returned, when the callback returned and when the command was sent."""
PLC_CLOCK_TOLERANCE = 0.1
"""A read this far off the PLC's command grid, as a fraction of the step, moves the loop's
deadlines to the PLC's time (the read's own phase in a PLC cycle jitters by a cycle)."""
MAX_PLC_DRIFT_STEPS = 5
"""A read further off the grid than this many steps is not drift but a grid of the past (a
loop started long after the last command, a PLC whose counter started anew): the command
anchors a new one."""
FROZEN_PLC_S = 2.0
"""A PLC whose cycle counter has not moved for this long while it answers has stopped its task:
the loop raises :class:`~feedvib.errors.DeviceError` rather than command into it, or wait for
it forever (the PLC's watchdog stands still with its task). Long against the virtual PLC's
stalls on a loaded host (tens of ms), whose ADS server may answer while its task waits."""


class Clock(Protocol):
    """Where the loop gets its time from."""

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class WallClock:
    """The monotonic wall clock: sleeps most of the wait, then spins the last ``spin_s``.

    ``time.sleep`` on Linux wakes up 50–100 µs late, more under load; the short spin keeps the
    start of each step within tens of microseconds of its deadline for ~2 % of one core.
    """

    def __init__(self, spin_s: float = 0.0005) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t_s:
            pass


@dataclass(frozen=True)
class LoopStats:
    """Timing of one run of the loop (times in ms)."""

    steps: int
    """Steps run."""
    missed_steps: int
    """Deadlines skipped because a step started more than one step late."""
    late_steps: int
    """Steps that started later than ``late_ms`` after their deadline."""
    step_ms: float
    late_ms: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    io_p50_ms: float
    """Read + command round trips of a step, median."""
    io_p99_ms: float
    callback_p99_ms: float
    duration_s: float
    realtime_priority: bool = False
    """Whether the loop ran under SCHED_FIFO."""
    retimed_steps: int = 0
    """Steps whose read found the PLC's time off the loop's (the deadlines moved to it)."""
    plc_waits: int = 0
    """Reads repeated because the PLC was behind its command grid."""

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _percentiles(values_s: np.ndarray) -> tuple[float, float, float]:
    if not len(values_s):
        return (math.nan, math.nan, math.nan)
    ms = 1000.0 * np.asarray(values_s)
    p50, p99 = np.percentile(ms, [50, 99])
    return float(p50), float(p99), float(ms.max())


class ControlLoop:
    """Run ``callback`` every ``step_s`` against ``axis``.

    :param axis: the axis, normally a :class:`~feedvib.ads.safety.SafeAxis`.
    :param callback: ``callback(state, step_index) -> velocity command``.
    :param step_s: control step, s.
    :param clock: time source; default the wall clock (a manual
        :class:`~feedvib.ads.sim_axis.SimAxis` offers ``axis.clock`` for simulated time).
    :param late_s: a step starting later than this after its deadline counts as late.
    :param stop_on_fault: raise :class:`~feedvib.errors.SafetyError` when the PLC reports a
        fault.
    :param rt_priority: run under the real-time ``SCHED_FIFO`` policy at this priority (1–99)
        while the loop runs, so a busy machine does not delay its steps; needs root or
        ``CAP_SYS_NICE`` (else the loop runs at normal priority and says so in its stats).
        The process's other Python threads run real time just below it meanwhile, and the
        garbage collector skips the objects made before the run
        (:func:`~feedvib.realtime.realtime_process`: a normal thread holding the
        interpreter lock while preempted would stall the loop).
    :param keep_plc_time: pace on the PLC's cycle counter where the axis has a command grid
        (module docstring); False paces on the PC's clock alone, as the loop did until
        2026-12-24 (``benchmarks/bench_plc_clock.py`` compares the two).
    """

    def __init__(self, axis: AxisIO, callback: Callback, step_s: float,
                 clock: Clock | None = None, late_s: float = 0.002,
                 stop_on_fault: bool = True, rt_priority: int | None = None,
                 keep_plc_time: bool = True) -> None:
        if not (math.isfinite(step_s) and step_s > 0):
            raise ConfigError(f"control step must be a positive time, got {step_s} s")
        self.axis = axis
        self.callback = callback
        self.step_s = float(step_s)
        self.clock: Clock = clock or WallClock()
        self.late_s = late_s
        self.stop_on_fault = stop_on_fault
        if rt_priority is not None and not 1 <= rt_priority <= 99:
            raise ConfigError(f"rt_priority must be in 1..99, got {rt_priority}")
        self.rt_priority = rt_priority
        self.keep_plc_time = bool(keep_plc_time)
        self.last_state: AxisState | None = None
        self.next_deadline_s: float | None = None
        """Clock time at which the step after the last one run would start: the last
        command is in force until then (wait for it before stopping)."""
        self._cycle_moved_s = 0.0
        self.timeline: np.ndarray = np.zeros((0, len(TIMELINE_COLUMNS)))
        """Per step of the last run, clock times (s) in the columns of
        :data:`TIMELINE_COLUMNS`: which phase of a late step was late."""

    def run(self, duration_s: float | None = None, steps: int | None = None) -> LoopStats:
        """Run for ``steps`` steps or ``duration_s`` seconds (one of them).

        :raises SafetyError: the PLC reports a fault (with ``stop_on_fault``).
        :raises DeviceError: the link to the PLC is lost.
        """
        if steps is None:
            if duration_s is None or not (math.isfinite(duration_s) and duration_s >= 0):
                raise ConfigError(f"the loop needs a duration ≥ 0 s, got {duration_s}")
            steps = int(round(duration_s / self.step_s))
        if steps < 0:
            raise ConfigError(f"the loop needs steps ≥ 0, got {steps}")
        in_main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _interrupt) if in_main else None
        try:
            with realtime_process(self.rt_priority) as realtime:
                return self._run(steps, realtime=realtime)
        finally:
            if in_main:
                signal.signal(signal.SIGTERM, previous)

    def _read_lag_s(self) -> float | None:
        return getattr(self.axis, "read_lag_s", None) if self.keep_plc_time else None

    def _read(self) -> AxisState:
        state = self.axis.read_state()
        previous, self.last_state = self.last_state, state
        if state.error and self.stop_on_fault:
            raise SafetyError(f"the PLC reports fault {state.error_id} "
                              f"({describe_error(state.error_id)}) at cycle "
                              f"{state.plc_cycle}; the axis is halted")
        now = self.clock.now()
        if previous is None or state.plc_cycle != previous.plc_cycle:
            self._cycle_moved_s = now
        elif now - self._cycle_moved_s > FROZEN_PLC_S:
            raise DeviceError(f"the PLC's cycle counter stood at {state.plc_cycle} for "
                              f"{now - self._cycle_moved_s:.2f} s while it answered: its task "
                              f"is not running; check the PLC")
        return state

    def _run(self, steps: int, realtime: bool) -> LoopStats:
        clock, step_s = self.clock, self.step_s
        timeline = np.zeros((steps, len(TIMELINE_COLUMNS)))
        self.timeline = timeline
        missed = late = retimed = waits = 0
        tolerance_s = PLC_CLOCK_TOLERANCE * step_s
        max_drift_s = MAX_PLC_DRIFT_STEPS * step_s
        drift = _PlcDrift(tolerance_s, max_drift_s)
        t0 = clock.now()
        k = 0  # deadline index
        done = 0
        try:
            while done < steps:
                deadline = t0 + k * step_s
                now = clock.now()
                if now > deadline + step_s:
                    # Overran a whole step: skip the deadlines that have passed.
                    behind = int((now - t0) / step_s) - k
                    missed += behind
                    k += behind
                    continue
                clock.sleep_until(deadline)
                start = clock.now()
                if start - deadline > self.late_s:
                    late += 1
                state = self._read()
                read_start, read_done = start, clock.now()
                lag_s = self._read_lag_s()
                # Behind its grid: read again at the PLC's time (a PLC whose counter stands
                # still ends the wait: _read raises; one further off than MAX_PLC_DRIFT_STEPS,
                # a counter that started anew, gets a new grid instead).
                while lag_s is not None and tolerance_s < lag_s <= max_drift_s:
                    clock.sleep_until(clock.now() + min(lag_s, step_s))
                    read_start = clock.now()
                    state = self._read()
                    read_done = clock.now()
                    lag_s = self._read_lag_s()
                    waits += 1
                t_read = clock.now()
                command = self.callback(state, done)
                t_cb = clock.now()
                self.axis.command(command)
                # When the PLC reaches the grid's next read, had it kept its rate since the
                # read (known within the read's round trip), against the next deadline.
                next_lag_s = self._read_lag_s()
                if next_lag_s is not None:
                    next_deadline = t0 + (k + 1) * step_s
                    shift_s = drift.shift_s(read_start + next_lag_s - next_deadline,
                                            read_done + next_lag_s - next_deadline)
                    if shift_s:
                        t0 += shift_s
                        retimed += 1
                timeline[done] = (deadline, start, t_read, t_cb, clock.now())
                done += 1
                k += 1
        finally:
            self.timeline = timeline[:done]  # the steps that ran, also when one raised
        duration = clock.now() - t0
        self.next_deadline_s = t0 + k * step_s
        timeline = self.timeline
        jitter = timeline[:, 1] - timeline[:, 0]
        io = (timeline[:, 2] - timeline[:, 1]) + (timeline[:, 4] - timeline[:, 3])
        compute = timeline[:, 3] - timeline[:, 2]
        j50, j99, jmax = _percentiles(jitter)
        i50, i99, _ = _percentiles(io)
        _, c99, _ = _percentiles(compute)
        return LoopStats(steps=done, missed_steps=missed, late_steps=late,
                         step_ms=1000.0 * step_s, late_ms=1000.0 * self.late_s,
                         jitter_p50_ms=j50, jitter_p99_ms=j99, jitter_max_ms=jmax,
                         io_p50_ms=i50, io_p99_ms=i99, callback_p99_ms=c99,
                         duration_s=duration, realtime_priority=realtime,
                         retimed_steps=retimed, plc_waits=waits)


class _PlcDrift:
    """When the loop's deadlines move to the PLC's time (see the module's docstring).

    After each command the grid says at which PLC cycle the next read is due, and the read
    just made says when, on the PC's clock, the PLC gets there at its rate: within the read's
    round trip, since the PLC answered at some moment of it. The PLC is behind if the next
    deadline is early even had it answered at the round trip's start, ahead if it is late even
    had it answered at the end; a slow answer is neither. One such step is as likely a PLC
    task that woke a little late and catches up at once (the virtual PLC's, on a loaded
    host: the deadlines then chattered by ±2–4 ms); two in a row on the same side move the
    deadlines, by the second one's amount.

    :param tolerance_s: a difference left alone (a read's phase in a PLC cycle jitters by one).
    :param max_s: a larger one is a grid of the past (a new one starts), not drift.
    """

    def __init__(self, tolerance_s: float, max_s: float) -> None:
        self.tolerance_s, self.max_s = tolerance_s, max_s
        self.pending_s = 0.0

    def shift_s(self, earliest_s: float, latest_s: float) -> float:
        """How far to move the deadlines after a step (0: not at all).

        :param earliest_s: when the next read is due at the PLC's time, less the next
            deadline, had the PLC answered at the start of the round trip, s.
        :param latest_s: the same had it answered at the end, s.
        """
        drift_s = (earliest_s if earliest_s > self.tolerance_s else
                   latest_s if latest_s < -self.tolerance_s else 0.0)
        if abs(drift_s) > self.max_s:
            drift_s = 0.0
        confirmed = self.pending_s * drift_s > 0.0
        self.pending_s = 0.0 if confirmed else drift_s
        return drift_s if confirmed else 0.0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")
