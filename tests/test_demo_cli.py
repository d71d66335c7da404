"""``python -m feedvib.demo``'s command line: which axis the demo simulates, and bad input."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

import feedvib.demo as demo
from feedvib.config import ModeParams, load_rig, reference_rig, to_toml
from feedvib.demo import ADS_PORT, FULL, QUICK, demo_rig


def _capture_run(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """Replace :func:`run_demo` by a recorder of its arguments (the stages are tested in
    test_demo_smoke.py; here only what the command line hands them)."""
    calls: dict[str, Any] = {}

    def fake_run(workdir: str, budget: demo.Budget, **kwargs: Any) -> Path:
        calls.update(workdir=workdir, budget=budget, **kwargs)
        return Path(workdir) / "report" / "report.md"

    monkeypatch.setattr(demo, "run_demo", fake_run)
    return calls


def test_without_rig_the_demo_simulates_the_reference_rig(
        monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _capture_run(monkeypatch)
    demo.main(["--workdir", "out"])
    rig = calls["rig"]
    assert calls["budget"] is FULL and calls["workdir"] == "out"
    assert rig.name == "virtual-rig" and rig.modes == reference_rig().modes
    assert rig.ads.ip == f"127.0.0.1:{ADS_PORT}"
    assert rig.ads.deflection_source == rig.ads.symbols.deflection


def test_rig_file_sets_the_simulated_axis(monkeypatch: pytest.MonkeyPatch,
                                          tmp_path: Path) -> None:
    base = reference_rig()
    axis = base.replace(
        name="two-mode",
        modes=(ModeParams(freq_hz=6.5, damping=0.01, gain=1.0),
               ModeParams(freq_hz=33.0, damping=0.03, gain=0.3)),
        axis=dataclasses.replace(base.axis, tau_accel_s=0.002, accel_limit_mm_s2=15000.0),
        # A real PLC's address and the camera as the source: the demo serves the axis itself.
        ads=dataclasses.replace(base.ads, net_id="5.12.34.56.1.1", ip="192.168.0.10",
                                deflection_source="camera"))
    path = tmp_path / "axis.toml"
    path.write_text(to_toml(axis))
    calls = _capture_run(monkeypatch)
    demo.main(["--quick", "--rig", str(path)])
    rig = calls["rig"]
    assert calls["budget"] is QUICK
    assert rig.name == "virtual-two-mode"
    assert rig.modes == load_rig(path).modes and rig.axis == axis.axis
    assert rig.ads.ip == f"127.0.0.1:{ADS_PORT}"
    assert rig.ads.deflection_source == rig.ads.symbols.deflection
    assert rig == demo_rig(ADS_PORT, load_rig(path))


@pytest.mark.parametrize("content", [None, "not = [toml", "[axis]\ntau_v_s = -1.0\n"])
def test_a_bad_rig_file_is_one_line_and_exit_2(monkeypatch: pytest.MonkeyPatch,
                                                tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str],
                                                content: str | None) -> None:
    calls = _capture_run(monkeypatch)
    path = tmp_path / "axis.toml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit) as exc:
        demo.main(["--rig", str(path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and str(path) in err
    assert not calls  # nothing ran
