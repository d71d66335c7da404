"""Recording throughput: feedvib's writer and reader against the stock ``mcap`` library.

- **writer**: 200,000 axis/deflection messages through :class:`RecordingWriter` (caller
  appends to a queue; the writer thread encodes, chunks, compresses and writes), timed from
  the first ``write_*`` until ``close()`` returns with everything on disk; against the plain
  ``mcap.writer.Writer`` doing ``json.dumps`` + ``add_message`` per message on the calling
  thread. Also the caller-side cost of one ``write_axis`` (what the control loop pays).
  Target ≥ 200,000 messages/s.
- **reader**: a 1,000,000-message recording (90 % ``/axis/state`` at 1 kHz, 10 %
  ``/deflection``) into DataFrames with :func:`load_recording`, against the naive
  ``make_reader(...).iter_messages()`` + ``json.loads`` per message into DataFrames (stopped
  after ``NAIVE_BUDGET_S``; its rate is over what it read). Target ≥ 1,000,000 rows/s.

- **ADS + camera, 60 s**: the virtual PLC in its own process (real ADS on loopback, 1 ms
  task) streaming the virtual camera as MJPEG at the reference rig's 120 fps; the recorder
  runs the ``moves`` program at the 20 ms control rate and tracks the stream. Targets: zero
  dropped axis samples, frames at ≥ 90 % of the camera rate, camera-to-truth time alignment
  within one frame (the simulator's true deflection, polled in the PLC process, is the
  reference). No stock alternative exists for this one; the numbers are absolute.

The machine's speed matters: ``cpu_reference_s`` times a fixed pure-Python loop (≈0.15 s on
an unloaded modern core), and ``load_average`` is recorded, so results from a shared machine
can be read in proportion.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from feedvib.config import reference_rig
from feedvib.recording import RecordingWriter, load_recording

WRITER_MESSAGES = 200_000
READER_MESSAGES = 1_000_000
NAIVE_BUDGET_S = 120.0
WRITER_TARGET = 200_000
READER_TARGET = 1_000_000


def _samples(n_axis: int, seed: int = 0) -> tuple[list[tuple], list[tuple]]:
    """Realistic axis samples (µm encoder, 1 mm/s-µm velocity) and 120 Hz frames."""
    rng = np.random.default_rng(seed)
    cycles = np.arange(n_axis)
    t = cycles / 1000
    pos = np.round(250 + 200 * np.sin(2 * np.pi * 0.1 * t) + rng.normal(0, 0.002, n_axis), 3)
    vel = np.round(np.gradient(pos, 0.001) + rng.normal(0, 0.5, n_axis), 3)
    cmd = np.round(vel / 10) * 10
    axis = list(zip(t.tolist(), cycles.tolist(), pos.tolist(), vel.tolist(), cmd.tolist(),
                    strict=True))
    n_frames = n_axis // 9
    tf = np.round(np.arange(n_frames) / 120 * 1000) / 1000
    y = 0.5 * np.sin(2 * np.pi * 12 * tf) + rng.normal(0, 0.005, n_frames)
    frames = [(a, b, "camera", 1.0, 0.008) for a, b in zip(tf.tolist(), y.tolist(), strict=True)]
    return axis, frames


def _interleave(axis: list[tuple], frames: list[tuple]) -> list[tuple[int, tuple]]:
    out = [(0, s) for s in axis] + [(1, f) for f in frames]
    out.sort(key=lambda item: item[1][0])
    return out


def _feedvib_write(path: Path, stream: list[tuple[int, tuple]]) -> tuple[float, float]:
    start = time.perf_counter()
    call_times = []
    with RecordingWriter(path, reference_rig(), force=True) as writer:
        for i, (kind, s) in enumerate(stream):
            if kind == 0:
                if i % 1000 == 0:
                    t0 = time.perf_counter()
                    writer.write_axis(*s)
                    call_times.append(time.perf_counter() - t0)
                else:
                    writer.write_axis(*s)
            else:
                writer.write_deflection(*s)
    return time.perf_counter() - start, float(np.percentile(call_times, 99))


def _mcap_write(path: Path, stream: list[tuple[int, tuple]]) -> float:
    from mcap.writer import Writer

    from feedvib.recording import schema as sc

    start = time.perf_counter()
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        ids = []
        for spec in (sc.AXIS, sc.DEFLECTION):
            sid = writer.register_schema(spec.schema_name, "jsonschema", spec.json_schema())
            ids.append(writer.register_channel(spec.topic, "json", sid))
        for kind, s in stream:
            fields = sc.AXIS.fields if kind == 0 else sc.DEFLECTION.fields
            ns = round(s[0] * 1e9)
            writer.add_message(ids[kind], ns, json.dumps(dict(zip(fields, s, strict=True)))
                               .encode(), ns)
        writer.finish()
    return time.perf_counter() - start


def _naive_read(path: Path) -> tuple[int, float, float]:
    """Rows read, seconds, and seconds until the first message (the library reads every
    chunk's message index before it yields one)."""
    from mcap.reader import make_reader

    start = time.perf_counter()
    first = None
    rows: dict[str, list] = {"/axis/state": [], "/deflection": []}
    n = 0
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if first is None:
                first = time.perf_counter() - start
            rows.setdefault(channel.topic, []).append(json.loads(message.data))
            n += 1
            if n % 10_000 == 0 and time.perf_counter() - start > NAIVE_BUDGET_S:
                break
    frames = {topic: pd.DataFrame(r) for topic, r in rows.items()}
    assert sum(len(f) for f in frames.values()) == n
    return n, time.perf_counter() - start, first or 0.0


_PLC = """
import signal, sys, threading, time
import numpy as np
from feedvib.config import reference_rig
from feedvib.rig.plc import VirtualPlc

stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *args: stop.set())
samples = []
with VirtualPlc(reference_rig(), port=int(sys.argv[2]), mjpeg_port=int(sys.argv[3]),
                rt_priority=20) as plc:
    print(plc.mjpeg_url, flush=True)
    while not stop.is_set():
        _, outputs, _, deflection = plc.snapshot()
        samples.append((outputs.cycle, deflection))
        time.sleep(0.002)
np.save(sys.argv[1], np.array(samples))
"""


def _ads_camera(tmp_path: Path, duration_s: float = 60.0) -> dict:
    import dataclasses
    import signal
    import subprocess
    import sys

    from feedvib.ads import PyadsAxis
    from feedvib.recording.inspect import inspect_recording
    from feedvib.recording.programs import make_program
    from feedvib.recording.recorder import CameraThread, PlcClock, record_axis
    from feedvib.vision.camera_model import CameraModel
    from feedvib.vision.sources import VideoCaptureSource
    from feedvib.vision.track import DeflectionTracker

    config = reference_rig()
    path, truth_file = tmp_path / "ads.mcap", tmp_path / "truth.npy"
    plc = subprocess.Popen([sys.executable, "-c", _PLC, str(truth_file), "48990", "8109"],
                           stdout=subprocess.PIPE, text=True)
    try:
        url = plc.stdout.readline().strip()
        client = config.replace(ads=dataclasses.replace(config.ads, ip="127.0.0.1:48990"))
        model = CameraModel.default()
        with RecordingWriter(path, client, camera=model.to_dict()) as writer:
            camera = CameraThread(VideoCaptureSource(url), DeflectionTracker(model),
                                  PlcClock(0.001), writer, latency_s=0.0,
                                  period_s=1.0 / config.sensors.camera_fps)
            result = record_axis(PyadsAxis(client, rt_priority=20, timeout_s=0.08).open(),
                                 client, make_program("moves", client,
                                                      np.random.default_rng(0)),
                                 duration_s, writer, camera=camera, rt_priority=20)
    finally:
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=30)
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
        "camera_rate_hz": round(report["channels"]["/deflection"]["rate_hz"], 2),
        "camera_target_hz": fps,
        "failed_frames": result["failed_frames"],
        "camera_latency_median_ms": round(1000 * result["camera_latency_median_s"], 2),
        "alignment_lag_ms": round(1000 * lag, 2),
        "alignment_correlation": round(float(np.corrcoef(y_cam[inside], matched)[0, 1]), 3),
        "one_frame_ms": round(1000 / fps, 2),
    }
    out["passed"] = bool(out["dropped_axis_samples"] == 0 and out["loop_missed_steps"] == 0
                         and out["camera_rate_hz"] >= 0.9 * fps and abs(lag) < 1 / fps)
    return out


