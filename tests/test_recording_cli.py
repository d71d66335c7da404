"""``feedvib record | recover | inspect | export`` end to end, including a recorder killed
with SIGKILL and a disk that fills up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from feedvib.cli import main
from feedvib.recording import load_recording

PY = sys.executable


def _run(capsys, *args: str) -> tuple[int, str, str]:
    try:
        main(list(args))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def _error_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    main_args = ["record", "--sim", "--program", "moves", "--duration", "4", "--seed", "1",
                 "-o", str(path), "--json"]
    try:
        main(main_args)
    except SystemExit as exc:  # pragma: no cover - a failure shows in the assert below
        assert exc.code == 0
    return path


def test_record_writes_what_inspect_reports(recording, capsys):
    code, out, _ = _run(capsys, "inspect", str(recording), "--json")
    assert code == 0
    report = json.loads(out)
    assert report["closed_cleanly"] is True
    axis = report["channels"]["/axis/state"]
    assert axis["count"] == 4001 and axis["dropped_samples"] == 0
    assert axis["rate_hz"] == pytest.approx(1000.0)
    defl = report["channels"]["/deflection"]
    assert defl["rate_hz"] == pytest.approx(120.0, rel=0.01)
    assert defl["latency_median_s"] == pytest.approx(0.008)
    assert report["metadata"]["rig"]["name"] == "reference"
    assert report["metadata"]["feedvib"]["command_line"][0] == "feedvib"
    code, _, err = _run(capsys, "inspect", str(recording))
    assert code == 0 and "closed cleanly" in err


@pytest.mark.parametrize("fmt", ["parquet", "csv"])
def test_export_tables_hold_the_recording(recording, tmp_path, capsys, fmt):
    code, out, _ = _run(capsys, "export", str(recording), "--format", fmt, "-o",
                        str(tmp_path), "--json")
    assert code == 0
    tables = json.loads(out)["tables"]
    assert set(tables) == {"axis", "deflection", "events", "policy", "aligned"}
    rec = load_recording(recording)
    read = pd.read_parquet if fmt == "parquet" else pd.read_csv
    axis = read(tables["axis"]["path"])
    pd.testing.assert_frame_equal(axis, rec.axis, check_dtype=False)
    aligned = read(tables["aligned"]["path"])
    assert len(aligned) == len(rec.axis)
    # The aligned deflection is the newest frame at or before each axis sample.
    assert (aligned["deflection_age_s"].dropna() >= 0).all()
    assert aligned["deflection_age_s"].max() < 3 / 120
    code, _, err = _run(capsys, "export", str(recording), "--format", fmt, "-o", str(tmp_path))
    assert code == 2 and "already exists" in _error_line(err)


def test_bad_input_is_one_line_and_exit_2(recording, tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    for args, needle in [
        (["inspect", str(junk)], "not an MCAP file"),
        (["recover", str(junk), "-o", str(tmp_path / "x.mcap")], "not an MCAP file"),
        (["export", str(tmp_path / "nope.mcap")], "does not exist"),
        (["record", "--duration", "1", "-o", str(tmp_path / "y.mcap")], "choose the axis"),
        (["record", "--sim", "--duration", "-1", "-o", str(tmp_path / "y.mcap")], "--duration"),
        (["record", "--sim", "--axis-rate", "300", "--duration", "1", "-o",
          str(tmp_path / "z.mcap")], "--axis-rate"),
        (["record", "--sim", "--duration", "1", "-o", str(recording)], "already exists"),
    ]:
        code, _, err = _run(capsys, *args)
        assert code == 2, args
        assert needle in _error_line(err), (args, err)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size // 2])
    code, _, err = _run(capsys, "export", str(cut))
    assert code == 2 and "feedvib recover" in _error_line(err)
    assert load_recording(recording).axis.shape[0] == 4001  # nothing was touched


_RECORDER = textwrap.dedent("""
    import sys
    import numpy as np
    from feedvib.config import reference_rig
    from feedvib.recording import RecordingWriter
    from feedvib.recording.programs import make_program
    from feedvib.recording.recorder import record_sim

    config = reference_rig()
    def progress(info):
        print(info["time_s"], flush=True)
    with RecordingWriter(sys.argv[1], config) as writer:
        record_sim(config, make_program("moves", config, np.random.default_rng(0)), 60.0,
                   writer, realtime=True, progress=progress)
