"""The PLC program of the simulated rig: the task of the ADS contract (docs/design.md §5).

:class:`PlcProgram` is the PLC task, one call of :meth:`~PlcProgram.cycle` per 1 ms PLC
cycle, with no I/O and no clock of its own. It does what ``plc/MAIN.TcPOU`` does on a real
axis: counts cycles, runs the heartbeat watchdog, latches faults, clamps the command with
:func:`feedvib.safety.clamp_velocity` and drives the simulated axis
(:class:`~feedvib.plant.dynamics.BatchPlant` stepped one cycle at a time) and its deflection
sensor (:class:`~feedvib.plant.sensors.FrameSensor`). :class:`~feedvib.ads.sim_axis.SimAxis`
runs it in-process; :class:`~feedvib.rig.plc.VirtualPlc` serves it over ADS in real time.

Fault semantics (same as the TwinCAT program): a fault (watchdog, soft limit, bad command;
and, on the virtual rig only, the hard end stop) latches ``bError``/``nErrorId`` and halts the
axis (command 0, ramped by the drive's acceleration limit). It is cleared by a cycle with
``bEnable`` FALSE. A disabled drive is held at zero velocity (a controlled stop, then
standstill). Error ids: :mod:`feedvib.plc.symbols`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import DeviceError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION, OUT_POSITION, OUT_VELOCITY
from feedvib.plant.params import PlantBatchParams
from feedvib.plant.sensors import FrameSensor
from feedvib.plc.symbols import (
    ERROR_BAD_COMMAND,
    ERROR_END_STOP,
    ERROR_NONE,
    ERROR_SOFT_LIMIT,
    ERROR_WATCHDOG,
    SAMPLE_COLUMNS,
    SAMPLE_SLOTS,
    cycle_reached,
)
from feedvib.safety import Braking, clamp_velocity, stopping_speed_mm_s

log = logging.getLogger(__name__)

_UDINT_MASK = 0xFFFFFFFF
_MOVING_MM_S = 1.0
"""Speed above which the axis counts as moving (for the soft-limit test), mm/s."""


@dataclass
class PlcInputs:
    """PC→PLC variables (written over ADS)."""

    set_velo_mm_s: float = 0.0
    enable: bool = False
    heartbeat: int = 0
    command_cycle: int = 0
    """First cycle that drives ``set_velo_mm_s`` (0: at once; see feedvib.plc.symbols)."""


@dataclass
class PlcOutputs:
    """PLC→PC variables (read over ADS)."""

    position_mm: float = 0.0
    velocity_mm_s: float = 0.0
    cycle: int = 0
    deflection_mm: float = 0.0
    error: bool = False
    error_id: int = ERROR_NONE


class PlcProgram:
    """The PLC task on the simulated rig, one :meth:`cycle` per PLC cycle.

    :param config: the rig (plant, sensors, limits, timing).
    :param params: plant parameters of the single rig (default: the rig's nominal ones).
    :param position_mm: start position (default: middle of the soft limits).
    :param seed: seed of the sensor noise.
    :param batch_cycles: let :meth:`run` step plain spans of cycles at once (same result).
    """

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None,
                 position_mm: float | None = None, seed: int = 0,
                 batch_cycles: bool = True) -> None:
        self.config = config
        self.dt_s = config.timing.plc_cycle_s
        self._batch_max = config.timing.cycles_per_step if batch_cycles else 1
        self._batch_plants: dict[int, BatchPlant] = {}
        self._all_cycles = np.arange(self._batch_max + 1)
        self.plant = BatchPlant.from_config(config, params, cycles_per_step=1)
        if self.plant.batch_size != 1:
            raise DeviceError("the virtual PLC drives exactly one rig (batch size 1)")
        limits = config.limits
        start = 0.5 * (limits.soft_min_mm + limits.soft_max_mm) if position_mm is None \
            else float(position_mm)
        self.plant.reset(start)
        self.sensor = FrameSensor(config.sensors, self.dt_s, 1, 1)
        self.rng = np.random.default_rng(seed)
        self.inputs = PlcInputs()
        self.outputs = PlcOutputs()
        self.samples = np.full((SAMPLE_SLOTS, len(SAMPLE_COLUMNS)), np.nan)
        """The sample ring buffer (``MAIN.aSamples``): row ``cycle % SAMPLE_SLOTS`` holds
        (cycle, position, velocity, deflection) as published in that cycle and the drive's
        command over the cycle that ended there (:data:`~feedvib.plc.symbols.SAMPLE_COLUMNS`);
        NaN before."""
        self._last_heartbeat = 0
        self._heartbeat_age = 0
        """PLC cycles since the heartbeat last changed (counted, not summed: no drift)."""
        self._watchdog_cycles = round(config.limits.watchdog_s / self.dt_s)
        self._was_enabled = False
        self._latched_mm_s = 0.0
        """The command the drive follows: ``set_velo`` as of its command cycle."""
        self._seen_command_cycle = 0
        self.late_commands = 0
        """Scheduled commands that arrived after their command cycle (applied on arrival, a
        cycle or more late): the PC's write took longer than ``timing.command_lead_s``."""
        self.command_slip_cycles = 0
        """PLC cycles by which scheduled commands took over off the control-step grid, in all:
        each one's |cycles since the previous one took over − cycles per step|, counted when
        under a step (late writes and schedules anchored anew; a whole missed step is not a
        slip). The drive followed the previous command that many cycles too long or short."""
        self._step_cycles = config.timing.cycles_per_step
        self._applied_schedule = 0
        self._applied_at: int | None = None
        self._target_mm_s = 0.0
        self._no_frames = np.zeros((1, 0))
        # The PLC re-clamps every cycle, so its reaction time is one cycle.
        self._braking = Braking.of_params(self.plant.params, self.dt_s)
        self._free_mm = self._free_distance_mm()
        self._publish()
        # The start state is a published cycle too: a recording that starts at once logs the
        # axis at rest from cycle 0 on.
        out = self.outputs
        self.samples[out.cycle % SAMPLE_SLOTS] = (out.cycle, out.position_mm, out.velocity_mm_s,
                                                  out.deflection_mm, 0.0)

    # -- the task ---------------------------------------------------------------------------

    def cycle(self) -> None:
        """One PLC cycle: watchdog, faults, clamp, one plant cycle, outputs."""
        inp, out, limits = self.inputs, self.outputs, self.config.limits
        enable = bool(inp.enable)
        if not enable:
            # A disabled cycle resets latched faults (the PC's way to acknowledge them).
            out.error, out.error_id = False, ERROR_NONE
        elif not self._was_enabled:
            self._heartbeat_age = 0  # the watchdog starts counting at enable
        self._was_enabled = enable

        if inp.heartbeat != self._last_heartbeat:
            self._last_heartbeat = inp.heartbeat
            self._heartbeat_age = 0
        else:
            self._heartbeat_age += 1
        if enable and self._heartbeat_age > self._watchdog_cycles:
            self._fault(ERROR_WATCHDOG)

        # The cycle this call runs publishes nCycle + 1: it drives the written command once
        # that reaches the command cycle (a PLC's cycle counts up first, then acts).
        this_cycle = (out.cycle + 1) & _UDINT_MASK
        scheduled = int(inp.command_cycle) & _UDINT_MASK
        if not enable:
            self._latched_mm_s = 0.0  # a new enable never resumes an old command
            self._applied_schedule, self._applied_at = 0, None
        elif scheduled == 0 or cycle_reached(this_cycle, scheduled):
            self._count_late(this_cycle, scheduled)
            self._count_slip(this_cycle, scheduled)
            self._latched_mm_s = float(inp.set_velo_mm_s)
        elif ((scheduled - this_cycle) & _UDINT_MASK) > self._watchdog_cycles:
            # Held this long, the drive would follow an old command while the heartbeat says
            # the PC is in control.
            self._fault(ERROR_BAD_COMMAND)
        self._seen_command_cycle = scheduled
        raw = self._latched_mm_s
        if not math.isfinite(raw):
            raw = 0.0
            if enable:
                self._fault(ERROR_BAD_COMMAND)
        position = float(self.plant.position_mm[0])
        velocity = float(self.plant.velocity_mm_s[0])
        if enable:
            beyond_max = position > limits.soft_max_mm and (raw > 0 or velocity > _MOVING_MM_S)
            beyond_min = position < limits.soft_min_mm and (raw < 0 or velocity < -_MOVING_MM_S)
            if beyond_max or beyond_min:
                self._fault(ERROR_SOFT_LIMIT)

        if enable and not out.error:
            vmax = limits.velocity_mm_s
            if (abs(raw) <= vmax and abs(velocity) <= vmax
                    and limits.soft_min_mm + self._free_mm <= position
                    <= limits.soft_max_mm - self._free_mm):
                target = raw  # far from the limits the clamp is the identity (see below)
            else:
                target = float(clamp_velocity(
                    raw, position, limits, self._braking, velocity,
                    float(self.plant.loop_acceleration_mm_s2[0])))
        else:
            target = 0.0  # halt: the drive ramps down at its acceleration limit
        self._target_mm_s = target
        # One-cycle steps expose frames only at the cycle's end (offset 1), or at its start on
        # the very first cycle (offset 0): read the deflection from the state rather than
        # asking the plant for samples, which costs more than the step itself.
        frames = self.sensor.request()
        if frames.size:
            before = self.plant.deflection_mm.copy() if frames[0] == 0 else None
            self.plant.step_one(target)
            after = self.plant.deflection_mm
            values = np.stack([before if f == 0 else after for f in frames], axis=1)
            self.sensor.push(values, self.rng)
        else:
            self.plant.step_one(target)
            self.sensor.push(self._no_frames, self.rng)
        if self.plant.end_stop_hit[0] and enable:
            self._fault(ERROR_END_STOP)
        out.cycle = (out.cycle + 1) & _UDINT_MASK
        self._publish()
        self.samples[out.cycle % SAMPLE_SLOTS] = (out.cycle, out.position_mm, out.velocity_mm_s,
                                                  out.deflection_mm, target)

    def _free_distance_mm(self) -> float:
        """Distance from a soft limit beyond which the clamp never binds.

        The stop-before-limit speed grows with the distance and shrinks with the speed and the
        drive's acceleration toward the limit, so once it reaches the velocity limit at full
        speed and acceleration it does so at any: commands within the velocity limit pass
        unchanged. Found by bisection on :func:`feedvib.safety.stopping_speed_mm_s` itself, so
        the shortcut can not drift from the rule it skips (it only saves the PLC a numpy call
        per cycle).
        """
        vmax = self.config.limits.velocity_mm_s
        # The stopping speed only falls as the speed or acceleration toward the limit grows.
        worst_acceleration = self._braking.worst_acceleration_mm_s2

        def binds(d: float) -> bool:
            return float(stopping_speed_mm_s(d, vmax, worst_acceleration,
                                             self._braking)) < vmax

        lo, hi = 0.0, 1.0
        while binds(hi):
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if binds(mid) else (lo, mid)
        return hi + 1e-6  # a nanometre more, so that rounding of the distance can not bind

    def run(self, n_cycles: int) -> None:
        """Run ``n_cycles`` PLC cycles with the current inputs.

        Spans in which every cycle would take the plain path (enabled, no fault, a finite
        command within the velocity limit, the watchdog far from tripping, the axis far
        enough from the soft limits that the clamp can not bind) are stepped as one
        multi-cycle plant step: the same cycles, computed at once (tested equal to
        :meth:`cycle` one by one). Everything else runs cycle by cycle.
        """
        n = int(n_cycles)
        while n > 0:
            k = min(n, self._batch_max)
            if k > 1 and self._plain_for(k):
                self._run_plain(k)
                n -= k
            else:
                self.cycle()
                n -= 1

    def _plain_for(self, k: int) -> bool:
        """Whether the next ``k`` cycles would all take the plain path of :meth:`cycle`."""
        inp, limits = self.inputs, self.config.limits
        if not (inp.enable and self._was_enabled) or self.outputs.error:
            return False
        raw, vmax = self._span_command(k), limits.velocity_mm_s
        if raw is None or not (math.isfinite(raw) and abs(raw) <= vmax):
            return False
        velocity = float(self.plant.velocity_mm_s[0])
        if abs(velocity) > vmax:
            return False
        changed = inp.heartbeat != self._last_heartbeat
        if (k - 1 if changed else self._heartbeat_age + k) > self._watchdog_cycles:
            return False
        # The velocity moves monotonically toward (a friction-reduced) command, so the axis
        # travels at most max(|v|, |command|) per second in the span (+1 mm/s of margin).
        reach = (max(abs(velocity), abs(raw)) + 1.0) * k * self.dt_s
        position = float(self.plant.position_mm[0])
        return (limits.soft_min_mm + self._free_mm + reach <= position
                <= limits.soft_max_mm - self._free_mm - reach)

    def _count_late(self, this_cycle: int, scheduled: int) -> None:
        """Count a scheduled command latched in ``this_cycle`` past its own, on its first
        sight (its write arrived after its command cycle)."""
        if scheduled not in (0, self._seen_command_cycle) and this_cycle != scheduled:
            self.late_commands += 1

    def _count_slip(self, this_cycle: int, scheduled: int) -> None:
        """Add a scheduled command's distance from the step grid as it takes over in
        ``this_cycle`` (an immediate command, 0, starts the grid anew)."""
        if scheduled == 0:
            self._applied_schedule, self._applied_at = 0, None
            return
        if scheduled == self._applied_schedule:
            return  # in force already
        if self._applied_at is not None:
            slip = abs(((this_cycle - self._applied_at) & _UDINT_MASK) - self._step_cycles)
            if slip < self._step_cycles:
                self.command_slip_cycles += slip
        self._applied_schedule, self._applied_at = scheduled, this_cycle

    def _span_command(self, k: int) -> float | None:
        """The command the next ``k`` (enabled) cycles drive, if it is one for all of them:
        None when a scheduled command takes over inside the span or lies past the watchdog."""
        inp = self.inputs
        first = (self.outputs.cycle + 1) & _UDINT_MASK
        scheduled = int(inp.command_cycle) & _UDINT_MASK
        if scheduled == 0 or cycle_reached(first, scheduled):
            return float(inp.set_velo_mm_s)
        last = (first + k - 1) & _UDINT_MASK
        ahead = (scheduled - last) & _UDINT_MASK
        if cycle_reached(last, scheduled) or ahead + k - 1 > self._watchdog_cycles:
            return None
        return self._latched_mm_s

    def _run_plain(self, k: int) -> None:
        """``k`` plain cycles at once (see :meth:`run`)."""
        inp = self.inputs
        raw = self._span_command(k)
        assert raw is not None, "run() checked the span with _plain_for"
        scheduled = int(inp.command_cycle) & _UDINT_MASK
        first = (self.outputs.cycle + 1) & _UDINT_MASK
        if scheduled == 0 or cycle_reached(first, scheduled):
            self._count_late(first, scheduled)
            self._count_slip(first, scheduled)
        self._seen_command_cycle = scheduled
        self._latched_mm_s = raw
        if inp.heartbeat != self._last_heartbeat:
            self._last_heartbeat = inp.heartbeat
            self._heartbeat_age = k - 1  # 0 in the first cycle, then one more per cycle
        else:
            self._heartbeat_age += k
        self._target_mm_s = raw
        plant = self._batch_plants.get(k)
        if plant is None:
            plant = BatchPlant(self.plant.params, self.dt_s, k, self.plant.stroke_mm)
            self._batch_plants[k] = plant
        plant.state = self.plant.state
        samples = plant.step_one(raw, self._all_cycles[: k + 1])
        self.plant.state = plant.state
        self.plant.end_stop_hit = plant.end_stop_hit
        deflection = samples[:, OUT_DEFLECTION]  # at the start of cycle j and at its end j+1
        sensed = np.empty(k)
        for j in range(k):
            frames = self.sensor.request()
            if frames.size:
                values = np.array([[deflection[j + int(f)] for f in frames]])
                self.sensor.push(values, self.rng)
            else:
                self.sensor.push(self._no_frames, self.rng)
            sensed[j] = self.sensor.value[0]
        first = self.outputs.cycle + 1
        self.outputs.cycle = (self.outputs.cycle + k) & _UDINT_MASK
        self._publish()
        # The buffer as cycle() would have filled it, one row per cycle of the span.
        resolution = self.config.sensors.encoder_resolution_mm
        cycles = (first + np.arange(k)) & _UDINT_MASK
        rows = np.column_stack([
            cycles, np.round(samples[1:, OUT_POSITION] / resolution) * resolution,
            samples[1:, OUT_VELOCITY], sensed, np.full(k, raw)])
        self.samples[cycles % SAMPLE_SLOTS] = rows

    def _fault(self, error_id: int) -> None:
        out = self.outputs
        if not out.error:  # the first fault wins, like the TwinCAT program
            out.error, out.error_id = True, error_id
            log.info("virtual PLC fault %d at cycle %d", error_id, out.cycle)  # the PC reads it

    def _publish(self) -> None:
        out = self.outputs
        # Encoder reading, as quantize_position() but on a Python float (called every cycle).
        resolution = self.config.sensors.encoder_resolution_mm
        out.position_mm = round(float(self.plant.position_mm[0]) / resolution) * resolution
        out.velocity_mm_s = float(self.plant.velocity_mm_s[0])
        out.deflection_mm = float(self.sensor.value[0])

    # -- truth, for the camera renderer and for tests -------------------------------------------

    @property
    def true_position_mm(self) -> float:
        return float(self.plant.position_mm[0])

    @property
    def true_deflection_mm(self) -> float:
        return float(self.plant.deflection_mm[0])

    @property
    def clamped_command_mm_s(self) -> float:
        """The command the drive got in the last cycle (after the PLC's clamp and faults)."""
        return self._target_mm_s

    def reset(self, position_mm: float) -> None:
        """Put the axis at rest at ``position_mm`` (the clock and faults are kept)."""
        self.plant.reset(float(position_mm))
        self._publish()
