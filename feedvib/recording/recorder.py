"""Run an excitation program against an axis and record it: the engine of ``feedvib record``.

Two ways to get the data, one file format:

- :func:`record_sim` — the embedded simulated rig stepped directly (exact plant at 1 ms PLC
  cycles, camera-like frames at the sensor's rate with its noise, drops and latency). It runs
  as fast as the CPU allows (or paced with ``realtime``), deterministic for a seed, and logs
  every PLC cycle: a 60 s recording takes seconds.
- :func:`record_axis` — any :class:`~feedvib.ads.axis.AxisIO` (the PLC over ADS, or a
  ``SimAxis``) in a real-time :class:`~feedvib.ads.loop.ControlLoop`. From a PLC with the
  sample buffer (``ads.symbols.samples``, read in every step's sum-read) every PLC cycle is
  logged: each read's rows since the last logged cycle, so a 1 ms PLC gives a 1 kHz log
  (modes up to 500 Hz, as far as the deflection sensor reaches) and a missed step loses
  nothing; only a stall longer than the buffer leaves a gap (a ``sample_buffer_overrun``
  event, counted in the summary). A PLC without the buffer gives one sample per control
  step (Nyquist 25 Hz at 20 ms). Deflection from an ADS symbol (the buffer's column, or the
  same sum-read) or from a camera tracked on its own thread
  (:class:`~feedvib.recording.camera_feed.CameraThread`), mapped onto the PLC time base
  (:mod:`feedvib.recording.timebase`).

In both, the writer (:class:`~feedvib.recording.writer.RecordingWriter`) encodes and writes
on its own thread; the control loop only appends to a queue. The command around them (options,
opening the PLC and the camera) is :mod:`feedvib.recording.session`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.recording.camera_feed import CameraThread
from feedvib.recording.programs import Program
from feedvib.recording.sample_log import SampleBufferLog
from feedvib.recording.timebase import PlcClock, cycle_time_s
from feedvib.recording.writer import RecordingWriter

VELOCITY_RESOLUTION_MM_S = 0.001
"""Resolution of the simulated drive's velocity reading, mm/s (like a real drive's estimate)."""


Progress = Callable[[dict[str, Any]], None]


# --- the simulated rig, stepped directly ---------------------------------------------------


def record_sim(config: RigConfig, program: Program, duration_s: float, writer: RecordingWriter,
               seed: int = 0, realtime: bool = False, progress: Progress | None = None,
               start_mm: float | None = None, axis_rate_hz: float | None = None
               ) -> dict[str, Any]:
    """Record the simulated rig running ``program`` for ``duration_s`` (simulated) seconds.

    :param config: the rig (nominal plant parameters are used).
    :param program: the excitation.
    :param writer: where the samples go.
    :param seed: seed of the sensor noise and frame drops.
    :param realtime: pace the simulation to the wall clock.
    :param progress: called about 4 times a second with live numbers.
    :param start_mm: start position (default the program's centre).
    :param axis_rate_hz: axis samples per second; default every PLC cycle. Must divide the
        PLC rate.
    :returns: counts and the camera latency used.
    :raises ConfigError: ``axis_rate_hz`` does not divide the PLC rate.
    """
    from feedvib.plant.dynamics import BatchPlant
    from feedvib.plant.model import OUT_DEFLECTION, OUT_POSITION, OUT_VELOCITY
    from feedvib.plant.sensors import quantize_position
    from feedvib.safety import Braking, clamp_velocity_one

    rng = np.random.default_rng(seed)
    k = config.timing.cycles_per_step
    dt = config.timing.plc_cycle_s
    step_s = config.timing.control_step_s
    plant = BatchPlant.from_config(config, cycles_per_step=k)
    braking = Braking.of_axis(config.axis, step_s)
    position0 = program.center_mm if start_mm is None else start_mm
    plant.reset(position0)
    sensors = config.sensors
    # Frame n is exposed at PLC cycle round(n / fps / dt), the clock of FrameSensor.
    frame_cycle = np.round(np.arange(int(duration_s * sensors.camera_fps) + 2)
                           / sensors.camera_fps / dt).astype(np.int64)
    res = sensors.encoder_resolution_mm
    latency = round(sensors.camera_latency_s / dt) * dt
    every = 1
    if axis_rate_hz is not None:
        ratio = 1.0 / (dt * axis_rate_hz)
        if not (ratio >= 1 and abs(ratio - round(ratio)) < 1e-9):
            raise ConfigError(f"--axis-rate must divide the PLC rate {1 / dt:g} Hz, got "
                              f"{axis_rate_hz:g}")
        every = round(ratio)
    axis_cycles = np.arange(1, k + 1)
    n_steps = int(round(duration_s / step_s))
    limits = config.limits
    counts = {"axis": 0, "frames": 0, "dropped_frames": 0, "clamped": 0}
    t_wall0 = time.monotonic()
    next_report = 0.0
    position = float(quantize_position(position0, res))
    writer.write_axis(0.0, 0, position, 0.0, 0.0)
    writer.write_event(0.0, "recording_start", {"source": "sim", **program.describe()})
    counts["axis"] += 1
    last_deflection = math.nan
    for step in range(n_steps):
        cycle0 = step * k
        t_step = cycle_time_s(cycle0, dt)
        wanted, events = program.step(t_step, position)
        for kind, data in events:
            writer.write_event(t_step, kind, data)
        velocity = float(plant.velocity_mm_s[0])
        command = clamp_velocity_one(wanted, float(plant.position_mm[0]), limits, braking,
                                     velocity, float(plant.loop_acceleration_mm_s2[0]))
        counts["clamped"] += command != wanted
        in_step = (frame_cycle > cycle0) & (frame_cycle <= cycle0 + k) if step else \
            (frame_cycle <= k)
        frame_cycles = frame_cycle[in_step] - cycle0
        sample_at = np.union1d(axis_cycles, frame_cycles)
        out = plant.step(np.array([command]), sample_cycles=sample_at)[0]
        # Axis: every PLC cycle of the step, as the PLC would report it.
        pos = quantize_position(out[:, OUT_POSITION], res)
        vel = np.round(out[:, OUT_VELOCITY] / VELOCITY_RESOLUTION_MM_S) * \
            VELOCITY_RESOLUTION_MM_S
        for j, c in enumerate(sample_at.tolist()):
            cycle = cycle0 + c
            if c >= 1 and cycle % every == 0:
                writer.write_axis(cycle_time_s(cycle, dt), cycle, float(pos[j]), float(vel[j]),
                                  command)
                counts["axis"] += 1
        # Camera: one measurement per exposed frame, stamped with its exposure time.
        if len(frame_cycles):
            index = np.searchsorted(sample_at, frame_cycles)
            true = out[index, OUT_DEFLECTION]
            noisy = true + rng.normal(0.0, sensors.camera_noise_mm, size=len(true))
            dropped = rng.random(len(true)) < sensors.camera_drop_prob
            for c, value, drop in zip(frame_cycles.tolist(), noisy.tolist(), dropped.tolist(),
                                      strict=True):
                t_frame = cycle_time_s(cycle0 + c, dt)
                if drop:
                    writer.write_deflection(t_frame, None, "sim-camera", 0.0, None)
                else:
                    writer.write_deflection(t_frame, value, "sim-camera", 1.0, latency)
                    last_deflection = value
            counts["frames"] += len(true)
            counts["dropped_frames"] += int(dropped.sum())
        position = float(pos[-1])
        if realtime:
            ahead = (step + 1) * step_s - (time.monotonic() - t_wall0)
            if ahead > 0:
                time.sleep(ahead)
        if progress is not None and time.monotonic() >= next_report:
            next_report = time.monotonic() + 0.25
            progress({"time_s": t_step, "duration_s": duration_s, "position_mm": position,
                      "deflection_mm": last_deflection, **counts,
                      "written": writer.written, "backlog": writer.backlog})
    t_end = cycle_time_s(n_steps * k, dt)
    writer.write_event(t_end, "program_end", {})
    writer.add_summary(source="sim", program=program.describe(), seed=seed,
                       camera_latency_s=latency, **counts)
    return {"source": "sim", "duration_s": t_end, "camera_latency_s": latency, **counts}


# --- a real axis (or SimAxis) in a real-time loop ------------------------------------------


def record_axis(axis: Any, config: RigConfig, program: Program, duration_s: float,
                writer: RecordingWriter, *, deflection_symbol: str | None = None,
                camera: CameraThread | None = None, clock: Any = None,
                progress: Progress | None = None, rt_priority: int | None = None
                ) -> dict[str, Any]:
    """Record an :class:`~feedvib.ads.axis.AxisIO` running ``program`` in a control loop.

    :param axis: the axis, wrapped in :class:`~feedvib.ads.safety.SafeAxis` here.
    :param deflection_symbol: log the PLC's deflection sensor under this source name: every
        cycle from the sample buffer's column when it is the contract's symbol
        (``ads.symbols.deflection``), else ``AxisState.deflection_mm`` (same sum-read) once per
        step.
    :param camera: a camera thread (started here once PLC time is known), or None.
    :param clock: the loop's clock (default the wall clock; a manual ``SimAxis`` gives its own).
    :param rt_priority: run the control loop under SCHED_FIFO at this priority (if allowed).
    :returns: loop timing, counts, how the axis was sampled (``axis_sampling``:
        ``plc_cycle`` or ``control_step``), cycles lost to buffer overruns and camera latency.
    """
    from feedvib.ads.loop import ControlLoop
    from feedvib.ads.safety import SafeAxis

    dt = config.timing.plc_cycle_s
    per_step = config.timing.cycles_per_step
    plc_clock = camera.clock if camera is not None else PlcClock(dt)
    counts = {"axis": 0, "deflection": 0}
    last_read: list[int | None] = [None]  # the cycle of the last read
    # The buffer's deflection column is the contract's symbol; another one (a rig wiring its
    # sensor elsewhere) is logged from each step's read.
    buffer_deflection = deflection_symbol is not None and \
        deflection_symbol == config.ads.symbols.deflection
    rows = SampleBufferLog(writer, dt, deflection_symbol if buffer_deflection else None)
    steps_with_gap = [0]
    next_report = [0.0]
    with SafeAxis(axis, config) as safe:
        safe.enable()

        class TimedAxis:
            """SafeAxis whose reads also feed the PLC clock estimate; everything else is the
            SafeAxis's (the loop also asks it where the command grid expects the read)."""

            def read_state(self):  # noqa: ANN202
                before = time.monotonic()
                state = safe.read_state()
                plc_clock.observe(before, time.monotonic(), state.plc_cycle)
                return state

            def __getattr__(self, name: str) -> Any:
                return getattr(safe, name)

        def step(state: Any, index: int) -> float:
            t = cycle_time_s(state.plc_cycle, dt)
            gap = None if last_read[0] is None else state.plc_cycle - last_read[0]
            if gap is not None and gap > 1.5 * per_step:
                steps_with_gap[0] += 1
            last_read[0] = state.plc_cycle
            wanted, events = program.step(t, state.position_mm)
            for kind, data in events:
                writer.write_event(t, kind, data)
            if state.samples is not None:
                counts["axis"] += rows.log(state)
                counts["deflection"] += rows.deflection_rows
                rows.deflection_rows = 0
            else:  # a PLC without the buffer: the step's own sample
                writer.write_axis(t, state.plc_cycle, state.position_mm, state.velocity_mm_s,
                                  state.command_mm_s)
                counts["axis"] += 1
            if deflection_symbol is not None and not (buffer_deflection and state.samples
                                                      is not None):
                writer.write_deflection(t, state.deflection_mm, deflection_symbol,
                                        1.0 if math.isfinite(state.deflection_mm) else 0.0, 0.0)
                counts["deflection"] += 1
            if progress is not None and time.monotonic() >= next_report[0]:
                next_report[0] = time.monotonic() + 0.25
                progress({"time_s": t, "duration_s": duration_s, "position_mm": state.position_mm,
                          "deflection_mm": camera.last_deflection_mm if camera else
                          state.deflection_mm, "axis": counts["axis"],
                          "frames": camera.frames if camera else counts["deflection"],
                          "dropped_frames": camera.failed if camera else 0,
                          "written": writer.written, "backlog": writer.backlog})
            return wanted

        timed = TimedAxis()
        timed.read_state()
        rows.start_cycle = safe.last_state.plc_cycle
        t0 = cycle_time_s(rows.start_cycle, dt)
        full_rate = safe.last_state.samples is not None
        # Said up front (and in the summary), so that a reader of a cut-off file knows which
        # band the axis and deflection channels can resolve.
        sampling = {"axis_sampling": "plc_cycle" if full_rate else "control_step",
                    "axis_rate_hz": 1.0 / (dt if full_rate else config.timing.control_step_s)}
        writer.write_event(t0, "recording_start", {"source": "axis", **sampling,
                                                   **program.describe()})
        if camera is not None:
            # Started before the loop, so that the loop runs it (and the writer) real time
            # just below itself: a camera or writer thread holding the interpreter lock while
            # preempted by another process would stall the loop (see feedvib.realtime).
            camera.start()
        try:
            stats = ControlLoop(timed, step, config.timing.control_step_s, clock=clock,
                                rt_priority=rt_priority).run(duration_s=duration_s)
        finally:
            if camera is not None:
                camera.stop()
            safe.command(0.0)
        state = safe.read_state()
        writer.write_event(cycle_time_s(state.plc_cycle, dt), "program_end", {})
    result: dict[str, Any] = {"source": "axis", "loop": stats.to_dict(), **counts, **sampling,
                              "steps_with_cycle_gap": steps_with_gap[0],
                              "clock_offset_s": plc_clock.offset_s}
    if full_rate:
        result.update(overrun_cycles=rows.overrun_cycles, overrun_gaps=rows.overrun_gaps)
    if camera is not None:
        lat = np.asarray(camera.latencies_s)
        result.update(frames=camera.frames, failed_frames=camera.failed,
                      camera_latency_median_s=float(np.median(lat)) if len(lat) else None,
                      camera_latency_max_s=float(lat.max()) if len(lat) else None)
        if camera.error is not None:
            result["camera_error"] = str(camera.error)
    writer.add_summary(**result)
    return result


__all__ = ["Progress", "record_axis", "record_sim"]
