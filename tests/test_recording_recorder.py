"""The simulated-rig recorder and the excitation programs, checked against the plant itself."""

from __future__ import annotations

import io

import numpy as np
import pytest

from feedvib.config import reference_rig
from feedvib.errors import ConfigError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION, OUT_POSITION
from feedvib.plant.sensors import quantize_position
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording.inspect import inspect_recording
from feedvib.recording.programs import PROGRAMS, make_program, vibration_band_hz
from feedvib.recording.recorder import record_sim
from feedvib.recording.timebase import cycle_time_s


def _record(program: str, duration_s: float, seed: int = 0, **kw) -> bytes:
    config = reference_rig()
    buf = io.BytesIO()
    with RecordingWriter(buf, config) as writer:
        record_sim(config, make_program(program, config, np.random.default_rng(seed)),
                   duration_s, writer, seed=seed, **kw)
    return buf.getvalue()


def test_recording_matches_the_plant_driven_by_the_logged_commands():
    """Re-simulate the plant from the recorded commands: positions agree to the encoder's
    quantum, and the deflection frames differ from the true deflection only by the sensor
    noise."""
    config = reference_rig()
    rec = load_recording(_record("chirp", 6.0, seed=2))
    axis, frames = rec.axis, rec.deflection
    k = config.timing.cycles_per_step
    assert axis["plc_cycle"].tolist() == list(range(len(axis)))
    assert len(axis) == 6000 + 1
    commands = axis["command_mm_s"].to_numpy()[1::k]  # held for each control step
    plant = BatchPlant.from_config(config, cycles_per_step=k)
    plant.reset(axis["position_mm"].iloc[0])
    true = []
    for command in commands:
        true.append(plant.step(np.array([command]), sample_cycles=np.arange(0, k + 1))[0, :-1])
    true = np.concatenate(true + [plant.step(np.array([0.0]), np.array([0]))[0]])
    # The log holds the true position rounded to the 1 µm encoder. The recorder samples the
    # plant on another cycle grid (frame cycles too), so its true position differs from this
    # one by float rounding, which can tip a value sitting on a rounding boundary into the
    # next quantum: compare the continuous positions, within half a quantum plus 1e-9 mm.
    true_mm = true[: len(axis), OUT_POSITION][1:]
    logged_mm = axis["position_mm"].to_numpy()[1:]
    np.testing.assert_allclose(logged_mm, true_mm, rtol=0, atol=0.5e-3 + 1e-9)
    # ...and the logged values are encoder readings (whole quanta).
    np.testing.assert_allclose(logged_mm, quantize_position(logged_mm, 1e-3), rtol=0,
                               atol=1e-9)

    ok = frames["quality"].to_numpy() > 0
    cycles = np.round(frames["time_s"].to_numpy() * 1000).astype(int)
    residual = frames["deflection_mm"].to_numpy()[ok] - true[cycles[ok], OUT_DEFLECTION]
    noise = config.sensors.camera_noise_mm
    assert abs(residual.mean()) < 3 * noise / np.sqrt(ok.sum())
    assert 0.9 * noise < residual.std() < 1.1 * noise
    assert frames["latency_s"].dropna().eq(0.008).all()
    # 120 frames per second, exposure times on the PLC cycle grid.
    assert len(frames) == 6 * 120 + 1
    np.testing.assert_allclose(np.diff(frames["time_s"]), 1 / 120, atol=0.0011)
    # The chirp made the structure ring well above the noise.
    assert np.abs(true[:, OUT_DEFLECTION]).max() > 50 * noise


def test_same_seed_same_recording_other_seed_other_noise():
    a = load_recording(_record("prbs", 2.0, seed=4))
    b = load_recording(_record("prbs", 2.0, seed=4))
    c = load_recording(_record("prbs", 2.0, seed=5))
    assert a.axis.equals(b.axis) and a.deflection.equals(b.deflection)
    assert not a.deflection["deflection_mm"].equals(c.deflection["deflection_mm"])


@pytest.mark.parametrize("program", PROGRAMS)
def test_programs_stay_inside_the_soft_limits(program):
    config = reference_rig()
    rec = load_recording(_record(program, 20.0, seed=1), require=["/axis/state"])
    pos = rec.axis["position_mm"]
    assert config.limits.soft_min_mm <= pos.min() and pos.max() <= config.limits.soft_max_mm
    assert rec.axis["command_mm_s"].abs().max() <= config.limits.velocity_mm_s
    moved = pos.max() - pos.min()
    if program == "manual":
        assert moved == 0.0
    else:
        assert moved > 1.0


def test_moves_reach_their_targets_at_several_speeds():
    rec = load_recording(_record("moves", 30.0, seed=3))
    events = rec.events
    starts = events[events["kind"] == "move_start"]["data"].tolist()
    targets = events[events["kind"] == "target"]["data"].tolist()
    assert len(starts) >= 8 and len(targets) >= len(starts) - 1
    assert len({s["speed_mm_s"] for s in starts}) >= 3
    for target in targets:
        assert abs(target["position_mm"] - target["target_mm"]) <= 0.1


def test_chirp_sweeps_through_the_band_of_the_rig():
    config = reference_rig()
    lo, hi = vibration_band_hz(config)
    assert lo < config.modes[0].freq_hz < hi
    chirp = make_program("chirp", config, np.random.default_rng(0))
    assert chirp.frequency_hz(0.0) == pytest.approx(lo)
    assert chirp.frequency_hz(chirp.sweep_s - 1e-9) == pytest.approx(hi, rel=1e-6)


def test_axis_rate_decimates_and_inspect_sees_it():
    report = inspect_recording(_record("moves", 3.0, axis_rate_hz=250))
    axis = report["channels"]["/axis/state"]
    assert axis["rate_hz"] == pytest.approx(250.0)
    assert axis["cycles_per_sample"] == 4 and axis["dropped_samples"] == 0
    with pytest.raises(ConfigError, match="divide"):
        _record("moves", 1.0, axis_rate_hz=300)


def test_cycle_times_print_exactly():
    assert repr(cycle_time_s(12345, 0.001)) == "12.345"
    assert cycle_time_s(7, 0.0005) == 0.0035


class _Display:
    """A stand-in for the CLI's live panel: records when it is entered, called and left."""

    def __init__(self) -> None:
        self.log: list[str] = []
        self.infos: list[dict] = []

    def __enter__(self) -> _Display:
        self.log.append("enter")
        return self

    def __exit__(self, *exc: object) -> None:
        self.log.append("exit")

    def __call__(self, info: dict) -> None:
        self.log.append("call")
        self.infos.append(info)


def test_record_run_feeds_its_display_only_while_recording(tmp_path):
    from feedvib.errors import OutputError
    from feedvib.recording.session import RecordOptions, record_run

    output = tmp_path / "run.mcap"
    display = _Display()
    result = record_run(RecordOptions(sim=True, duration_s=1.0, output=output), display)
    # Entered once, called between enter and exit (the first step reports at once: a 1 s
    # sim takes less than the 0.25 s between reports, so maybe only then), left.
    assert display.log[0] == "enter" and display.log[-1] == "exit"
    assert display.log.count("enter") == 1 and "call" in display.log
    last = display.infos[-1]
    assert 0 <= last["time_s"] <= 1.0 and last["duration_s"] == 1.0
    assert last["axis"] <= result["axis"]
    # A run refused by its checks never shows the panel.
    refused = _Display()
    with pytest.raises(OutputError, match="already exists"):
        record_run(RecordOptions(sim=True, duration_s=1.0, output=output), refused)
    assert refused.log == []