def _cpu_reference() -> float:
    start = time.perf_counter()
    sum(range(10_000_000))
    return time.perf_counter() - start


def run() -> dict:
    result: dict = {"cpu_reference_s": round(_cpu_reference(), 3),
                    "load_average": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        axis, frames = _samples(int(WRITER_MESSAGES * 0.9))
        stream = _interleave(axis, frames)
        n_write = len(stream)
        t_feedvib, call_p99 = _feedvib_write(tmp_path / "w.mcap", stream)
        t_mcap = _mcap_write(tmp_path / "w_mcap.mcap", stream)
        check = load_recording(tmp_path / "w.mcap")
        assert list(check.axis.itertuples(index=False, name=None)) == axis
        result["writer"] = {
            "messages": n_write,
            "feedvib_msgs_per_s": round(n_write / t_feedvib),
            "mcap_writer_msgs_per_s": round(n_write / t_mcap),
            "speedup": round(t_mcap / t_feedvib, 2),
            "write_axis_call_p99_us": round(1e6 * call_p99, 2),
            "file_mb": round((tmp_path / "w.mcap").stat().st_size / 1e6, 2),
            "mcap_writer_file_mb": round((tmp_path / "w_mcap.mcap").stat().st_size / 1e6, 2),
            "target_msgs_per_s": WRITER_TARGET,
        }
        del stream, axis, frames, check

        axis, frames = _samples(int(READER_MESSAGES * 0.9), seed=1)
        big = tmp_path / "big.mcap"
        with RecordingWriter(big, reference_rig()) as writer:
            for s in axis:
                writer.write_axis(*s)
            for f in frames:
                writer.write_deflection(*f)
        n_read = len(axis) + len(frames)
        start = time.perf_counter()
        rec = load_recording(big)
        t_read = time.perf_counter() - start
        assert len(rec.axis) == len(axis) and len(rec.deflection) == len(frames)
        assert rec.axis["position_mm"].iloc[-1] == axis[-1][2]
        naive_n, naive_t, naive_first = _naive_read(big)
        result["reader"] = {
            "messages": n_read,
            "file_mb": round(big.stat().st_size / 1e6, 2),
            "feedvib_rows_per_s": round(n_read / t_read),
            "feedvib_s": round(t_read, 3),
            "naive_rows_per_s": round(naive_n / naive_t),
            "naive_rows_read": naive_n,
            "naive_first_message_s": round(naive_first, 2),
            "speedup": round((n_read / t_read) / (naive_n / naive_t), 1),
            "target_rows_per_s": READER_TARGET,
        }
        result["ads_camera_60s"] = _ads_camera(tmp_path)
    result["passed"] = bool(result["writer"]["feedvib_msgs_per_s"] >= WRITER_TARGET
                            and result["reader"]["feedvib_rows_per_s"] >= READER_TARGET
                            and result["ads_camera_60s"]["passed"])
    result["target"] = (f"writer ≥ {WRITER_TARGET:,} msg/s to disk; reader ≥ "
                        f"{READER_TARGET:,} rows/s into DataFrames; 60 s over ADS with the "
                        f"camera: 0 dropped axis samples, ≥ 90 % of the camera rate, "
                        f"alignment within one frame")
    return result


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
