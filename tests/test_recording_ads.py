"""Recording the virtual PLC over real ADS (loopback TCP) with the virtual camera streamed as
MJPEG over HTTP, tracked by the real OpenCV tracker: no dropped axis samples at the control
rate, camera frames at their rate, and camera and axis on one clock within one frame."""

from __future__ import annotations

import dataclasses
import signal

import numpy as np
import pytest

from feedvib.ads import PyadsAxis
from feedvib.config import reference_rig
from feedvib.recording import RecordingWriter, load_recording
from feedvib.recording.camera_feed import CameraThread
from feedvib.recording.inspect import inspect_recording
from feedvib.recording.programs import make_program
from feedvib.recording.recorder import record_axis
from feedvib.recording.timebase import PlcClock
from feedvib.rig.truth import start_truth_plc

# Real time against a PLC process. The assertions are on the log (no sample dropped: missed
# steps are filled in from the PLC's buffer; frames on the PLC clock by their stamps), not on
# how on time a loaded machine ran; the rate targets are benchmarks/bench_record_ads.py's.
pytestmark = pytest.mark.realtime


DURATION_S = 8.0
CAMERA_FPS = 30.0
"""The virtual camera renders every frame in Python; on the shared test machine 120 fps of
rendering would take the CPU from the PLC's own task, so the test's camera runs at 30 fps
(the 60 s run at the reference rig's 120 fps is in ``benchmarks/bench_record_ads.py``)."""


def _lag_s(t_cam: np.ndarray, y_cam: np.ndarray, t_true: np.ndarray, y_true: np.ndarray
           ) -> float:
    """The shift of the camera's time stamps that best matches the truth (least squares)."""
    shifts = np.arange(-0.05, 0.05, 0.0005)
    errors = [np.mean((y_cam - np.interp(t_cam - s, t_true, y_true)) ** 2) for s in shifts]
    return float(shifts[int(np.argmin(errors))])


@pytest.mark.slow
def test_ads_recording_with_the_virtual_camera(tmp_path):
    from feedvib.vision.camera_model import CameraModel
    from feedvib.vision.sources import MjpegSource, open_source
    from feedvib.vision.track import DeflectionTracker

    config = reference_rig()
    # The virtual PLC's camera stamps every frame with the PLC cycle it shows (X-PLC-Cycle),
    # so the stream's own latency (render, JPEG, HTTP, decode) does not enter the stamps.
    config = config.replace(sensors=dataclasses.replace(config.sensors, camera_fps=CAMERA_FPS,
                                                        camera_latency_s=0.0))
    path = tmp_path / "ads.mcap"
    truth_file = tmp_path / "truth.npy"
    # The virtual PLC runs in its own process, as a real PLC runs on its own machine.
    # (It logs the simulator's true deflection, and binds free ports it prints.)
    plc, address, url = start_truth_plc(truth_file, camera_fps=CAMERA_FPS)
    try:
        client = config.replace(ads=dataclasses.replace(config.ads, ip=address))
        model = CameraModel.default()
        source = open_source(url)
        assert isinstance(source, MjpegSource)
        with RecordingWriter(path, client, camera=model.to_dict()) as writer:
            camera = CameraThread(source, DeflectionTracker(model), PlcClock(0.001), writer,
                                  latency_s=config.sensors.camera_latency_s,
                                  period_s=1.0 / CAMERA_FPS)
            # A generous ADS timeout: on a loaded machine a slow round trip is a late step
            # (which the log must show), not a lost link.
            result = record_axis(PyadsAxis(client, rt_priority=20, timeout_s=0.08).open(),
                                 client,
                                 make_program("moves", client, np.random.default_rng(0)),
                                 DURATION_S, writer, camera=camera, rt_priority=20)
    finally:
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=20)
    truth = np.load(truth_file)

    rec = load_recording(path)
    report = inspect_recording(path)
    loop = result["loop"]
    # Every PLC cycle, from the PLC's sample buffer (also those of missed or very late steps):
    # none dropped, none twice.
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert len(rec.axis) == result["axis"] == cycles[-1] - cycles[0] + 1
    np.testing.assert_array_equal(np.diff(cycles), 1)
    assert report["channels"]["/axis/state"]["dropped_samples"] == 0
    assert loop["steps"] == round(DURATION_S / config.timing.control_step_s)
    # Camera: frames logged at (about) the camera's rate, tracked.
    frames = rec.deflection
    ok = frames["quality"] > 0
    rate = report["channels"]["/deflection"]["rate_hz"]
    assert len(frames) == result["frames"]  # every tracked frame is in the file
    # The stream stayed live all through (a loaded machine renders fewer frames than the
    # camera's rate; the ≥ 90 % target on a quiet machine is the benchmark's).
    assert rate > 0.25 * config.sensors.camera_fps, rate
    assert ok.mean() > 0.9
    assert frames["latency_s"].min() >= 0
    # One clock: the camera's deflection matches the simulator's true deflection at the
    # logged PLC times to within one camera frame.
    cycles, y_true = truth.T
    order = np.argsort(cycles, kind="stable")
    t_true, y_true = cycles[order] / 1000, y_true[order]
    t_cam = frames["time_s"].to_numpy()[ok]
    y_cam = frames["deflection_mm"].to_numpy()[ok]
    inside = (t_cam > t_true[0] + 0.1) & (t_cam < t_true[-1] - 0.1)
    assert np.abs(y_true).max() > 0.5  # the moves made the structure ring
    lag = _lag_s(t_cam[inside], y_cam[inside], t_true, y_true)
    assert abs(lag) < 1.0 / config.sensors.camera_fps, lag
    # Frames stamped with the cycle they show are on the PLC clock to the cycle, however
    # irregularly a loaded machine renders and delivers them: within one PLC cycle (plus the
    # 0.5 ms search grid), and the camera then reads the truth at its noise floor.
    assert abs(lag) <= 0.0015, lag
    assert np.all(np.abs(t_cam * 1000 - np.round(t_cam * 1000)) < 1e-6)  # whole cycles
    matched = np.interp(t_cam[inside] - lag, t_true, y_true)
    assert np.corrcoef(y_cam[inside], matched)[0, 1] > 0.99, (lag, result)
    slope = np.polyfit(matched, y_cam[inside], 1)[0]
    assert slope == pytest.approx(1.0, abs=0.02)  # no gain lost to stamp jitter


