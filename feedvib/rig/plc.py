"""The virtual PLC: the ADS contract of DESIGN.md §5 running on the simulated rig.

Two layers, physics separate from I/O:

- :class:`PlcProgram` — the PLC task, one call of :meth:`~PlcProgram.cycle` per 1 ms PLC
  cycle, with no I/O and no clock of its own. It does what ``plc/MAIN.TcPOU`` does on a real
  axis: counts cycles, runs the heartbeat watchdog, latches faults, clamps the command with
  :func:`feedvib.safety.clamp_velocity` and drives the simulated axis
  (:class:`~feedvib.rig.plant.BatchPlant` stepped one cycle at a time) and its deflection
  sensor (:class:`~feedvib.rig.sensors.FrameSensor`). :class:`~feedvib.ads.sim_axis.SimAxis`
  runs it in-process.
- :class:`VirtualPlc` — an ADS server on loopback (built on ``pyads.testserver``) that exposes
  the program's variables under the rig's symbol names and runs the task in real time, plus,
  optionally, the virtual camera as an MJPEG stream (:mod:`feedvib.rig.mjpeg`).

Fault semantics (same as the TwinCAT program): a fault (watchdog, soft limit, bad command,
end stop) latches ``bError``/``nErrorId`` and halts the axis (command 0, ramped by the drive's
acceleration limit). It is cleared by a cycle with ``bEnable`` FALSE. A disabled drive is
held at zero velocity (a controlled stop, then standstill).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from feedvib.ads.symbols import (
    ERROR_BAD_COMMAND,
    ERROR_END_STOP,
    ERROR_NONE,
    ERROR_SOFT_LIMIT,
    ERROR_WATCHDOG,
)
from feedvib.config import RigConfig
from feedvib.errors import DeviceError
from feedvib.rig.plant import OUT_DEFLECTION, BatchPlant, PlantBatchParams
from feedvib.rig.sensors import FrameSensor, quantize_position
from feedvib.safety import clamp_velocity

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
    """

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None,
                 position_mm: float | None = None, seed: int = 0) -> None:
        self.config = config
        self.dt_s = config.timing.plc_cycle_s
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
        self._last_heartbeat = 0
        self._heartbeat_age_s = 0.0
        self._was_enabled = False
        self._target_mm_s = 0.0
        self._cmd = np.zeros(1)
        self._no_frames = np.zeros((1, 0))
        self._accel = float(self.plant.params.accel_limit_mm_s2[0])
        self._tau = float(self.plant.params.tau_v_s[0])
        # Re-clamped every cycle, the stop-before-limit rule acts like a position controller
        # with gain 1/(τ + reaction) on a drive that lags by τ; it approaches the limit without
        # overshoot only when τ + reaction ≥ 4τ (critical damping); the 1 ms hold adds a little
        # phase lag, so reaction = 4τ leaves a margin.
        self._reaction_s = max(4.0 * self._tau, self.dt_s)
        self._publish()

    # -- the task ---------------------------------------------------------------------------

    def cycle(self) -> None:
        """One PLC cycle: watchdog, faults, clamp, one plant cycle, outputs."""
        inp, out, limits = self.inputs, self.outputs, self.config.limits
        enable = bool(inp.enable)
        if not enable:
            # A disabled cycle resets latched faults (the PC's way to acknowledge them).
            out.error, out.error_id = False, ERROR_NONE
        elif not self._was_enabled:
            self._heartbeat_age_s = 0.0  # the watchdog starts counting at enable
        self._was_enabled = enable

        if inp.heartbeat != self._last_heartbeat:
            self._last_heartbeat = inp.heartbeat
            self._heartbeat_age_s = 0.0
        else:
            self._heartbeat_age_s += self.dt_s
        if enable and self._heartbeat_age_s > limits.watchdog_s:
            self._fault(ERROR_WATCHDOG)

        raw = float(inp.set_velo_mm_s)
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
            target = float(clamp_velocity(raw, position, limits, self._accel, self._tau,
                                          reaction_s=self._reaction_s))
        else:
            target = 0.0  # halt: the drive ramps down at its acceleration limit
        self._target_mm_s = target
        self._cmd[0] = target
        frames = self.sensor.request()
        if frames.size:
            samples = self.plant.step(self._cmd, frames)
            self.sensor.push(samples[:, :, OUT_DEFLECTION], self.rng)
        else:
            self.plant.step(self._cmd)
            self.sensor.push(self._no_frames, self.rng)
        if self.plant.end_stop_hit[0] and enable:
            self._fault(ERROR_END_STOP)
        out.cycle = (out.cycle + 1) & _UDINT_MASK
        self._publish()

    def run(self, n_cycles: int) -> None:
        """Run ``n_cycles`` PLC cycles with the current inputs."""
        for _ in range(int(n_cycles)):
            self.cycle()

    def _fault(self, error_id: int) -> None:
        out = self.outputs
        if not out.error:  # the first fault wins, like the TwinCAT program
            out.error, out.error_id = True, error_id
            log.warning("virtual PLC fault %d at cycle %d", error_id, out.cycle)

    def _publish(self) -> None:
        out = self.outputs
        out.position_mm = float(quantize_position(self.plant.position_mm[0],
                                                  self.config.sensors.encoder_resolution_mm))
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
