"""ADS round trips and control-loop timing against the virtual PLC in its own process.

Targets (issue 4): one sum-read plus one command ≤ 1 ms median on loopback; the control loop
at 50 Hz for 60 s with p99 jitter ≤ 2 ms and no missed step.

Stock alternatives measured in the same run:

- round trip: ``read_by_name`` once per symbol and ``write_by_name`` once per symbol (what a
  first pyads script does) against feedvib's one sum-read + one sum-write;
- loop: ``do the step; time.sleep(step)`` against :class:`feedvib.ads.loop.ControlLoop`'s
  absolute deadlines (the stock loop drifts: its "jitter" against the schedule grows). The
  ControlLoop asks for SCHED_FIFO as ``feedvib rig jog`` does (``realtime_priority`` in the
  results says whether it got it), and so does the stock loop, so only the method differs.

The PLC runs as ``feedvib rig serve`` in a subprocess (as a real PLC is another machine), so
the client's timing is not mixed up with the server's Python threads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
import time
from typing import Any

import numpy as np

from feedvib.ads import ControlLoop, PyadsAxis, SafeAxis
from feedvib.ads.commands import RT_PRIORITY
from feedvib.config import reference_rig
from feedvib.realtime import realtime

PLC_RT_PRIORITY = 30
ROUND_TRIPS = 2000
NAIVE_S = 10.0
"""Length of the stock sleep loop, s (its drift is plain after a few seconds)."""


def _server() -> tuple[subprocess.Popen[str], str]:
    """``feedvib rig serve`` on a free port; the process and its ADS address."""
    # The virtual PLC runs its task real time (SCHED_FIFO) when allowed, as a real PLC does.
    proc = subprocess.Popen([sys.executable, "-m", "feedvib.cli", "rig", "serve", "--port",
                             "0", "--rt-priority", str(PLC_RT_PRIORITY), "--json"],
                            stdout=subprocess.PIPE, text=True)
    # The server prints one line once it listens, with the port it bound.
    return proc, json.loads(proc.stdout.readline())["ads"]


def _ms(values_s: list[float]) -> dict[str, float]:
    ms = 1000.0 * np.asarray(values_s)
    p50, p99 = np.percentile(ms, [50, 99])
    return {"median_ms": round(float(p50), 4), "p99_ms": round(float(p99), 4)}


def round_trips(axis: PyadsAxis, n: int = ROUND_TRIPS) -> dict[str, Any]:
    """feedvib's step I/O (sum-read + sum-write) against one request per symbol."""
    import pyads

    conn = axis._conn
    names = axis._names
    read_types = {"act_pos": pyads.PLCTYPE_LREAL, "act_velo": pyads.PLCTYPE_LREAL,
                  "cycle": pyads.PLCTYPE_UDINT, "error": pyads.PLCTYPE_BOOL,
                  "error_id": pyads.PLCTYPE_UDINT}
    sum_s, naive_s = [], []
    for i in range(n):
        t0 = time.perf_counter()
        axis.read_state()
        axis.command(0.0)  # the drive is disabled: the command goes nowhere
        t1 = time.perf_counter()
        for fld, plc_type in read_types.items():
            conn.read_by_name(names[fld], plc_type)
        conn.write_by_name(names["set_velo"], 0.0, pyads.PLCTYPE_LREAL)
        conn.write_by_name(names["heartbeat"], i, pyads.PLCTYPE_UDINT)
        conn.write_by_name(names["enable"], False, pyads.PLCTYPE_BOOL)
        t2 = time.perf_counter()
        sum_s.append(t1 - t0)
        naive_s.append(t2 - t1)
    ours, naive = _ms(sum_s), _ms(naive_s)
    return {"feedvib_sum_read_plus_command": ours, "naive_request_per_symbol": naive,
            "speedup_median": round(naive["median_ms"] / ours["median_ms"], 2)}


def control_loop(axis: PyadsAxis, duration_s: float) -> dict[str, Any]:
    """ControlLoop at 50 Hz for ``duration_s`` moving the axis back and forth."""
    cfg = axis.config

    def sway(state: Any, k: int) -> float:  # ±100 mm/s at 0.25 Hz: ±64 mm about the middle
        return 100.0 * math.cos(2.0 * math.pi * 0.25 * k * 0.02)

    with SafeAxis(axis, cfg) as safe:
        safe.enable()
        stats = ControlLoop(safe, sway, 0.02, rt_priority=RT_PRIORITY).run(duration_s=duration_s)
    return stats.to_dict()


def naive_loop(axis: PyadsAxis, duration_s: float, step_s: float = 0.02) -> dict[str, Any]:
    """The stock loop: step, then ``time.sleep(step)``; lateness against the ideal schedule."""
    lags = []
    with realtime(RT_PRIORITY):  # same priority as the ControlLoop: only the method differs
        t0 = time.perf_counter()
        for k in range(int(round(duration_s / step_s))):
            lags.append(time.perf_counter() - (t0 + k * step_s))
            axis.read_state()
            axis.command(0.0)
            time.sleep(step_s)
    ms = 1000.0 * np.asarray(lags)
    return {"steps": len(lags), "lag_p99_ms": round(float(np.percentile(ms, 99)), 3),
            "lag_final_ms": round(float(ms[-1]), 3)}


def options() -> argparse.ArgumentParser:
    """The command line's options, named as :func:`run`'s keywords."""
    parser = argparse.ArgumentParser()
    parser.add_argument("duration_s", nargs="?", type=float,
                        help="seconds of the 50 Hz control loop (default 60), e.g. 10")
    return parser


def run(duration_s: float = 60.0) -> dict[str, Any]:
    cfg = reference_rig()
    server, address = _server()
    cfg = cfg.replace(ads=dataclasses.replace(cfg.ads, ip=address))
    try:
        # A generous timeout: this measures latency; the naive path makes 3 requests per read.
        axis = PyadsAxis(cfg, timeout_s=1.0, rt_priority=RT_PRIORITY).open()
        try:
            trips = round_trips(axis)
            naive = naive_loop(axis, min(NAIVE_S, duration_s))
            loop = control_loop(axis, duration_s)
        finally:
            axis.close()
    finally:
        server.kill()
        server.wait(timeout=5)
    median = trips["feedvib_sum_read_plus_command"]["median_ms"]
    passed = (median <= 1.0 and loop["jitter_p99_ms"] <= 2.0 and loop["missed_steps"] == 0
              and loop["steps"] == round(duration_s / 0.02))
    return {
        "targets": {"round_trip_median_ms": 1.0, "loop_jitter_p99_ms": 2.0, "missed_steps": 0},
        "round_trip": trips,
        "loop_50hz": {"requested_s": duration_s, **loop},
        "stock_sleep_loop": naive,
        "jitter_p99_ratio_stock_over_feedvib": round(
            naive["lag_p99_ms"] / max(loop["jitter_p99_ms"], 1e-3), 1),
        "passed": bool(passed),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("ads")