""")


def test_sigkill_loses_at_most_half_a_second(tmp_path, capsys):
    """A real-time recorder killed with SIGKILL: recover keeps all but the last ≤ 0.5 s."""
    killed = tmp_path / "killed.mcap"
    proc = subprocess.Popen([PY, "-c", _RECORDER, str(killed)], stdout=subprocess.PIPE,
                            text=True)
    reached_s = 0.0
    try:
        deadline = time.monotonic() + 60
        while reached_s < 3.0 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reached_s = float(line)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    assert reached_s >= 3.0, "the recorder did not get going"

    code, out, _ = _run(capsys, "inspect", str(killed), "--json")
    assert code == 0
    report = json.loads(out)
    assert report["closed_cleanly"] is False and "feedvib recover" in report["advice"]
    code, _, err = _run(capsys, "inspect", str(killed))
    assert "NOT closed cleanly" in err

    fixed = tmp_path / "fixed.mcap"
    code, out, _ = _run(capsys, "recover", str(killed), "-o", str(fixed), "--json")
    assert code == 0
    rec = load_recording(fixed)
    last_s = rec.axis["time_s"].iloc[-1]
    # Everything the recorder had produced up to 0.5 s before its last report is there …
    assert last_s >= reached_s - 0.5
    # … complete and in order, at every PLC cycle.
    assert rec.axis["plc_cycle"].tolist() == list(range(len(rec.axis)))
    assert rec.deflection["time_s"].iloc[-1] >= reached_s - 0.5
    assert rec.metadata["recovered"]["lost_bytes"] >= 0
    assert rec.rig is not None
    code, _, err = _run(capsys, "recover", str(killed), "-o", str(fixed))
    assert code == 2 and "already exists" in _error_line(err)


_FILLER = textwrap.dedent("""
    import resource, signal, sys
    from feedvib.config import reference_rig
    from feedvib.errors import OutputError
    from feedvib.recording import RecordingWriter
    # A file-size limit makes the kernel refuse writes past 300 kB, like a full disk.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
    writer = RecordingWriter(sys.argv[1], reference_rig(), flush_interval_s=0.05)
    try:
        for i in range(2_000_000):
            writer.write_axis(i / 1000, i, 0.001 * (i % 5000), 1.0, 1.0)
            if i % 8 == 0:
                writer.write_deflection(i / 1000, 0.01, "camera", 1.0, 0.008)
            if i % 2000 == 0:
                import time; time.sleep(0.01)
        writer.close()
    except OutputError as exc:
        print(exc, flush=True)
        try:
            writer.close()
        except OutputError:
            pass
        sys.exit(2)
""")


def test_full_disk_stops_with_output_error_and_keeps_what_was_written(tmp_path, capsys):
    path = tmp_path / "full.mcap"
    proc = subprocess.run([PY, "-c", _FILLER, str(path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    message = proc.stdout.strip()
    assert "file is too large" in message and "feedvib recover" in message
    kept = int(message.split(" the ")[1].split()[0])
    assert path.stat().st_size <= 300_000
    fixed = tmp_path / "fixed.mcap"
    code, out, _ = _run(capsys, "recover", str(path), "-o", str(fixed), "--json")
    assert code == 0
    rec = load_recording(fixed, require=["/axis/state"])
    assert len(rec.axis) + len(rec.deflection) >= kept > 0
    assert rec.axis["plc_cycle"].tolist() == list(range(len(rec.axis)))
