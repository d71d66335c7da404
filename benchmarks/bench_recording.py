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

feedvib's numbers are the best of ``RUNS`` runs (every run is listed), the stock ones come
from one run (they take tens of seconds); ``*_per_cpu_s`` divides by the CPU time of the
whole process (all threads), which another process on the machine cannot steal.

(The 60 s recording over ADS with the camera is ``bench_record_ads``.)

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
RUNS = 3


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


def _cpu_reference() -> float:
    start = time.perf_counter()
    sum(range(10_000_000))
    return time.perf_counter() - start


def _timed(fn, *args) -> tuple[float, float, object]:  # noqa: ANN001
    """(wall s, CPU s of the whole process, i.e. every thread, result) of one call."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - wall, time.process_time() - cpu, out


def run() -> dict:
    """Each feedvib measurement is the best of ``RUNS`` (all are listed): on a shared machine
    a run can lose a core to another process; the CPU-time rates say what a run costs."""
    result: dict = {"cpu_reference_s": round(_cpu_reference(), 3),
                    "load_average": os.getloadavg()[0], "runs": RUNS}
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        axis, frames = _samples(int(WRITER_MESSAGES * 0.9))
        stream = _interleave(axis, frames)
        n_write = len(stream)
        runs = [_timed(_feedvib_write, tmp_path / "w.mcap", stream) for _ in range(RUNS)]
        wall, cpu, (_, call_p99) = min(runs, key=lambda r: r[0])
        t_mcap, cpu_mcap, _ = _timed(_mcap_write, tmp_path / "w_mcap.mcap", stream)
        check = load_recording(tmp_path / "w.mcap")
        assert list(check.axis.itertuples(index=False, name=None)) == axis
        result["writer"] = {
            "messages": n_write,
            "feedvib_msgs_per_s": round(n_write / wall),
            "feedvib_msgs_per_s_runs": [round(n_write / r[0]) for r in runs],
            "feedvib_msgs_per_cpu_s": round(n_write / cpu),
            "mcap_writer_msgs_per_s": round(n_write / t_mcap),
            "mcap_writer_msgs_per_cpu_s": round(n_write / cpu_mcap),
            "speedup": round(t_mcap / wall, 2),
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
        runs = [_timed(load_recording, big) for _ in range(RUNS)]
        t_read, cpu_read, rec = min(runs, key=lambda r: r[0])
        assert len(rec.axis) == len(axis) and len(rec.deflection) == len(frames)
        assert rec.axis["position_mm"].iloc[-1] == axis[-1][2]
        del rec, runs[:]
        naive_n, naive_t, naive_first = _naive_read(big)
        result["reader"] = {
            "messages": n_read,
            "file_mb": round(big.stat().st_size / 1e6, 2),
            "feedvib_rows_per_s": round(n_read / t_read),
            "feedvib_rows_per_cpu_s": round(n_read / cpu_read),
            "feedvib_s": round(t_read, 3),
            "naive_rows_per_s": round(naive_n / naive_t),
            "naive_rows_read": naive_n,
            "naive_first_message_s": round(naive_first, 2),
            "speedup": round((n_read / t_read) / (naive_n / naive_t), 1),
            "target_rows_per_s": READER_TARGET,
        }
    result["load_average_end"] = os.getloadavg()[0]
    result["passed"] = bool(result["writer"]["feedvib_msgs_per_s"] >= WRITER_TARGET
                            and result["reader"]["feedvib_rows_per_s"] >= READER_TARGET)
    result["target"] = (f"writer ≥ {WRITER_TARGET:,} msg/s to disk; reader ≥ "
                        f"{READER_TARGET:,} rows/s into DataFrames")
    return result


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("recording")
