"""Serve camera frames as an MJPEG stream over HTTP, so ``cv2.VideoCapture(url)`` exercises the
same network-camera path as an IP camera on a real rig.

``GET /stream.mjpg`` is a ``multipart/x-mixed-replace`` stream of JPEG frames at the camera's
rate; ``GET /frame.jpg`` is a single frame. One producer thread renders and encodes each frame
once, whatever the number of viewers, and only while someone watches. Binds 127.0.0.1 unless
told otherwise.

Every part carries its frame's stamps in headers, as IP cameras do (``X-Timestamp`` is
mjpg-streamer's header), so a viewer need not stamp frames when they arrive, late by however
long encoding, the network and its own scheduling took:

=================  ============================================================================
``X-Frame-Seq``    frame counter of the camera (a viewer that falls behind sees the gaps)
``X-Timestamp``    capture time, s, on the camera's clock (when the renderer gives one)
``X-PLC-Cycle``    PLC cycle of the exposure, for a camera triggered by the PLC (the virtual
                   camera of :class:`~feedvib.rig.plc.VirtualPlc`): the frame is on the PLC
                   time base itself
=================  ============================================================================
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from feedvib.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)

_BOUNDARY = "feedvibframe"


@dataclass(frozen=True)
class StampedFrame:
    """A rendered frame with the stamps its part headers carry."""

    image: np.ndarray
    """uint8 (H, W) or (H, W, 3)."""
    time_s: float | None = None
    """Capture (mid-exposure) time on the camera's clock, s: ``X-Timestamp``."""
    plc_cycle: int | None = None
    """PLC cycle of the exposure (camera triggered by the PLC): ``X-PLC-Cycle``."""


class MjpegServer:
    """An HTTP server streaming frames from ``render()``.

    :param render: returns the next frame, uint8 (H, W) or (H, W, 3), or a
        :class:`StampedFrame` whose stamps go into the part headers.
    :param fps: frame rate, frames per second.
    :param host: address to bind (loopback by default).
    :param port: TCP port; 0 binds a free one, which :attr:`port` holds after :meth:`start`.
    :param quality: JPEG quality 1–100.
    """

    def __init__(self, render: Callable[[], np.ndarray | StampedFrame], fps: float, host: str = "127.0.0.1",
                 port: int = 8090, quality: int = 90) -> None:
        if not fps > 0:
            raise ConfigError(f"MJPEG frame rate must be positive, got {fps}")
        if not 1 <= quality <= 100:
            raise ConfigError(f"JPEG quality must be in 1..100, got {quality}")
        self.render = render
        self.period_s = 1.0 / fps
        self.host, self.port, self.quality = host, int(port), int(quality)
        self.frames_encoded = 0
        self._jpeg: bytes | None = None
        self._headers = ""
        self._seq = 0
        self._cond = threading.Condition()
        self._viewers = 0
        self._running = False
        self._httpd: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        """URL of the MJPEG stream."""
        return f"http://{self.host}:{self.port}/stream.mjpg"

    @property
    def snapshot_url(self) -> str:
        return f"http://{self.host}:{self.port}/frame.jpg"

    def start(self) -> MjpegServer:
        handler = _make_handler(self)
        try:
            httpd = ThreadingHTTPServer((self.host, self.port), handler)
        except OSError as err:
            raise DeviceError(f"cannot serve MJPEG on {self.host}:{self.port}: {err.strerror}; "
                              f"choose another port") from None
        httpd.daemon_threads = True
        self.port = int(httpd.server_address[1])  # the one the system chose for port 0
        self._httpd = httpd
        self._running = True
        self._threads = [
            threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05},
                             name="mjpeg-http", daemon=True),
            threading.Thread(target=self._produce, name="mjpeg-render", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._running = False
        with self._cond:
            self._cond.notify_all()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> MjpegServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- frames -------------------------------------------------------------------------------

    def _encode(self, frame: np.ndarray) -> bytes:
        import cv2

        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise DeviceError("JPEG encoding of a camera frame failed")
        return buf.tobytes()

    def _produce(self) -> None:
        next_t = time.perf_counter()
        while self._running:
            with self._cond:
                while self._running and self._viewers == 0:
                    self._cond.wait(0.1)
                    next_t = time.perf_counter()
            if not self._running:
                break
            try:
                frame = self.render()
                stamped = frame if isinstance(frame, StampedFrame) else StampedFrame(frame)
                jpeg = self._encode(stamped.image)
            except Exception:  # noqa: BLE001 - a broken renderer must not kill the server
                log.exception("camera frame failed")
                time.sleep(self.period_s)
                continue
            headers = ""
            if stamped.time_s is not None:
                headers += f"X-Timestamp: {stamped.time_s:.6f}\r\n"
            if stamped.plc_cycle is not None:
                headers += f"X-PLC-Cycle: {int(stamped.plc_cycle)}\r\n"
            with self._cond:
                self._jpeg = jpeg
                self._seq += 1
                self._headers = f"X-Frame-Seq: {self._seq}\r\n{headers}"
                self.frames_encoded += 1
                self._cond.notify_all()
            next_t += self.period_s
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()  # rendering is slower than the rate: no burst

    def next_frame(self, after_seq: int, timeout_s: float = 2.0) -> tuple[int, bytes] | None:
        """Wait for a frame newer than ``after_seq``; None on timeout or shutdown."""
        got = self._next(after_seq, timeout_s)
        return None if got is None else got[:2]

    def _next(self, after_seq: int, timeout_s: float) -> tuple[int, bytes, str] | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._viewers += 1
            self._cond.notify_all()
            try:
                while self._running and (self._jpeg is None or self._seq <= after_seq):
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
                if not self._running or self._jpeg is None:
                    return None
                return self._seq, self._jpeg, self._headers
            finally:
                self._viewers -= 1

    def is_running(self) -> bool:
        return self._running


def _make_handler(server: MjpegServer) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.0"

        def log_message(self, format: str, *args: object) -> None:  # noqa: A002
            log.debug("mjpeg: " + format, *args)

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            path = self.path.split("?")[0]
            if path == "/frame.jpg":
                got = server.next_frame(server._seq)  # a fresh frame, not a stale one
                if got is None:
                    self.send_error(503, "no frame")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(got[1])))
                self.end_headers()
                self.wfile.write(got[1])
            elif path == "/stream.mjpg":
                self.send_response(200)
                self.send_header("Content-Type",
                                 f"multipart/x-mixed-replace; boundary={_BOUNDARY}")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                seq = -1
                try:
                    while server.is_running():
                        got = server._next(seq, 2.0)
                        if got is None:
                            continue
                        seq, jpeg, stamps = got
                        self.wfile.write(
                            f"--{_BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                            f"Content-Length: {len(jpeg)}\r\n{stamps}\r\n".encode("ascii"))
                        self.wfile.write(jpeg)
                        self.wfile.write(b"\r\n")
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the viewer went away
            else:
                self.send_error(404, "try /stream.mjpg or /frame.jpg")

    return Handler
