"""``make demo`` in miniature: every stage of the pipeline on the virtual rig, tiny budgets."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from feedvib.demo import QUICK, demo_rig, run_demo

# Real time against a PLC. The assertions are on what the stages produce (files, a report
# with every method, the simulated optimum settling), none on how on time the ADS stages ran.
pytestmark = pytest.mark.realtime


def test_quick_demo_runs_every_stage_and_writes_the_report(tmp_path: Path) -> None:
    said: list[str] = []
    # A slack watchdog (and with it the ADS timeout, half of it): the reference 100 ms is what
    # a loaded test machine's stall of the in-process PLC or of a 12 s recording trips, and
    # the stages are under test here, not the watchdog (test_ads_pyads.py tests that).
    rig = demo_rig(0)
    rig = rig.replace(limits=dataclasses.replace(rig.limits, watchdog_s=0.5))
    report = run_demo(tmp_path / "demo", QUICK, ads_port=0, mjpeg_port=0,
                      say=said.append, rig=rig)
    work = tmp_path / "demo"
    assert report == work / "report" / "report.md" and report.is_file()
    stages = [line.split(":")[0] for line in said if line[:1].isdigit()]
    assert stages == ["1/6 calibrate", "2/6 record", "3/6 fit", "4/6 train", "5/6 eval",
                      "6/6 robustness"]
    assert (work / "camera.yaml").is_file() and (work / "surrogate.json").is_file()
    assert any((work / "run").glob("*.zip")) and (work / "run" / "policy.json").is_file()
    for folder in ("report", "report-sim"):
        data = json.loads((work / folder / "results.json").read_text())
        assert set(data["tables"][0]["methods"]) >= {"rl", "optimal"}
        assert (work / folder / "eval.mcap").is_file()
    # The simulated eval is deterministic enough to demand the optimum settles.
    sim = json.loads((work / "report-sim" / "results.json").read_text())
    assert sim["tables"][0]["methods"]["optimal"]["success_rate"] == 1.0
    assert "report:" in said[-1]
    # The rig files of the ADS stages name the ports the PLCs bound (free ports: port 0).
    from feedvib.config import load_rig

    ips = {load_rig(work / name).ads.ip for name in
           ("virtual-rig.toml", "virtual-rig-b.toml", "virtual-rig-eval.toml")}
    assert len(ips) == 3 and not any(ip.endswith(":0") for ip in ips)
