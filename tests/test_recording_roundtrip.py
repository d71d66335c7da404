"""Writer → file → reader, checked against the ``mcap`` library's own reader."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from feedvib.config import reference_rig
from feedvib.errors import InputError, OutputError
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording import schema as sc


def _samples(n: int, seed: int = 0) -> list[tuple]:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 500, n)
    vel = rng.normal(0, 200, n)
    cmd = rng.normal(0, 200, n)
    return [(i / 1000, i, float(pos[i]), float(vel[i]), float(cmd[i])) for i in range(n)]


def _write(target, axis, deflection=(), events=(), policy=(), **kw):
    with RecordingWriter(target, reference_rig(), camera={"fx_px": 1200.0}, **kw) as w:
        for s in axis:
            w.write_axis(*s)
        for d in deflection:
            w.write_deflection(*d)
        for e in events:
            w.write_event(*e)
        for p in policy:
            w.write_policy(*p)


def _mcap_messages(data: bytes, topic: str) -> list[dict]:
    reader = make_reader(io.BytesIO(data))
    return [json.loads(m.data) for _, _, m in
            reader.iter_messages(topics=[topic], log_time_order=False)]


def test_mcap_library_reads_exactly_what_was_written(tmp_path):
    axis = _samples(5000)
    deflection = [(i / 120, 0.01 * math.sin(i), "sim-camera", 1.0, 1 / 120) for i in range(600)]
    events = [(0.5, "move_start", {"target_mm": 250.0, "speed_mm_s": 300.0}),
              (1.5, "settled", {})]
    policy = [(0.02 * i, np.arange(7) * 0.1 * i, [0.25], 0.5) for i in range(10)]
    path = tmp_path / "run.mcap"
    _write(path, axis, deflection, events, policy)
    data = path.read_bytes()

    got = _mcap_messages(data, sc.AXIS_TOPIC)
    assert [tuple(m[f] for f in sc.AXIS.fields) for m in got] == axis
    got = _mcap_messages(data, sc.DEFLECTION_TOPIC)
    assert [tuple(m[f] for f in sc.DEFLECTION.fields) for m in got] == deflection
    got = _mcap_messages(data, sc.EVENTS_TOPIC)
    assert [(m["time_s"], m["kind"], m["data"]) for m in got] == events
    # Summary statistics and per-channel sequences agree with what went in.
    reader = make_reader(io.BytesIO(data))
    stats = reader.get_summary().statistics
    assert stats.message_count == 5000 + 600 + 2 + 10
    seqs = [m.sequence for _, _, m in reader.iter_messages(topics=[sc.AXIS_TOPIC],
                                                           log_time_order=False)]
    assert seqs == list(range(5000))
    names = {m.name for m in make_reader(io.BytesIO(data)).iter_metadata()}
    assert {sc.META_RIG, sc.META_CAMERA, sc.META_FEEDVIB, sc.META_SUMMARY} <= names


def test_reader_gives_the_same_samples_as_the_mcap_library(tmp_path):
    axis = _samples(3000, seed=3)
    deflection = [(i / 120, float(i % 7) * 1e-3, "sim-camera", 0.9, None) for i in range(300)]
    path = tmp_path / "run.mcap"
    _write(path, axis, deflection, policy=[(0.1, [1.0, 2.0], 0.5, None)])
    rec = load_recording(path)
    assert list(rec.axis.columns) == list(sc.AXIS.fields)
    assert list(rec.axis.itertuples(index=False, name=None)) == axis
    assert rec.axis["plc_cycle"].dtype == np.int64
    assert list(rec.deflection["deflection_mm"]) == [d[1] for d in deflection]
    assert rec.deflection["latency_s"].isna().all()
    assert set(rec.deflection["source"]) == {"sim-camera"}
    assert rec.policy["action"].iloc[0].tolist() == [0.5]
    assert rec.rig == reference_rig()
    assert rec.metadata["camera"] == {"fx_px": 1200.0}
    assert rec.metadata["feedvib"]["time_base"] == "plc_cycle"
    arrays = rec.arrays("axis")
    np.testing.assert_array_equal(arrays["position_mm"], [s[2] for s in axis])


def test_round_trip_through_bytesio_and_small_chunks():
    axis = _samples(4000, seed=5)
    buf = io.BytesIO()
    _write(buf, axis, [(0.0, 0.1, "camera", 1.0, 0.008)], chunk_bytes=4096)
    data = buf.getvalue()
    assert len(list(make_reader(io.BytesIO(data)).get_summary().chunk_indexes)) > 10
    rec = load_recording(io.BytesIO(data))
    assert list(rec.axis.itertuples(index=False, name=None)) == axis


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
anything = st.floats(width=64)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(finite, anything, anything, anything), min_size=1, max_size=40))
def test_any_float_survives_and_non_finite_becomes_nan(values):
    axis = [(abs(t) % 1e6, i, p, v, u) for i, (t, p, v, u) in enumerate(values)]
    buf = io.BytesIO()
    _write(buf, axis, [(0.0, 1.0, "camera", 1.0, 0.0)])
    rec = load_recording(buf.getvalue())
    for column, index in (("position_mm", 2), ("velocity_mm_s", 3), ("command_mm_s", 4)):
        expected = np.array([s[index] if math.isfinite(s[index]) else np.nan for s in axis])
        np.testing.assert_array_equal(rec.axis[column].to_numpy(), expected)
    np.testing.assert_array_equal(rec.axis["time_s"].to_numpy(), [s[0] for s in axis])


def test_numpy_scalars_and_blocks_of_samples_are_accepted():
    buf = io.BytesIO()
    with RecordingWriter(buf, reference_rig()) as w:
        w.write_axis(np.float64(0.001), np.int64(1), np.float64(1.5), np.float32(2.5), 3)
        w.write_deflection(np.float64(0.001), np.float64(0.25), "camera", np.float64(1.0))
    rec = load_recording(buf.getvalue())
    assert list(rec.axis.itertuples(index=False, name=None)) == [(0.001, 1, 1.5, 2.5, 3.0)]


def test_output_that_exists_needs_force(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(OutputError, match="already exists"):
        RecordingWriter(path, reference_rig())
    assert path.read_bytes() == b"precious"
    _write(path, _samples(10), [(0.0, 0.0, "camera", 1.0, 0.0)], force=True)
    assert len(load_recording(path).axis) == 10


def test_full_disk_is_an_output_error():
    # /dev/full fails every write with ENOSPC: the kernel's own full disk.
    with pytest.raises(OutputError, match="disk is full"):
        RecordingWriter("/dev/full", reference_rig(), force=True)


def test_not_mcap_truncated_and_missing_channels_are_input_errors(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(InputError, match="not an MCAP file"):
        load_recording(junk)
    with pytest.raises(InputError, match="does not exist"):
        load_recording(tmp_path / "missing.mcap")

    good = tmp_path / "good.mcap"
    _write(good, _samples(2000), [(0.0, 0.0, "camera", 1.0, 0.0)])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match="not closed cleanly.*feedvib recover"):
        load_recording(cut)

    no_deflection = tmp_path / "nodefl.mcap"
    _write(no_deflection, _samples(10))
    with pytest.raises(InputError, match="no /deflection messages"):
        load_recording(no_deflection)
    assert len(load_recording(no_deflection, require=[sc.AXIS_TOPIC]).axis) == 10

    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    with pytest.raises(InputError, match="no /axis/state channel"):
        load_recording(other)


def test_files_from_the_plain_mcap_writer_are_read_by_the_general_path(tmp_path):
    """A file without feedvib's layout declaration (keys in another order) still loads."""
    from mcap.writer import Writer

    path = tmp_path / "plain.mcap"
    axis = _samples(200, seed=9)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {}
        for spec in (sc.AXIS, sc.DEFLECTION):
            sid = w.register_schema(spec.schema_name, "jsonschema", spec.json_schema())
            ids[spec.topic] = w.register_channel(spec.topic, "json", sid)
        for t, c, p, v, u in axis:
            msg = {"command_mm_s": u, "velocity_mm_s": v, "position_mm": p, "plc_cycle": c,
                   "time_s": t}
            w.add_message(ids[sc.AXIS_TOPIC], round(t * 1e9), json.dumps(msg).encode(),
                          round(t * 1e9))
        w.add_message(ids[sc.DEFLECTION_TOPIC], 0, json.dumps(
            {"time_s": 0.0, "deflection_mm": 0.5, "source": "laser", "quality": 1.0,
             "latency_s": None}).encode(), 0)
        w.finish()
    rec = load_recording(path)
    assert list(rec.axis.itertuples(index=False, name=None)) == axis
    assert rec.deflection["source"].tolist() == ["laser"]


