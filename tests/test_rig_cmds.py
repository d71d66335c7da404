"""``feedvib rig show/serve/jog/status`` end to end (every server on a free port: port 0).

In-process through ``feedvib.cli.main`` where that suffices; as real subprocesses where a
process must die (the server killed mid-move) or receive a signal (Ctrl-C during a jog).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from feedvib.ads import PyadsAxis
from feedvib.cli import main
from feedvib.config import reference_rig, rig_from_toml
from feedvib.rig.plc import VirtualPlc

# Real time against a PLC process. The assertions hold however late a starved machine runs
# the steps: they are on what the commands do (distances, states, exit codes), with the
# loop's own count of missed steps taken into the expected distance.
pytestmark = pytest.mark.realtime


CFG = reference_rig()
REFERENCE = Path(__file__).resolve().parents[1] / "feedvib" / "rigs" / "reference.toml"
CLI = [sys.executable, "-m", "feedvib.cli"]


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(args)
        raise SystemExit(0)
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    return lines[0]


def test_plc_settings_print_the_rig_files_limits_as_structured_text(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from feedvib.config import to_toml
    from tests.test_ads_plc_program import _declarations, _pou

    code, out, _ = run_cli(["rig", "plc-settings"], capsys)
    assert code == 0
    printed = _declarations(out)
    shipped = _declarations(_pou("MAIN")[0])
    # The reference rig's lines are the shipped program's defaults, type and value.
    assert printed and all(shipped[name] == printed[name] for name in printed)
    # A second-order axis: the braking envelope counts τ and τ_a.
    cfg = CFG.replace(axis=dataclasses.replace(CFG.axis, tau_accel_s=0.0025))
    path = tmp_path / "second-order.toml"
    path.write_text(to_toml(cfg))
    code, out, _ = run_cli(["rig", "plc-settings", "--rig", str(path)], capsys)
    assert code == 0
    assert float(_declarations(out)["fTauV"][1]) == pytest.approx(0.008)
    assert float(_declarations(out)["fTauAccel"][1]) == pytest.approx(0.0025)
    code, _, err = run_cli(["rig", "plc-settings", "--rig", str(tmp_path / "none.toml")], capsys)
    assert code == 2 and "does not exist" in one_error_line(err)


def test_show_prints_the_validated_rig(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["rig", "show", str(REFERENCE)], capsys)
    assert code == 0
    assert rig_from_toml(out) == CFG
    assert "valid rig file" in err
    code, out, _ = run_cli(["rig", "show", str(REFERENCE), "--json"], capsys)
    assert json.loads(out)["ads"]["symbols"]["act_pos"] == "MAIN.fActPos"


@pytest.mark.parametrize("text, named", [
    ('[ads]\nnet_id = "5.12.34.56.1"\n', "ads.net_id"),
    ('[ads.symbols]\nact_pos = "fActPos"\n', "ads.symbols.act_pos"),
    ('[ads.symbols]\nact_poz = "MAIN.fActPos"\n', "ads.symbols.act_poz"),
    ("[limits]\nvelocity_mm_s = \"fast\"\n", "limits.velocity_mm_s"),
])
def test_show_rejects_a_bad_rig_file_in_one_line(tmp_path: Path, text: str, named: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code, _, err = run_cli(["rig", "show", str(path)], capsys)
    assert code == 2
    assert named in one_error_line(err)


@pytest.fixture(scope="module")
def plc_process() -> Iterator[str]:
    """``feedvib rig serve`` in its own process (as a PLC is its own machine); its address."""
    server, address = _start_server()
    try:
        yield address
    finally:
        server.kill()
        server.wait(timeout=5)


def test_status_and_jog_against_the_virtual_plc(plc_process: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["rig", "status", "--ip", plc_process, "--json"], capsys)
    assert code == 0
    before = json.loads(out)["state"]
    assert not before["enabled"] and not before["error"]
    code, out, _ = run_cli(["rig", "jog", "--ads", "127.0.0.1.1.1", "--ip", plc_process,
                            "--velocity", "-100", "--duration", "0.4", "--json"], capsys)
    assert code == 0
    jog = json.loads(out)
    # 0.4 s at −100 mm/s: 20 steps of −2 mm, give or take the lag at start and the stop at
    # the end. A step a loaded machine started more than a step late skips deadlines; the
    # command in force holds through them, so they add their distance.
    loop = jog["loop"]
    assert loop["steps"] == 20
    elapsed_s = (loop["steps"] + loop["missed_steps"]) * loop["step_ms"] / 1000.0
    assert jog["moved_mm"] == pytest.approx(-100.0 * elapsed_s, abs=2.0)
    assert jog["state"]["enabled"] is False
    code, out, _ = run_cli(["rig", "status", "--ip", plc_process, "--json"], capsys)
    after = json.loads(out)["state"]
    assert after["position_mm"] == pytest.approx(before["position_mm"] + jog["moved_mm"],
                                                 abs=0.01)
    assert after["velocity_mm_s"] == pytest.approx(0.0, abs=0.5)


@pytest.mark.parametrize("args, named", [
    (["--velocity", "10", "--duration", "1"], "--ads NETID"),
    (["--ads", "5.12.34.56.1", "--velocity", "10", "--duration", "1"], "'5.12.34.56.1'"),
    (["--ads", "127.0.0.1.1.1", "--velocity", "nan", "--duration", "1"], "--velocity"),
    (["--ads", "127.0.0.1.1.1", "--velocity", "1e6", "--duration", "1"], "--velocity"),
    (["--ads", "127.0.0.1.1.1", "--velocity", "10", "--duration", "600"], "--duration"),
    (["--ads", "127.0.0.1.1.1", "--velocity", "ten", "--duration", "1"], "--velocity"),
])
def test_jog_bad_options_exit_2_in_one_line(args: list[str], named: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["rig", "jog", *args], capsys)
    assert code == 2
    assert named in err.strip().splitlines()[-1]


def test_jog_to_a_plc_that_is_not_there(tmp_path: Path, unserved_address: str,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[ads]\nip = "{unserved_address}"\nconnect_timeout_s = 0.3\n')
    code, _, err = run_cli(["rig", "jog", "--rig", str(rig), "--velocity", "10",
                            "--duration", "1"], capsys)
    assert code == 2
    assert f"PLC 127.0.0.1.1.1:851 at {unserved_address}" in one_error_line(err)


def test_status_names_an_unknown_symbol(plc_process: str, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[ads]\nip = "{plc_process}"\n[ads.symbols]\ncycle = "MAIN.nCycles"\n')
    code, _, err = run_cli(["rig", "status", "--rig", str(rig)], capsys)
    assert code == 2
    assert "'MAIN.nCycles' (ads.symbols.cycle)" in one_error_line(err)


def test_serve_on_a_busy_port_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with VirtualPlc(CFG, port=0) as plc:
        assert plc.port != 0
        code, _, err = run_cli(["rig", "serve", "--port", str(plc.port), "--duration", "0.1"],
                               capsys)
    assert code == 2
    assert plc.address in one_error_line(err)


def test_a_plc_stopped_before_its_accept_loop_starts_leaves_no_thread_error(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Fault injection: the ADS thread is held back until stop() has closed the socket (as
    a busy machine did under two test workers); the thread then ends quietly."""
    import threading

    from feedvib.rig import plc as plc_module

    errors: list[BaseException] = []
    release = threading.Event()
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_value))
    monkeypatch.setattr(plc_module, "enter_realtime", lambda priority: release.wait(5.0))
    plc = VirtualPlc(CFG, port=0).start()
    ads_thread = plc._ads_thread
    plc._running = False  # what stop() does first; the task thread ends by itself
    plc._server.close()
    release.set()
    ads_thread.join(timeout=5.0)
    plc.stop()
    assert not ads_thread.is_alive()
    assert errors == []


