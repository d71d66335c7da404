"""``SimAxis``: the simulated rig behind the :class:`~feedvib.ads.axis.AxisIO` interface.

It runs the virtual PLC's task (:class:`~feedvib.plc.program.PlcProgram`: watchdog, faults, the
PLC's clamp, the plant at 1 ms cycles and the deflection sensor) in-process, without ADS.
Two clocks:

- **manual** (default): simulated time passes only in :meth:`SimAxis.advance`, so a run is
  deterministic and as fast as the CPU allows. :attr:`SimAxis.clock` hands a
  :class:`~feedvib.ads.loop.ControlLoop` a clock whose "sleep" advances the simulation.
- **real time** (``realtime=True``): every call first catches up with the wall clock, one PLC
  cycle per elapsed millisecond, so a stalled caller trips the watchdog like on hardware.

Example::

    axis = SimAxis(reference_rig(), position_mm=100.0)
    with SafeAxis(axis, axis.config) as safe:
        safe.enable()
        for _ in range(50):
            state = safe.read_state()
            safe.command(200.0)
            axis.advance(0.02)
"""

from __future__ import annotations

import math
import time

from feedvib.ads.axis_io import AxisBase, AxisState, sample_rows
from feedvib.ads.cycles import CommandSchedule, CycleCounter
from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.plant.params import PlantBatchParams
from feedvib.plc.program import PlcProgram
from feedvib.plc.symbols import uses_ads_deflection


class SimAxis(AxisBase):
    """An in-process simulated axis.

    :param config: the rig.
    :param params: plant parameters of the one rig (default: nominal).
    :param position_mm: start position (default: middle of the soft limits).
    :param seed: seed of the deflection sensor's noise.
    :param realtime: follow the wall clock instead of :meth:`advance`.
    :param deflection: report the PLC's deflection sensor in :attr:`AxisState.deflection_mm`;
        default: when the rig's ``ads.deflection_source`` is an ADS symbol, else NaN (camera).
    :param sample_buffer: serve the PLC's sample buffer in :attr:`AxisState.samples`; False
        is a PLC without it (as ``VirtualPlc(sample_buffer=False)``).
    :param command_cycle: schedule every command on the PLC's command cycle, the read cycle
        + ``timing.command_lead_s`` on a grid of whole steps, as
        :class:`~feedvib.ads.axis.PyadsAxis` does with the shipped PLC program, so a run here
        has the timing of one over ADS; False applies each command on the next cycle.
    """

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None,
                 position_mm: float | None = None, seed: int = 0, realtime: bool = False,
                 deflection: bool | None = None, sample_buffer: bool = True,
                 command_cycle: bool = True) -> None:
        self.config = config
        self.sample_buffer = bool(sample_buffer)
        self.program = PlcProgram(config, params, position_mm, seed)
        self.realtime = bool(realtime)
        self.dt_s = config.timing.plc_cycle_s
        if deflection is None:
            deflection = uses_ads_deflection(config.ads.deflection_source,
                                             config.ads.symbols) is not None
        self.deflection = bool(deflection)
        self.cycles_run = 0
        self._t0 = time.perf_counter()
        self._command_mm_s = 0.0
        self._cycles = CycleCounter()
        self.schedule = (CommandSchedule(config.timing.cycles_per_step,
                                         config.timing.command_lead_cycles)
                         if command_cycle else None)
        """The command cycles (None: every command applies on the next cycle)."""
        self._read_cycle: int | None = None

    @property
    def command_lead_cycles(self) -> int:
        """The schedule's lead, or 0 without one."""
        return 0 if self.schedule is None else self.schedule.lead_cycles

    @property
    def read_lag_s(self) -> float | None:
        """See :attr:`AxisBase.read_lag_s`."""
        if self.schedule is None or self._read_cycle is None:
            return None
        lag = self.schedule.lag_cycles(self._read_cycle)
        return None if lag is None else lag * self.dt_s

    # -- time ---------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time since start, s (PLC cycles × cycle time)."""
        return self.cycles_run * self.dt_s

    def advance(self, seconds: float) -> None:
        """Run the PLC for ``seconds`` of simulated time (manual clock only)."""
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ConfigError(f"advance needs a time ≥ 0 s, got {seconds}")
        self.advance_cycles(round(seconds / self.dt_s))

    def advance_cycles(self, n_cycles: int) -> None:
        """Run ``n_cycles`` PLC cycles (manual clock only)."""
        if self.realtime:
            raise ConfigError("a real-time SimAxis follows the wall clock; do not advance it")
        self._run(n_cycles)

    def _run(self, n_cycles: int) -> None:
        self.program.run(n_cycles)
        self.cycles_run += int(n_cycles)

    def _catch_up(self) -> None:
        if self.realtime:
            due = int((time.perf_counter() - self._t0) / self.dt_s)
            if due > self.cycles_run:
                self._run(due - self.cycles_run)

    @property
    def clock(self) -> SimClock:
        """A clock for :class:`~feedvib.ads.loop.ControlLoop` that runs on simulated time."""
        return SimClock(self)

    # -- AxisIO -------------------------------------------------------------------------------

    def read_state(self) -> AxisState:
        """The PLC outputs of the last cycle."""
        self._catch_up()
        out = self.program.outputs
        cycle = self._read_cycle = self._cycles.unwrap(out.cycle)
        return AxisState(
            position_mm=out.position_mm, velocity_mm_s=out.velocity_mm_s, plc_cycle=cycle,
            deflection_mm=out.deflection_mm if self.deflection else math.nan,
            error=out.error, error_id=out.error_id, command_mm_s=self._command_mm_s,
            enabled=self.program.inputs.enable,
            samples=sample_rows(self.program.samples.ravel(), near_cycle=cycle)
            if self.sample_buffer else None)

    def command(self, velocity_mm_s: float) -> None:
        """Set the velocity command and bump the heartbeat (taken by the next PLC cycle)."""
        self._catch_up()
        inputs = self.program.inputs
        inputs.set_velo_mm_s = float(velocity_mm_s)
        inputs.heartbeat = (inputs.heartbeat + 1) & 0xFFFFFFFF
        if self.schedule is not None and self._read_cycle is not None:
            inputs.command_cycle = self.schedule.next(self._read_cycle)
        self._command_mm_s = float(velocity_mm_s)

    def enable(self) -> None:
        """Enable the drive; a latched fault is first cleared by one disabled cycle."""
        self._catch_up()
        inputs = self.program.inputs
        if self.program.outputs.error:
            inputs.enable = False
            if self.realtime:
                time.sleep(2 * self.dt_s)
                self._catch_up()
            else:
                self._run(1)
        inputs.set_velo_mm_s = 0.0
        self._command_mm_s = 0.0
        inputs.heartbeat = (inputs.heartbeat + 1) & 0xFFFFFFFF
        self._apply_at_once()
        inputs.enable = True

    def stop(self) -> None:
        """Command zero and disable."""
        self._catch_up()
        inputs = self.program.inputs
        inputs.set_velo_mm_s = 0.0
        inputs.enable = False
        inputs.heartbeat = (inputs.heartbeat + 1) & 0xFFFFFFFF
        self._apply_at_once()
        self._command_mm_s = 0.0

    def _apply_at_once(self) -> None:
        """Command cycle 0 (the PLC takes the command now) and a new grid after it."""
        self.program.inputs.command_cycle = 0
        if self.schedule is not None:
            self.schedule.reset()

    def close(self) -> None:
        """Nothing to release: the simulation stays inspectable after a ``with`` block."""