def test_an_unencodable_value_is_counted_not_fatal():
    buf = io.BytesIO()
    with RecordingWriter(buf, reference_rig()) as w:
        w.write_axis(0.0, 0, 1.0, 2.0, 3.0)
        w.write_axis(0.001, 1, "not a number", 2.0, 3.0)
        w.write_axis(0.002, 2, 1.5, 2.0, 3.0)
        w.write_deflection(0.0, 0.1, "camera", 1.0, 0.0)
        w.write_event(0.0, "note", {"array": np.arange(3), "nan": float("nan"), "obj": object})
    assert w.rejected == 1
    rec = load_recording(buf.getvalue())
    assert rec.axis["plc_cycle"].tolist() == [0, 2]
    assert rec.metadata["recording"]["rejected_messages"] == 1
    data = rec.events["data"].iloc[0]
    assert data["array"] == [0, 1, 2] and data["nan"] is None


def test_fast_path_is_taken_and_agrees_with_json_path_across_blocks():
    from feedvib.recording import reader

    axis = _samples(3000, seed=11)
    frames = [(i / 120, (-1) ** i * 1e-3 * i, "camera", 1.0, 0.008) for i in range(300)]
    buf = io.BytesIO()
    _write(buf, axis, frames)
    data = buf.getvalue()
    summary = reader._read_summary(data, "x")
    msgs = reader._collect(data, summary, "x")
    for channel_id, spec in ((1, sc.AXIS), (2, sc.DEFLECTION)):
        fast = reader._fast_table(msgs, channel_id, spec, block_bytes=5000)  # many blocks
        assert fast is not None
        slow = reader._json_table(msgs.payloads(channel_id), spec, "x")
        assert fast.equals(slow), spec.topic
