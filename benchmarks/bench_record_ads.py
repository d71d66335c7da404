"""Recording over ADS with the camera, 60 s: the must-show of issue 5 that needs a live PLC.

The virtual PLC runs in its own process (real ADS on loopback, 1 ms task) streaming the virtual
camera as MJPEG at the reference rig's 120 fps; the recorder runs the ``moves`` program at the
20 ms control rate and tracks the stream. Targets: zero dropped axis samples, frames at ≥ 90 %
of the camera rate, camera-to-truth time alignment within one frame (the simulator's true
deflection, polled in the PLC process, is the reference). No stock alternative exists for this
one; the numbers are absolute, with the load average and the share of CPU time the hypervisor
stole during the run recorded beside them (a stolen CPU delays even SCHED_FIFO threads).
Every PLC cycle is logged from the PLC's sample buffer (1 kHz); missed loop steps are
reported, and lose no sample.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from feedvib.config import reference_rig
from feedvib.recording import RecordingWriter, load_recording


def _ads_camera(tmp_path: Path, duration_s: float = 60.0) -> dict:
    import dataclasses
    import signal

    import feedvib.ads.loop as loop_module
    from feedvib.ads import PyadsAxis
    from feedvib.realtime import StealSampler, cpu_counters, steal_percent

    timelines: list[np.ndarray] = []

    class TimedLoop(loop_module.ControlLoop):
        """The recorder's loop, keeping its per-step timeline for the steal attribution."""

        def run(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN202
            try:
                return super().run(*args, **kwargs)
            finally:
                timelines.append(self.timeline)
    from feedvib.recording.camera_feed import CameraThread
    from feedvib.recording.inspect import inspect_recording
    from feedvib.recording.programs import make_program
    from feedvib.recording.recorder import record_axis
    from feedvib.recording.timebase import PlcClock
    from feedvib.rig.truth import start_truth_plc
    from feedvib.vision.camera_model import CameraModel
    from feedvib.vision.sources import open_source
    from feedvib.vision.track import DeflectionTracker

    config = reference_rig()
    path, truth_file = tmp_path / "ads.mcap", tmp_path / "truth.npy"
    cpu_before = cpu_counters()
    stock_loop, loop_module.ControlLoop = loop_module.ControlLoop, TimedLoop
    plc, address, url = start_truth_plc(truth_file)
    try:
        client = config.replace(ads=dataclasses.replace(config.ads, ip=address))
        model = CameraModel.default()
        with RecordingWriter(path, client, camera=model.to_dict()) as writer, \
                StealSampler() as steal_log:
            camera = CameraThread(open_source(url), DeflectionTracker(model),
                                  PlcClock(0.001), writer, latency_s=0.0,
                                  period_s=1.0 / config.sensors.camera_fps)
            result = record_axis(PyadsAxis(client, rt_priority=20, timeout_s=0.08).open(),
                                 client, make_program("moves", client,
                                                      np.random.default_rng(0)),
                                 duration_s, writer, camera=camera, rt_priority=20)
    finally:
        loop_module.ControlLoop = stock_loop
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=30)
    steal = steal_percent(cpu_before, cpu_counters())
    steps = np.concatenate(timelines)
    report = inspect_recording(path)
    rec = load_recording(path)
    cycles, y_true = np.load(truth_file).T
    order = np.argsort(cycles, kind="stable")
    t_true, y_true = cycles[order] / 1000, y_true[order]
    frames = rec.deflection[rec.deflection["quality"] > 0]
    t_cam, y_cam = frames["time_s"].to_numpy(), frames["deflection_mm"].to_numpy()
    inside = (t_cam > t_true[0] + 0.1) & (t_cam < t_true[-1] - 0.1)
    shifts = np.arange(-0.05, 0.05, 0.0005)
    errors = [np.mean((y_cam[inside] - np.interp(t_cam[inside] - s, t_true, y_true)) ** 2)
              for s in shifts]
    lag = float(shifts[int(np.argmin(errors))])
    matched = np.interp(t_cam[inside] - lag, t_true, y_true)
    fps = config.sensors.camera_fps
    out = {
        "duration_s": duration_s,
        "axis_samples": len(rec.axis),
        "loop_missed_steps": result["loop"]["missed_steps"],
        "loop_late_steps": result["loop"]["late_steps"],
        "loop_jitter_p99_ms": round(result["loop"]["jitter_p99_ms"], 3),
        "dropped_axis_samples": report["channels"]["/axis/state"]["dropped_samples"],
        "axis_rate_hz": result["axis_rate_hz"],
        "overrun_cycles": result.get("overrun_cycles"),
        "cpu_steal_pct": None if steal is None else round(steal, 1),
        **{k: v for k, v in steal_log.late_step_steal(steps).items() if k != "late_steps"},
        "camera_rate_hz": round(report["channels"]["/deflection"]["rate_hz"], 2),
        "camera_target_hz": fps,
        "failed_frames": result["failed_frames"],
        "camera_latency_median_ms": round(1000 * result["camera_latency_median_s"], 2),
        "alignment_lag_ms": round(1000 * lag, 2),
        "alignment_correlation": round(float(np.corrcoef(y_cam[inside], matched)[0, 1]), 3),
        "one_frame_ms": round(1000 / fps, 2),
    }
    # Missed loop steps are reported; what must be zero is the samples lost (a missed step's
    # samples come from the PLC's sample buffer).
    out["passed"] = bool(out["dropped_axis_samples"] == 0
                         and out["camera_rate_hz"] >= 0.9 * fps and abs(lag) < 1 / fps)
    return out



def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        result = _ads_camera(Path(tmp))
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    result["target"] = ("60 s over ADS with the camera: 0 dropped axis samples, ≥ 90 % of the "
                        "camera rate, alignment within one frame")
    return result


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("record_ads")
