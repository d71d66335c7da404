"""A second mode above 25 Hz: seen in a full-rate ADS recording, and said to be unseeable in a
20 ms one.

A plant with modes at 12 and 35 Hz (the second above the 25 Hz Nyquist frequency of one
sample per 20 ms control step): recorded from the virtual PLC over real ADS on loopback,
every PLC cycle comes from its sample buffer and ``feedvib fit`` finds the 35 Hz mode; from a
PLC without the buffer the fit cannot see it and says so (report, CLI, surrogate JSON).
Which band a recording can show is checked against its closed form (half the deflection's
sample rate) for each limit. (Free ports.)
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import types

import numpy as np
import pandas as pd
import pytest

from feedvib.ads.sim_axis import SimAxis
from feedvib.cli import main
from feedvib.config import ModeParams, reference_rig, to_toml
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording.programs import make_program
from feedvib.recording.recorder import record_axis
from feedvib.surrogate.data import from_recording
from feedvib.surrogate.model import load_surrogate
from feedvib.surrogate.spectral import (
    MIN_SEARCH_HZ,
    SEARCH_FRACTION,
    observable_band,
    welch_segment,
)

TWO_MODES = reference_rig().replace(modes=(ModeParams(12.0, 0.02, 1.0),
                                           ModeParams(35.0, 0.03, 0.3)),
                                    limits=dataclasses.replace(reference_rig().limits,
                                                               watchdog_s=0.5))
"""12 Hz as the reference rig, plus 35 Hz (ratio 2.9, participation 0.3: within the
randomisation's second-mode ranges). A slack watchdog (0.5 s): a loaded test machine's
stall past the reference 100 ms would end the recording as a lost link; the recording path
is under test here, not the watchdog."""


def _recording(rows_s: np.ndarray, values: np.ndarray, source: str, dt_s: float = 0.001,
               duration_s: float = 20.0) -> types.SimpleNamespace:
    """A recording as ``load_recording`` gives it: axis every PLC cycle, deflection rows."""
    t = np.arange(int(duration_s / dt_s) + 1) * dt_s
    axis = pd.DataFrame({"time_s": t, "plc_cycle": np.arange(len(t)),
                         "position_mm": 100.0 * np.sin(t), "velocity_mm_s": 100.0 * np.cos(t),
                         "command_mm_s": 100.0 * np.cos(t)})
    deflection = pd.DataFrame({"time_s": rows_s, "deflection_mm": values, "source": source,
                               "quality": 1.0, "latency_s": 0.0})
    return types.SimpleNamespace(axis=axis, deflection=deflection, metadata={})


@pytest.mark.parametrize(("case", "limited_by", "rate_hz"), [
    ("camera at 30 fps", "camera", 30.0),
    ("symbol read once per 20 ms step", "control_step", 50.0),
    ("sensor at 120 Hz logged every cycle", "sensor", 120.0),
    ("sensor new every cycle", "plc_cycle", 1000.0),
])
def test_the_band_a_recording_can_show(case: str, limited_by: str, rate_hz: float) -> None:
    rng = np.random.default_rng(0)
    duration_s = 20.0
    n_new = int(duration_s * rate_hz)
    new_at = np.round(np.arange(n_new) / rate_hz, 3)  # on the 1 ms cycle grid
    value = rng.normal(size=n_new)
    if case.startswith("sensor at"):
        rows = np.round(np.arange(int(duration_s * 1000)) * 0.001, 3)  # held between updates
        value = value[np.searchsorted(new_at, rows, side="right") - 1]
    else:
        rows = new_at
    source = "camera" if limited_by == "camera" else "MAIN.fDeflection"
    band = observable_band(from_recording(_recording(rows, value, source), case))
    assert band.limited_by == limited_by
    # Closed forms: blind above half the rate at which the deflection takes new values; the
    # resonance search covers SEARCH_FRACTION of that rate, from two Welch bins (or 0.5 Hz).
    np.testing.assert_allclose(band.nyquist_hz, 0.5 * rate_hz, rtol=1e-3)
    np.testing.assert_allclose(band.high_hz, SEARCH_FRACTION * rate_hz, rtol=1e-3)
    nperseg = welch_segment(int(duration_s * rate_hz))
    np.testing.assert_allclose(band.low_hz, max(2 * rate_hz / nperseg, MIN_SEARCH_HZ),
                               rtol=1e-3)
    assert band.warning.startswith(f"modes above {0.5 * rate_hz:.3g} Hz cannot be seen: ")
    if limited_by == "control_step":
        assert band.warning == ("modes above 25 Hz cannot be seen: the recording holds one "
                                "sample per 20 ms; record from a PLC with the sample buffer or "
                                "a faster sensor")


def test_a_20_ms_recording_says_it_cannot_see_the_35_hz_mode(tmp_path, capsys) -> None:
    """From a PLC without the sample buffer: one sample per step, blind above 25 Hz."""
    path, out = tmp_path / "step.mcap", tmp_path / "s.json"
    axis = SimAxis(TWO_MODES, position_mm=250.0, deflection=True, sample_buffer=False)
    with RecordingWriter(path, TWO_MODES) as writer:
        result = record_axis(axis, TWO_MODES, make_program("moves", TWO_MODES,
                                                          np.random.default_rng(1)),
                             20.0, writer, deflection_symbol="MAIN.fDeflection",
                             clock=axis.clock)
    assert result["axis_sampling"] == "control_step"
    main(["fit", str(path), "-o", str(out), "--json"])  # a failure exits: the test fails
    stdout, stderr = capsys.readouterr()
    warning = ("modes above 25 Hz cannot be seen: the recording holds one sample per 20 ms; "
               "record from a PLC with the sample buffer or a faster sensor")
    assert warning in " ".join(stderr.split())  # the console may wrap the line
    s = load_surrogate(out)
    band = s.band
    assert band["limited_by"] == "control_step" and band["warning"] == warning
    assert band["blind_above_hz"] == pytest.approx(25.0, rel=1e-3)
    assert json.loads(stdout)["surrogate"]["fit"]["band"] == band
    # No fitted mode lies above the band it vouches for: the 35 Hz mode is not in the model.
    assert all(m["freq_hz"].value < band["blind_above_hz"] for m in s.modes)
    assert s.modes[0]["freq_hz"].value == pytest.approx(12.0, rel=0.01)
    # The human output says it too.
    main(["fit", str(path), "-o", str(out), "--force"])
    stderr = " ".join(capsys.readouterr().err.split())
    assert "warning: step.mcap: " + warning in stderr
    assert "blind above 25 Hz" in stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_two_modes_recorded_over_real_ads_at_full_rate(tmp_path, capsys) -> None:
    """``feedvib record --ads`` from the virtual PLC (sample buffer, real ADS on loopback),
    then ``feedvib fit``: both modes, the 35 Hz one within 1 % of the truth."""
    rig, path, out = tmp_path / "two.toml", tmp_path / "ads.mcap", tmp_path / "s.json"
    rig.write_text(to_toml(TWO_MODES))
    # The virtual PLC in its own process, as a real PLC runs on its own machine: the
    # recorder's threads (1000 axis and deflection rows a second) never take the interpreter
    # lock from its 1 ms task.
    plc = subprocess.Popen([sys.executable, "-m", "feedvib.cli", "rig", "serve", "--rig",
                            str(rig), "--port", "0", "--rt-priority", "30", "--json"],
                           stdout=subprocess.PIPE, text=True)
    try:
        served = json.loads(plc.stdout.readline())  # the port it bound is in "ads"
        assert served["plant"]["modes"][1]["freq_hz"] == 35.0
        main(["record", "--rig", str(rig), "--ads", "127.0.0.1.1.1", "--ip", served["ads"],
              "--deflection-symbol", "MAIN.fDeflection", "--program", "moves", "--duration",
              "20", "-o", str(path), "--json"])
    finally:
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=30)
    recorded = json.loads(capsys.readouterr().out)
    assert recorded["axis_sampling"] == "plc_cycle"
    # Every cycle of the PLC's time, unless a stall of the machine outlasted the buffer (then
    # the gap is counted, and still small). The 1000 steps of 20 cycles span 20 s of it, less
    # what a stall of the PLC's own task paused its clock for (docs/design.md §5).
    cycles = load_recording(path).axis["plc_cycle"].to_numpy()
    assert recorded["axis"] == len(cycles)
    assert len(cycles) + recorded["overrun_cycles"] == cycles[-1] - cycles[0] + 1
    assert len(cycles) + recorded["overrun_cycles"] >= 0.9 * 1000 * 20
    assert recorded["overrun_cycles"] < 1000
    main(["fit", str(path), "-o", str(out), "--json"])  # a failure exits: the test fails
    stdout, stderr = capsys.readouterr()
    s = load_surrogate(out)
    assert len(s.modes) == 2, json.loads(stdout)["surrogate"]["fit"]["mode_selection"]
    first, second = s.modes
    truth = TWO_MODES.modes
    # Tolerances: the 60 s run of the same set-up fitted 34.99 Hz / ζ 0.0301 with 95 %
    # intervals of ±0.1 % / ±4 %; a third of the data, with ADS timing jitter in the command
    # delay, is given 1 % on frequency and 20 % on damping.
    assert second["freq_hz"].value == pytest.approx(truth[1].freq_hz, rel=0.01)
    assert second["damping"].value == pytest.approx(truth[1].damping, rel=0.2)
    assert second["gain"].value == pytest.approx(truth[1].gain, rel=0.2)
    assert first["freq_hz"].value == pytest.approx(truth[0].freq_hz, rel=0.005)
    assert first["damping"].value == pytest.approx(truth[0].damping, rel=0.1)
    # The command comes from the PLC's buffer, as the drive got it over the cycle ending at
    # each sample, whenever the PC's write arrived; the reader shifts that convention to
    # FitData's (the command acts over the cycle after its sample): no delay is left.
    assert s.fit["command_delay_cycles"] == 0
    assert s.fit["nrmse_pct"]["greybox"]["velocity"] > 99.9
    # The band it vouches for is the deflection sensor's (120 Hz: blind above 60 Hz).
    band = s.band
    assert band["limited_by"] == "sensor"
    assert band["blind_above_hz"] == pytest.approx(0.5 * TWO_MODES.sensors.camera_fps, rel=0.01)
    assert band["high_hz"] > truth[1].freq_hz
