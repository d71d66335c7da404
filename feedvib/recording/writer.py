"""Write a recording: :class:`RecordingWriter`, the only way feedvib writes MCAP logs.

The control loop calls ``write_axis(...)`` and friends; each call appends one tuple to a
lock-free ``deque`` and returns (p99 a few µs on a loaded machine). A background thread drains
the queues every ``flush_interval_s`` (and early, once thousands of messages wait), encodes
whole batches of JSON at once (:func:`~feedvib.recording.flatjson.encode_messages`), packs
MCAP records and writes one chunk per interval, so that a slow disk never delays a command and
a recorder killed with SIGKILL loses at most the last interval (plus what the OS had not yet
been handed, which is nothing: every chunk is ``flush()``-ed; ``fsync`` runs every
``fsync_interval_s`` against power loss).

Errors of the disk (full, removed) surface as :class:`~feedvib.errors.OutputError` on the next
``write_*`` call and on :meth:`RecordingWriter.close`; every chunk written before stays in the
file, which ``feedvib recover`` turns into a valid one.

Example::

    with RecordingWriter("recordings/run.mcap", rig) as rec:
        rec.write_axis(time_s, cycle, position_mm, velocity_mm_s, command_mm_s)
        rec.write_deflection(time_s, deflection_mm, "camera", 1.0, latency_s)
"""

from __future__ import annotations

import base64
import errno
import json
import math
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from feedvib import __version__
from feedvib.config import RigConfig, to_toml
from feedvib.errors import OutputError
from feedvib.jsonsafe import to_jsonable
from feedvib.recording import flatjson
from feedvib.recording import schema as sc
from feedvib.recording.mcapfile import McapSink

# Message kinds on the queue; the channel ids are the positions in schema.CHANNELS (1-based).
_AXIS, _DEFLECTION, _EVENT, _POLICY, _IMAGE = 1, 2, 3, 4, 5
#: Messages encoded at once. Large: each batch costs a few dozen numpy/Arrow calls, and each
#: call gives up the GIL and waits to get it back from the caller's thread.
BATCH = 1 << 15

_DEFLECTION_FMT = '{"time_s":%s,"deflection_mm":%s,"source":%s,"quality":%s,"latency_s":%s}'


def _num(value: Any) -> str:
    """A JSON number, or ``null`` for NaN/inf/None (JSON has no NaN)."""
    if value is None:
        return "null"
    value = float(value)
    return repr(value) if math.isfinite(value) else "null"


def _ns(time_s: float) -> int:
    """Log time in integer nanoseconds of a time in seconds (clamped at 0: MCAP is unsigned)."""
    return max(0, round(time_s * 1e9))