def test_serve_on_port_0_prints_the_port_it_bound(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["rig", "serve", "--port", "0", "--duration", "0.1", "--json"],
                           capsys)
    assert code == 0
    host, port = json.loads(out)["ads"].rsplit(":", 1)
    assert host == "127.0.0.1" and 0 < int(port) < 65536
    code, _, err = run_cli(["rig", "serve", "--port", "0", "--duration", "0.1"], capsys)
    assert code == 0
    # (The human-readable line goes to stderr, as all of the CLI's messages.)
    assert "serving ADS on 127.0.0.1:" in err and "127.0.0.1:0;" not in err


def _start_server(*args: str) -> tuple[subprocess.Popen[str], str]:
    """``feedvib rig serve --port 0 ARGS --json`` in a process; it and the ADS address."""
    proc = subprocess.Popen([*CLI, "rig", "serve", "--port", "0", *args, "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # printed once the server listens
    if not line:
        proc.wait(timeout=10)
        pytest.fail(f"rig serve exited with {proc.returncode}: {proc.stderr.read()}")
    ready = json.loads(line)
    assert ready["ads"].startswith("127.0.0.1:") and not ready["ads"].endswith(":0")
    return proc, ready["ads"]


def _wait_until_moving(address: str, jog: subprocess.Popen[str]) -> None:
    """Watch the axis with a read-only client until the jog (another process) moves it."""
    cfg = CFG.replace(ads=dataclasses.replace(CFG.ads, ip=address))
    watcher = PyadsAxis(cfg, timeout_s=0.5).open()
    try:
        deadline = time.monotonic() + 20
        while abs(watcher.read_state().velocity_mm_s) < 40.0:
            assert jog.poll() is None and time.monotonic() < deadline, "the jog never moved"
            time.sleep(0.02)
    finally:
        watcher.close()


def test_server_killed_mid_jog_makes_the_cli_exit_2_in_one_line() -> None:
    server, address = _start_server()
    try:
        jog = subprocess.Popen([*CLI, "rig", "jog", "--ads", "127.0.0.1.1.1", "--ip",
                                address, "--velocity", "50", "--duration", "5"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _wait_until_moving(address, jog)
        server.kill()
        killed = time.monotonic()
        _, err = jog.communicate(timeout=10)
        assert jog.returncode == 2
        # Behavioural timing: the lost link ends the jog within an ADS timeout (20 ms) plus
        # the CLI's exit, not after the rest of its 5 s; generous for a loaded machine.
        assert time.monotonic() - killed < 3.0
        line = one_error_line(err)
        assert f"lost the ADS link to PLC 127.0.0.1.1.1:851 at {address}" in line
    finally:
        server.kill()
        server.wait(timeout=5)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_a_jog_leaves_the_axis_at_zero_and_disabled(sig: int) -> None:
    with VirtualPlc(CFG, port=0) as plc:
        jog = subprocess.Popen([*CLI, "rig", "jog", "--ads", "127.0.0.1.1.1", "--ip",
                                plc.address, "--velocity", "-80", "--duration", "10"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            inputs, outputs, _, _ = plc.snapshot()
            if inputs.enable and outputs.velocity_mm_s < -70.0:
                break
            time.sleep(0.02)
        else:
            jog.kill()
            pytest.fail("the jog never got moving")
        os.kill(jog.pid, sig)
        jog.communicate(timeout=10)
        assert jog.returncode == 130
        inputs, outputs, _, _ = plc.snapshot()
        assert inputs.enable is False and inputs.set_velo_mm_s == 0.0
        assert not outputs.error  # it stopped because it was told to, not by the watchdog
        # The drive ramps down (~0.2 s from 80 mm/s); wait for it, however slow the machine.
        deadline = time.monotonic() + 10
        while (not math.isclose(plc.snapshot()[1].velocity_mm_s, 0.0, abs_tol=1e-3)
               and time.monotonic() < deadline):
            time.sleep(0.02)
        assert math.isclose(plc.snapshot()[1].velocity_mm_s, 0.0, abs_tol=1e-3)
        assert not plc.snapshot()[1].error


def test_serve_streams_the_camera_for_video_capture() -> None:
    import cv2

    proc = subprocess.Popen([*CLI, "rig", "serve", "--port", "0", "--mjpeg-port", "0",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = json.loads(proc.stdout.readline())
        assert ready["mjpeg"].startswith("http://127.0.0.1:")
        assert ready["mjpeg"].endswith("/stream.mjpg") and ":0/" not in ready["mjpeg"]
        cap = cv2.VideoCapture(ready["mjpeg"])
        try:
            ok, frame = cap.read()
        finally:
            cap.release()
        assert ok and frame.shape[:2] == (480, 640)
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C ends serve cleanly
        proc.communicate(timeout=10)
    assert proc.returncode == 0


def test_sigint_stops_serve_even_when_the_parent_ignored_it() -> None:
    """A shell script's background job starts with SIGINT ignored; ``kill -INT`` must still
    stop it (the commands that drive an axis stop it on KeyboardInterrupt)."""
    proc = subprocess.Popen([*CLI, "rig", "serve", "--port", "0", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        json.loads(proc.stdout.readline())  # listening
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0


@pytest.mark.parametrize("command", ["show", "serve", "jog", "status"])
def test_every_rig_command_has_an_example(command: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["rig", command, "--help"], capsys)
    assert code == 0
    assert "Example:\n    feedvib rig " + command in out  # a \b block: never rewrapped


def test_serve_randomize_draws_the_plant_from_the_rig_ranges(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text("[randomize]\nfreq_hz = [6.0, 20.0]\ndamping = [0.01, 0.05]\n")
    out = subprocess.run([*CLI, "rig", "serve", "--rig", str(rig), "--port", "0",
                          "--randomize", "--seed", "4", "--duration", "0.2", "--json"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    (mode,) = json.loads(out.stdout)["plant"]["modes"]
    assert 6.0 <= mode["freq_hz"] <= 20.0 and mode["freq_hz"] != CFG.modes[0].freq_hz
    assert 0.01 <= mode["damping"] <= 0.05
