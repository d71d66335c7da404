"""A virtual PLC with its camera that also logs the simulator's true deflection.

For checking a recording against the truth (benchmarks, tests): the PLC runs in its own
process, as a real PLC runs on its own machine, and this process samples the plant's true
deflection with its PLC cycle every 2 ms until SIGTERM, then saves them::

    python -m feedvib.rig.truth TRUTH.npy ADS_PORT MJPEG_PORT [CAMERA_FPS]

It prints the MJPEG URL on one line once the PLC listens. ``TRUTH.npy`` holds an (N, 2) array
of (PLC cycle, true deflection in mm).
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time

import numpy as np

POLL_S = 0.002
"""How often the truth is sampled, s (each sample carries its PLC cycle)."""


def serve_with_truth(truth_path: str, ads_port: int, mjpeg_port: int,
                     camera_fps: float | None = None) -> None:
    """Serve the reference rig until SIGTERM, then save the true deflections to ``truth_path``.

    :param truth_path: where the (cycle, deflection) samples go (``.npy``).
    :param ads_port: TCP port of the virtual PLC.
    :param mjpeg_port: HTTP port of its camera stream.
    :param camera_fps: the camera's frame rate (None: the rig's).
    """
    from feedvib.ads.realtime import realtime_process
    from feedvib.config import reference_rig
    from feedvib.rig.plc import VirtualPlc

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *args: stop.set())
    config = reference_rig()
    if camera_fps is not None:
        config = config.replace(sensors=dataclasses.replace(config.sensors,
                                                            camera_fps=camera_fps))
    samples: list[tuple[int, float]] = []
    with VirtualPlc(config, port=ads_port, mjpeg_port=mjpeg_port, rt_priority=20) as plc, \
            realtime_process(19):
        # The poller takes the PLC's lock: it runs real time too, or a preempted poller would
        # hold the lock (and the interpreter lock) against the PLC task.
        print(plc.mjpeg_url, flush=True)
        while not stop.is_set():
            _, outputs, _, deflection = plc.snapshot()
            samples.append((outputs.cycle, deflection))
            time.sleep(POLL_S)
    np.save(truth_path, np.array(samples))


if __name__ == "__main__":
    args = sys.argv[1:]
    serve_with_truth(args[0], int(args[1]), int(args[2]),
                     float(args[3]) if len(args) > 3 else None)