def test_record_command_over_ads_with_a_deflection_symbol(tmp_path, capsys, unserved_address):
    """``feedvib record --ads NETID --ip HOST:PORT --deflection-symbol SYM`` end to end."""
    import json

    from feedvib.cli import main
    from feedvib.rig.plc import VirtualPlc

    path = tmp_path / "ads.mcap"
    with VirtualPlc(reference_rig(), port=0) as plc:
        try:
            main(["record", "--ads", "127.0.0.1.1.1", "--ip", plc.address,
                  "--deflection-symbol", "MAIN.fDeflection", "--program", "prbs",
                  "--duration", "2", "-o", str(path), "--json"])
        except SystemExit as exc:
            assert exc.code == 0
    result = json.loads(capsys.readouterr().out)
    rec = load_recording(path)
    # Every PLC cycle of the 100 steps (20 cycles each), from the PLC's sample buffer.
    cycles = rec.axis["plc_cycle"].to_numpy()
    assert len(rec.axis) == result["axis"] == cycles[-1] - cycles[0] + 1
    np.testing.assert_array_equal(np.diff(cycles), 1)
    # The 100 steps span 2 s of PLC time, less the cycles a host stall paused it for.
    assert len(rec.axis) >= 99 * reference_rig().timing.cycles_per_step - plc.paused_cycles
    assert len(rec.deflection) == len(rec.axis)
    assert set(rec.deflection["source"]) == {"MAIN.fDeflection"}
    # Axis and deflection come from the same sum-read: same PLC cycles.
    assert rec.deflection["time_s"].tolist() == rec.axis["time_s"].tolist()
    assert rec.axis["position_mm"].max() - rec.axis["position_mm"].min() > 1.0
    assert rec.metadata["recording"]["loop"]["steps"] == 100
    with pytest.raises(SystemExit) as exc:
        main(["record", "--ads", "127.0.0.1.1.1", "--ip", unserved_address, "--duration",
              "1", "--deflection-symbol", "MAIN.fDeflection", "-o", str(tmp_path / "x.mcap")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no ADS answer" in err[0]
    assert not (tmp_path / "x.mcap").exists()  # nothing written when nothing was recorded


@pytest.mark.slow
def test_record_command_with_a_camera_stream_and_calibration(tmp_path, capsys):
    """``feedvib record --ads … --camera URL --calibration FILE``: the camera path of the CLI."""
    import json

    from feedvib.cli import main
    from feedvib.vision.camera_model import CameraModel

    calibration = CameraModel.default().save(tmp_path / "camera.json")
    rig = tmp_path / "rig.toml"
    from feedvib.config import to_toml

    config = reference_rig()
    config = config.replace(sensors=dataclasses.replace(config.sensors, camera_fps=CAMERA_FPS))
    rig.write_text(to_toml(config))
    path = tmp_path / "cam.mcap"
    plc, address, url = start_truth_plc(tmp_path / "truth.npy", camera_fps=CAMERA_FPS)
    try:
        try:
            main(["record", "--rig", str(rig), "--ads", "127.0.0.1.1.1", "--ip",
                  address, "--camera", url, "--calibration", str(calibration),
                  "--program", "moves", "--duration", "3", "-o", str(path), "--json"])
        except SystemExit as exc:
            assert exc.code == 0
    finally:
        plc.send_signal(signal.SIGTERM)
        plc.wait(timeout=20)
    result = json.loads(capsys.readouterr().out)
    rec = load_recording(path, images=True)
    # Frames flowed all through the 3 s (fewer than the rate on a loaded machine).
    assert result["frames"] == len(rec.deflection) > 0.25 * 3 * CAMERA_FPS
    assert set(rec.deflection["source"]) == {"camera"}
    assert rec.metadata["camera"]["image_width"] == CameraModel.default().image_width
    # Every 12th frame is also kept as JPEG for Foxglove, decodable by OpenCV.
    import cv2

    assert len(rec.images) >= len(rec.deflection) // 12
    image = cv2.imdecode(np.frombuffer(rec.images["data"].iloc[0], np.uint8),
                         cv2.IMREAD_GRAYSCALE)
    assert image.shape == (CameraModel.default().image_height,
                           CameraModel.default().image_width)
