"""Full-rate ADS recordings see a second mode the 20 ms ones cannot (issue 13, item 5).

A plant with modes at 12 and 35 Hz, run by the virtual PLC over real ADS on loopback for 60 s
of ``moves``, recorded twice with ``feedvib record --ads … --deflection-symbol``: from the PLC
with its sample buffer (every 1 ms cycle logged) and from the same PLC without it (the stock
path: one sample per 20 ms control step, Nyquist 25 Hz). Each is fitted with ``feedvib fit``.
Reported: the fitted modes against the true ones (frequency and damping errors), the band each
fit vouches for, and file size / sample count of the two recordings. Target: the full-rate fit
finds the 35 Hz mode within 1 % (frequency) and 20 % (damping), and the 20 ms fit warns that
it is blind above 25 Hz.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from feedvib.config import ModeParams, reference_rig, to_toml

DURATION_S = 60.0
TWO_MODES = reference_rig().replace(modes=(ModeParams(12.0, 0.02, 1.0),
                                           ModeParams(35.0, 0.03, 0.3)))


def _record_and_fit(folder: Path, sample_buffer: bool, port: int) -> dict:
    import contextlib
    import io
    import signal
    import subprocess
    import sys

    from feedvib.cli import main
    from feedvib.recording import load_recording
    from feedvib.surrogate.model import load_surrogate

    name = "full" if sample_buffer else "step"
    rig, path, out = folder / "two.toml", folder / f"{name}.mcap", folder / f"{name}.json"
    rig.write_text(to_toml(TWO_MODES))

    def cli(argv: list[str]) -> str:
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                main(argv)
            except SystemExit as exc:
                if exc.code:
                    raise RuntimeError(f"feedvib {' '.join(argv)}: {stderr.getvalue()}") \
                        from None
        return stdout.getvalue()

    # The virtual PLC in its own process (`feedvib rig serve`), as a real PLC runs on its own
    # machine: the recorder's threads never take the interpreter lock from its 1 ms task.
    plc = subprocess.Popen([sys.executable, "-m", "feedvib.cli", "rig", "serve", "--rig",
                            str(rig), "--port", str(port), "--rt-priority", "30", "--json",
                            *([] if sample_buffer else ["--no-sample-buffer"])],
                           stdout=subprocess.PIPE, text=True)
    try:
        json.loads(plc.stdout.readline())  # ready
        recorded = json.loads(cli(["record", "--rig", str(rig), "--ads", "127.0.0.1.1.1",
                                   "--ip", f"127.0.0.1:{port}", "--deflection-symbol",
                                   "MAIN.fDeflection", "--program", "moves", "--duration",
                                   str(DURATION_S), "-o", str(path), "--json"]))
    finally:
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=30)
    cli(["fit", str(path), "-o", str(out), "--json"])
    s = load_surrogate(out)
    rec = load_recording(path)
    modes = []
    for m in s.modes:
        f = m["freq_hz"].value
        true = min(TWO_MODES.modes, key=lambda t: abs(t.freq_hz - f))
        modes.append({"freq_hz": round(f, 4), "damping": round(m["damping"].value, 5),
                      "true_freq_hz": true.freq_hz, "true_damping": true.damping,
                      "freq_error_pct": round(100 * (f / true.freq_hz - 1), 3),
                      "damping_error_pct": round(100 * (m["damping"].value / true.damping - 1),
                                                 2)})
    return {"axis_sampling": recorded["axis_sampling"], "axis_samples": len(rec.axis),
            "deflection_samples": len(rec.deflection), "file_bytes": path.stat().st_size,
            "overrun_cycles": recorded.get("overrun_cycles"),
            "loop_missed_steps": recorded["loop"]["missed_steps"],
            "fitted_modes": modes, "band": s.band,
            "nrmse_pct": s.fit["nrmse_pct"]["greybox"]}


def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        full = _record_and_fit(Path(tmp), True, 49121)
        step = _record_and_fit(Path(tmp), False, 49122)
    second = [m for m in full["fitted_modes"] if abs(m["true_freq_hz"] - 35.0) < 1e-9
              and abs(m["freq_error_pct"]) < 10]
    return {
        "duration_s": DURATION_S,
        "true_modes": [{"freq_hz": m.freq_hz, "damping": m.damping, "gain": m.gain}
                       for m in TWO_MODES.modes],
        "full_rate": full,
        "step_rate": step,
        "size_ratio": round(full["file_bytes"] / step["file_bytes"], 2),
        "sample_ratio": round(full["axis_samples"] / step["axis_samples"], 2),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "target": "full rate: the 35 Hz mode within 1 % / damping within 20 %; 20 ms: a "
                  "warning that modes above 25 Hz cannot be seen",
        "passed": bool(second and abs(second[0]["freq_error_pct"]) < 1
                       and abs(second[0]["damping_error_pct"]) < 20
                       and step["band"]["limited_by"] == "control_step"
                       and abs(step["band"]["blind_above_hz"] - 25.0) < 0.1),
    }


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("fullrate")
