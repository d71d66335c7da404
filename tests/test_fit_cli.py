"""``feedvib fit`` end to end: real MCAP files (RecordingWriter → reader), the CLI, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from feedvib.cli import main
from feedvib.config import reference_rig
from feedvib.plant.params import nominal_params
from feedvib.recording.writer import RecordingWriter
from feedvib.surrogate.data import FitData, simulate_recording
from feedvib.surrogate.model import load_surrogate


def write_mcap(path, data: FitData, deflection: bool = True) -> None:
    """Write simulated arrays as a recording, the way the recorder does: frames at exposure
    time with their latency; axis samples every PLC cycle."""
    latency = data.info.get("latency_s", 0.0)
    with RecordingWriter(path, reference_rig(), force=True) as rec:
        for k in range(len(data.time_s)):
            rec.write_axis(float(data.time_s[k]), k, float(data.position_mm[k]),
                           float(data.velocity_mm_s[k]), float(data.command_mm_s[k]))
        if deflection:
            for t, y in zip(data.frame_time_s, data.deflection_mm, strict=True):
                rec.write_deflection(float(t - latency), float(y), "sim-camera", 1.0, latency)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    cfg = reference_rig()
    data = simulate_recording(nominal_params(cfg, 1), cfg.sensors, 20.0,
                              np.random.default_rng(7))[0]
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    write_mcap(path, data)
    return path, data


def run(argv, capsys):
    """Run the CLI; return (exit code, stdout, stderr)."""
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_fit_command_writes_surrogate_report_and_json(recording, tmp_path, capsys):
    path, data = recording
    out = tmp_path / "surrogate.json"
    code, stdout, stderr = run(["fit", str(path), "-o", str(out), "--report",
                                str(tmp_path / "report"), "--json"], capsys)
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["validation"]["greybox"]["deflection"] >= 90.0
    for png in ("frequency_response.png", "residuals.png"):
        assert (tmp_path / "report" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    surrogate = load_surrogate(out)
    assert surrogate.sources[0]["path"] == str(path)
    assert len(surrogate.sources[0]["sha256"]) == 64
    # The logged latency_s is part of the availability time the fit estimates.
    assert abs(surrogate.sensor.latency_s.value - data.info["latency_s"]) < 1.0 / 120.0
    # --modes auto (the default) on 20 s of the one-mode rig: exactly one mode.
    assert len(surrogate.modes) == 1, summary["surrogate"]["fit"]["mode_selection"]
    config = surrogate.to_rig_config()
    assert config.modes[0].freq_hz == pytest.approx(12.0, rel=0.01)
    lo, hi = config.randomize.mode_freq_hz[0]
    assert lo < config.modes[0].freq_hz < hi
    # The env runs on the surrogate.
    import feedvib.envs  # noqa: F401  (registers the env)

    env = gym.make("feedvib/FeedDrive-v0", surrogate=str(out))
    obs, _ = env.reset(seed=0)
    obs, reward, *_ = env.step(env.action_space.sample())
    assert np.all(np.isfinite(obs)) and reward in (0.0, -1.0)
    # Second run without --force refuses to overwrite.
    code, _, stderr = run(["fit", str(path), "-o", str(out)], capsys)
    assert code == 2 and "--force" in stderr


def test_human_summary_on_stderr(recording, tmp_path, capsys):
    path, _ = recording
    code, stdout, stderr = run(["fit", str(path), "-o", str(tmp_path / "s.json"), "--modes", "1",
                                "--holdout", "0"], capsys)
    assert code == 0
    assert stdout == ""
    assert "mode 1 frequency" in stderr and "NRMSE" in stderr
    assert "velocity loop" in stderr and "order 1" in stderr


def at_rest(seconds: float, creep: bool = True) -> FitData:
    """An axis that stands (constant signals) or only creeps at ±1 mm/s (no excitation)."""
    rng = np.random.default_rng(0)
    t = np.arange(int(seconds * 1000) + 1) * 0.001
    frames = t[::8]
    command = np.repeat(rng.choice([-1.0, 1.0], t.size // 500 + 1), 500)[: t.size]
    if not creep:
        command[:] = 0.0
    return FitData(t, command, np.full_like(t, 100.0), command + rng.normal(0, 0.2, t.size),
                   frames, rng.normal(0, 0.005, frames.size), name="rest")


@pytest.mark.parametrize("case, message", [
    ("no-excitation", "barely moves"),
    ("too-short", "too short"),
    ("no-deflection", "no /deflection channel"),
    ("constant-deflection", "deflection signal is constant"),
    ("constant-command", "constant"),
])
def test_bad_recordings_exit_2_saying_what_is_needed(case, message, recording, tmp_path,
                                                    capsys):
    _, good = recording
    path = tmp_path / f"{case}.mcap"
    if case == "no-excitation":
        write_mcap(path, at_rest(20.0))
    elif case == "too-short":
        n = 3000
        short = FitData(good.time_s[:n], good.command_mm_s[:n], good.position_mm[:n],
                        good.velocity_mm_s[:n], good.frame_time_s[good.frame_time_s < 3.0],
                        good.deflection_mm[good.frame_time_s < 3.0], info=good.info)
        write_mcap(path, short)
    elif case == "no-deflection":
        write_mcap(path, good, deflection=False)
    elif case == "constant-deflection":
        flat = FitData(good.time_s, good.command_mm_s, good.position_mm, good.velocity_mm_s,
                       good.frame_time_s, np.full_like(good.deflection_mm, 0.25), info=good.info)
        write_mcap(path, flat)
    else:
        write_mcap(path, at_rest(20.0, creep=False))
    code, stdout, stderr = run(["fit", str(path), "-o", str(tmp_path / "s.json")], capsys)
    assert code == 2
    assert message in stderr
    assert "recording" in stderr and stderr.startswith("error: ") and stderr.count("\n") == 1
    assert not (tmp_path / "s.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--modes", "many"], "--modes"),
    (["--holdout", "0.95"], "--holdout"),
    (["--loop-order", "3"], "--loop-order"),
])
def test_bad_options_exit_2(argv, message, recording, tmp_path, capsys):
    path, _ = recording
    code, _, stderr = run(["fit", str(path), "-o", str(tmp_path / "s.json"), *argv], capsys)
    assert code == 2 and message in stderr


def test_missing_and_non_mcap_files_exit_2(tmp_path, capsys):
    code, _, stderr = run(["fit", str(tmp_path / "nope.mcap"), "-o", str(tmp_path / "s.json")],
                          capsys)
    assert code == 2 and "nope.mcap" in stderr
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("hello")
    code, _, stderr = run(["fit", str(bogus), "-o", str(tmp_path / "s.json")], capsys)
    assert code == 2 and stderr.startswith("error: ")


def test_fits_the_sample_recording_made_by_feedvib_record(tmp_path, capsys):
    # A real peer: the recorder's own 60 s virtual-rig log (reference rig, axis at 500 Hz).
    sample = Path(__file__).resolve().parents[1] / "recordings" / "sample-virtual-rig.mcap"
    out = tmp_path / "s.json"
    code, stdout, stderr = run(["fit", str(sample), "-o", str(out), "--json"], capsys)
    assert code == 0, stderr
    s = load_surrogate(out)
    rig = reference_rig()
    assert len(s.modes) == 1
    assert s.modes[0]["freq_hz"].value == pytest.approx(rig.modes[0].freq_hz, rel=0.01)
    assert s.modes[0]["damping"].value == pytest.approx(rig.modes[0].damping, rel=0.15)
    assert s.axis["tau_v_s"].value == pytest.approx(rig.axis.tau_v_s, rel=0.10)
    assert abs(s.sensor.latency_s.value - rig.sensors.camera_latency_s) < 1.0 / 120.0
    assert json.loads(stdout)["validation"]["greybox"]["deflection"] >= 90.0


def test_the_loop_order_note_reads_sensibly_when_the_first_order_fit_is_exact():
    from feedvib.cli.fit_cmds import loop_order_note

    # The virtual rig's drive is fitted exactly to first order: the relative gain of the
    # second order was printed as "-177737241938947296 %".
    assert loop_order_note({"chosen": 1, "rss_reduction": -1.8e15}) == \
        "second order fits no better"
    assert loop_order_note({"chosen": 2, "rss_reduction": 0.81}) == \
        "second order removes 81 % of the velocity residual"
    assert loop_order_note({"chosen": 1, "rss_reduction": 0.9, "rejected": "damped below"}) == \
        "damped below"
    assert loop_order_note({"chosen": 1}) == ""