class RecordingWriter:
    """An MCAP recording being written; a context manager.

    :param path: output file, or a writable binary stream (e.g. ``BytesIO``; not closed).
    :param rig: the rig the recording comes from (stored as the ``rig`` metadata record).
    :param camera: the camera model (a JSON-friendly dict), stored as ``camera`` if given.
    :param force: overwrite an existing output file.
    :param command_line: the command that made the recording (``feedvib`` metadata).
    :param time_base: ``plc_cycle`` (time_s = cycle × PLC cycle) or ``monotonic``.
    :param flush_interval_s: at most this much data is in memory only (SIGKILL loses ≤ it).
    :param chunk_bytes: a chunk is also closed once this large (uncompressed).
    :param compression: ``lz4`` (default: the fastest to write and to read back), ``zstd``
        (about 40 % smaller files, 3× slower to decompress) or ``none``.
    :param fsync_interval_s: ``fsync`` the file this often (0 = never).
    :raises OutputError: the file exists without ``force`` or cannot be created.
    """

    POLL_S = 0.02
    """The writer thread looks at the queues this often."""
    DRAIN_AT = 4096
    """…and encodes them before the flush interval is up once this many messages wait."""

    def __init__(self, path: str | Path | IO[bytes], rig: RigConfig | None = None,
                 camera: dict[str, Any] | None = None, force: bool = False, *,
                 command_line: Sequence[str] | None = None, time_base: str = "plc_cycle",
                 flush_interval_s: float = 0.2, chunk_bytes: int = 512 * 1024,
                 compression: str = "lz4", fsync_interval_s: float = 1.0) -> None:
        if time_base not in ("plc_cycle", "monotonic"):
            raise ValueError(f"time_base must be plc_cycle or monotonic, got {time_base!r}")
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self._own_stream = not hasattr(path, "write")
        self.path: Path | None = None
        if self._own_stream:
            self.path = Path(path)  # type: ignore[arg-type]
            stream = self._open(self.path, force)
        else:
            stream = path  # type: ignore[assignment]
        self._stream = stream
        self._sink = McapSink(stream, chunk_bytes=chunk_bytes, compression=compression)
        # One queue per channel: appending to a deque is atomic under the GIL, so the
        # caller never takes a lock; the writer thread pops what is there.
        self._queues: list[deque[tuple]] = [deque() for _ in range(len(sc.CHANNELS) + 1)]
        self._sequence = [0] * (len(sc.CHANNELS) + 1)
        # The caller's methods append through bound methods and test one flag (set on a
        # writer error and at close): every attribute lookup counts at 1 kHz × channels.
        self._append = [queue.append for queue in self._queues]
        self._append_axis = self._append[_AXIS]
        self._refuse = False
        self._error: OutputError | None = None
        self._closed = False
        self._summary: dict[str, Any] = {}
        self.rejected = 0
        """Messages dropped because a value could not be encoded (e.g. a string position)."""
        self.last_rejection: str | None = None
        self._stop = threading.Event()
        self._started_s = time.monotonic()
        try:
            self._start(rig, camera, command_line, time_base)
        except OSError as exc:
            self._close_stream()
            raise self._os_error(exc) from None
        self._thread = threading.Thread(target=self._run, name="feedvib-recording-writer",
                                        daemon=True)
        self._thread.start()

    # --- setup ---------------------------------------------------------------------------

    @staticmethod
    def _open(path: Path, force: bool) -> IO[bytes]:
        if path.exists() and not force:
            raise OutputError(f"{path} already exists; pass --force to overwrite it or "
                              f"choose another -o path")
        if path.is_dir():
            raise OutputError(f"{path} is a directory; give a file name ending in .mcap")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return open(path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise OutputError(f"cannot create {path}: {exc.strerror or exc}") from None

    def _start(self, rig: RigConfig | None, camera: dict[str, Any] | None,
               command_line: Sequence[str] | None, time_base: str) -> None:
        sink = self._sink
        sink.start(library=f"feedvib/{__version__}", profile="")
        for spec in sc.CHANNELS:
            schema_id = sink.add_schema(spec.schema_name, "jsonschema", spec.json_schema())
            sink.add_channel(spec.topic, "json", schema_id, spec.channel_metadata())
        if rig is not None:
            sink.add_metadata(sc.META_RIG, {"name": rig.name, "toml": to_toml(rig),
                                            "json": json.dumps(rig.to_dict())})
        if camera is not None:
            sink.add_metadata(sc.META_CAMERA, {"json": json.dumps(to_jsonable(camera))})
        info = {
            "version": __version__,
            "command_line": list(command_line if command_line is not None else sys.argv),
            "time_base": time_base,
            "plc_cycle_s": rig.timing.plc_cycle_s if rig is not None else None,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "flush_interval_s": self.flush_interval_s,
        }
        sink.add_metadata(sc.META_FEEDVIB, {"json": json.dumps(info)})
        self._stream.flush()

    # --- the caller's side: cheap, never blocks --------------------------------------------

    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closed:
            raise OutputError("the recording is already closed")

    def write_axis(self, time_s: float, plc_cycle: int, position_mm: float,
                   velocity_mm_s: float, command_mm_s: float) -> None:
        """Queue one ``/axis/state`` sample."""
        if self._refuse:
            self._check()
        self._append_axis((time_s, plc_cycle, position_mm, velocity_mm_s, command_mm_s))

    def write_deflection(self, time_s: float, deflection_mm: float | None, source: str,
                         quality: float = 1.0, latency_s: float | None = None) -> None:
        """Queue one ``/deflection`` measurement (``deflection_mm`` None/NaN = failed)."""
        if self._refuse:
            self._check()
        self._append[_DEFLECTION]((time_s, deflection_mm, source, quality, latency_s))

    def write_event(self, time_s: float, kind: str, data: dict[str, Any] | None = None) -> None:
        """Queue one ``/events`` message, e.g. ``("move_start", {"target_mm": 250.0})``."""
        if self._refuse:
            self._check()
        self._append[_EVENT]((time_s, kind, data))

    def write_policy(self, time_s: float, observation: Sequence[float],
                     action: Sequence[float] | float, value: float | None = None) -> None:
        """Queue one ``/policy`` decision."""
        if self._refuse:
            self._check()
        self._append[_POLICY]((time_s, observation, action, value))

    def write_image(self, time_s: float, data: bytes, format: str = "jpeg",
                    frame_id: str = "camera") -> None:
        """Queue one ``/camera/image`` (already compressed, e.g. JPEG bytes)."""
        if self._refuse:
            self._check()
        self._append[_IMAGE]((time_s, bytes(data), format, frame_id))

    def add_summary(self, **values: Any) -> None:
        """Values stored in the ``recording`` metadata record at close (e.g. latencies)."""
        self._summary.update(values)

    @property
    def written(self) -> dict[str, int]:
        """Messages written to the file so far, by topic (complete chunks only)."""
        counts = self._sink.channel_counts
        return {spec.topic: counts.get(i + 1, 0) for i, spec in enumerate(sc.CHANNELS)}

    @property
    def backlog(self) -> int:
        """Messages queued but not yet encoded."""
        return sum(len(q) for q in self._queues)

    # --- the writer thread -----------------------------------------------------------------

    @staticmethod
    def _encode(kind: int, item: tuple) -> str:
        """JSON text of one message (the general path; axis batches use :meth:`_drain`)."""
        if kind == _AXIS:
            t, cycle, p, v, u = item
            return (f'{{"time_s":{_num(t)},"plc_cycle":{int(cycle)},"position_mm":{_num(p)},'
                    f'"velocity_mm_s":{_num(v)},"command_mm_s":{_num(u)}}}')
        if kind == _DEFLECTION:
            t, d, source, q, lat = item
            return _DEFLECTION_FMT % (_num(t), _num(d), json.dumps(str(source)), _num(q),
                                      _num(lat))
        if kind == _EVENT:
            t, event_kind, data = item
            return json.dumps({"time_s": float(t), "kind": str(event_kind),
                               "data": to_jsonable(data or {})}, default=str, allow_nan=False)
        if kind == _POLICY:
            t, obs, act, value = item
            act = to_jsonable(act)
            return json.dumps({"time_s": float(t), "observation": to_jsonable(obs),
                               "action": act if isinstance(act, list) else [act],
                               "value": to_jsonable(None if value is None else float(value))},
                              allow_nan=False)
        t, data, fmt, frame_id = item
        ns = _ns(float(t))
        return json.dumps({"timestamp": {"sec": ns // 1_000_000_000,
                                         "nsec": ns % 1_000_000_000},
                           "frame_id": frame_id, "format": fmt,
                           "data": base64.b64encode(data).decode()})

    def _drain(self, batch: int = BATCH) -> None:
        """Encode and append everything queued, channel by channel, in batches."""
        for kind in range(1, len(self._queues)):
            queue = self._queues[kind]
            spec = sc.CHANNELS[kind - 1]
            while queue:
                n = min(len(queue), batch)
                items = [queue.popleft() for _ in range(n)]
                encoded = flatjson.encode_messages(items, spec) if spec.fields else None
                if encoded is None:
                    texts, kept = [], []
                    for item in items:
                        try:
                            texts.append(self._encode(kind, item))
                            kept.append(item)
                        except (TypeError, ValueError, OverflowError) as exc:
                            # One unencodable value must not end the recording: count it.
                            self.rejected += 1
                            self.last_rejection = f"{spec.topic}: {exc}"
                    items, n = kept, len(kept)
                    if n == 0:
                        continue
                    payload = "".join(texts).encode()
                    lengths = np.fromiter((len(t.encode()) for t in texts), np.int64, n)
                    times_s = np.fromiter((float(item[0]) for item in items), np.float64, n)
                else:
                    payload, lengths, times_s = encoded
                log_ns = np.rint(np.maximum(times_s, 0.0) * 1e9).astype(np.uint64)
                self._sink.add_messages(kind, log_ns, payload, lengths, self._sequence[kind])
                self._sequence[kind] += n

    def _run(self) -> None:
        # Every flush_interval_s: encode what is queued, write the chunk, flush. In between,
        # look every POLL_S and encode early once DRAIN_AT messages wait, so that at high
        # rates encoding overlaps the caller; at control-loop rates the thread stays quiet.
        poll_s = min(self.POLL_S, self.flush_interval_s)
        last_flush = last_sync = time.monotonic()
        try:
            while True:
                stopping = self._stop.wait(poll_s)
                now = time.monotonic()
                if stopping or now - last_flush >= self.flush_interval_s:
                    self._drain()
                    self._sink.flush()
                    last_flush = now
                elif self.backlog >= self.DRAIN_AT:
                    self._drain()
                if self._own_stream and self.fsync_interval_s > 0 and \
                        now - last_sync >= self.fsync_interval_s:
                    os.fsync(self._stream.fileno())
                    last_sync = time.monotonic()
                if stopping:
                    self._drain()  # whatever arrived while flushing
                    summary = {"messages": self.written, "duration_wall_s":
                               round(time.monotonic() - self._started_s, 3),
                               "rejected_messages": self.rejected,
                               "last_rejection": self.last_rejection, **self._summary}
                    self._sink.add_metadata(sc.META_SUMMARY,
                                            {"json": json.dumps(to_jsonable(summary))})
                    self._sink.finish()
                    return
        except OSError as exc:
            self._error = self._os_error(exc)
            self._refuse = True
        except Exception as exc:  # noqa: BLE001 - a dead writer must say so, not go quiet
            self._error = OutputError(f"the recording writer failed ({exc!r}); the chunks "
                                      f"written so far are kept: run `feedvib recover`")
            self._refuse = True
        if self._error is not None:
            for queue in self._queues:  # nothing more can be written; do not grow unbounded
                queue.clear()

    def _os_error(self, exc: OSError) -> OutputError:
        where = self.path if self.path is not None else "the output stream"
        kept = self._sink.message_count
        if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
            what = "the disk is full" if exc.errno != errno.EFBIG else "the file is too large"
            return OutputError(
                f"{what} writing {where}: recording stopped, the {kept} messages written so far "
                f"are kept; free space, then run `feedvib recover {where} -o FIXED.mcap`")
        return OutputError(f"cannot write {where}: {exc.strerror or exc} ({kept} messages "
                           f"written so far are kept; `feedvib recover` restores them)")

    # --- closing -------------------------------------------------------------------------

    def close(self) -> None:
        """Write everything queued, the summary section and the footer; close the file.

        :raises OutputError: the disk failed while recording (what was written is kept).
        """
        if self._closed:
            return
        self._closed = True
        self._refuse = True
        self._stop.set()
        self._thread.join()
        self._close_stream()
        if self._error is not None:
            raise self._error

    def _close_stream(self) -> None:
        if self._own_stream:
            try:
                self._stream.close()
            except OSError as exc:
                if self._error is None:
                    self._error = self._os_error(exc)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