class SimClock:
    """Simulated time of a manual :class:`SimAxis`; sleeping advances the simulation."""

    def __init__(self, axis: SimAxis) -> None:
        if axis.realtime:
            raise ConfigError("a real-time SimAxis runs on the wall clock; use the default clock")
        self.axis = axis

    def now(self) -> float:
        return self.axis.time_s

    def sleep_until(self, t_s: float) -> None:
        due = math.ceil(t_s / self.axis.dt_s - 1e-9)
        if due > self.axis.cycles_run:
            self.axis.advance_cycles(due - self.axis.cycles_run)


class DriftingPlcClock:
    """The PC's clock for a manual :class:`SimAxis` whose PLC keeps its own time: what
    :class:`SimClock` is, with the PLC's clock running off the PC's (fault injection for the
    control loop, ``tests/test_ads_plc_clock.py``, ``benchmarks/bench_plc_clock.py``).

    At PC time ``t`` the PLC has run ``⌊t·rate / cycle⌋`` cycles, less the cycles of every
    pause that began by then (a stalled task resumes where it stopped, as the virtual PLC
    does); a PC that wakes late (``late``: PC time → seconds) sleeps that much longer once.

    :param sim: the simulated axis (manual clock).
    :param rate: the PLC's clock rate against the PC's (1.0005: 500 ppm fast).
    :param pauses: ``(pc_time_s, cycles)``: the PLC's task stops for that many cycles then.
    :param late: ``{pc_time_s: seconds}``: the first sleep ending at or after the time
        overshoots by the seconds.
    :param hiccups: ``(pc_time_s, cycles)``: the PLC's task stands still that long, then
        runs the cycles it missed at once (a task that woke late, catching up).
    """

    def __init__(self, sim: SimAxis, rate: float = 1.0,
                 pauses: tuple[tuple[float, int], ...] = (),
                 late: dict[float, float] | None = None,
                 hiccups: tuple[tuple[float, int], ...] = ()) -> None:
        self.sim, self.rate, self.pauses, self.hiccups = sim, rate, pauses, hiccups
        self.late = dict(late or {})
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s

    def sleep_until(self, t_s: float) -> None:
        for at_s in sorted(self.late):
            if t_s >= at_s:
                t_s += self.late.pop(at_s)
                break
        self.t_s = max(self.t_s, t_s)
        paused = sum(cycles for at_s, cycles in self.pauses if at_s <= self.t_s)
        cycle_s = self.sim.dt_s
        due = math.floor(self.t_s * self.rate / cycle_s + 1e-9) - paused
        for at_s, cycles in self.hiccups:  # stands still, then catches up at once
            if at_s <= self.t_s < at_s + cycles * cycle_s:
                due = min(due, math.floor(at_s * self.rate / cycle_s + 1e-9) - paused)
        if due > self.sim.cycles_run:
            self.sim.advance_cycles(due - self.sim.cycles_run)
