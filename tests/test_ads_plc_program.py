"""The TwinCAT program in plc/ keeps the contract the virtual PLC and the client rely on.

No TwinCAT here: the .TcPOU files are parsed as the XML they are, their declarations checked
against feedvib.plc.symbols and the reference rig, and the stop-before-limit function executed
(its three ST statements translated to Python) against feedvib.safety.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.plc import symbols
from feedvib.safety import BRAKING_MARGIN, Braking, stopping_speed_mm_s

PLC = Path(__file__).resolve().parents[1] / "plc"
CFG = reference_rig()


def _pou(name: str) -> tuple[str, str]:
    pou = ET.parse(PLC / f"{name}.TcPOU").getroot().find("POU")
    assert pou is not None and pou.get("Name") == name
    return pou.findtext("Declaration") or "", pou.findtext("Implementation/ST") or ""


def _declarations(text: str) -> dict[str, tuple[str, str | None]]:
    """``name : TYPE [:= value];`` lines outside comments → {name: (type, value)}."""
    text = re.sub(r"\(\*.*?\*\)", "", text, flags=re.S)
    found = {}
    for m in re.finditer(r"^\s*(\w+)(?:\s+AT\s+\S+)?\s*:\s*(\w+)\s*(?::=\s*([^;]+))?;", text,
                         flags=re.M):
        found[m.group(1)] = (m.group(2), m.group(3).strip() if m.group(3) else None)
    return found


def test_main_declares_every_contract_symbol_with_its_type() -> None:
    decl = _declarations(_pou("MAIN")[0])
    for spec in symbols.CONTRACT:
        program, name = getattr(CFG.ads.symbols, spec.field).split(".")
        assert program == "MAIN"
        assert decl[name][0] == spec.plc_type, name


def test_main_declares_the_optional_sample_buffer_as_the_client_reads_it() -> None:
    decl_text, body = _pou("MAIN")
    program, name = CFG.ads.symbols.samples.split(".")
    assert program == "MAIN"
    declared = re.search(rf"^\s*{name}\s*:\s*(ARRAY\s*\[[^]]+\]\s*OF\s*\w+)\s*;",
                         re.sub(r"\(\*.*?\*\)", "", decl_text, flags=re.S), flags=re.M)
    assert declared is not None
    assert declared.group(1).replace(" ", "") == symbols.SAMPLES_PLC_TYPE.replace(" ", "")
    assert int(_declarations(decl_text)["SAMPLE_SLOTS"][1]) == symbols.SAMPLE_SLOTS
    # One slot per cycle, its columns in the client's order.
    written = re.findall(rf"{name}\[nSlot(?: \+ (\d))?\] := (\w+)", body)
    order = {int(i or 0): value for i, value in written}
    assert [order[i] for i in range(5)] == ["UDINT_TO_LREAL", "fActPos", "fActVelo",
                                            "fDeflection", "fActiveVelo"]
    assert len(symbols.SAMPLE_COLUMNS) == 5


def test_error_ids_match_the_client() -> None:
    decl = _declarations(_pou("MAIN")[0])
    assert int(decl["ERR_NONE"][1]) == symbols.ERROR_NONE
    assert int(decl["ERR_WATCHDOG"][1]) == symbols.ERROR_WATCHDOG
    assert int(decl["ERR_SOFT_LIMIT"][1]) == symbols.ERROR_SOFT_LIMIT
    assert int(decl["ERR_BAD_COMMAND"][1]) == symbols.ERROR_BAD_COMMAND


def test_configuration_defaults_are_the_reference_rig() -> None:
    decl = _declarations(_pou("MAIN")[0])
    value = {k: v[1] for k, v in decl.items()}
    assert float(value["fVeloLimit"]) == CFG.limits.velocity_mm_s
    assert float(value["fSoftMin"]) == CFG.limits.soft_min_mm
    assert float(value["fSoftMax"]) == CFG.limits.soft_max_mm
    assert value["tWatchdog"] == f"T#{round(CFG.limits.watchdog_s * 1000)}MS"
    assert float(value["fAccelLimit"]) == CFG.axis.accel_limit_mm_s2
    assert float(value["fTauV"]) == CFG.axis.tau_v_s
    assert float(value["fTauAccel"]) == CFG.axis.tau_accel_s
    assert float(value["fCycleTime"]) == CFG.timing.plc_cycle_s


def test_main_drives_the_axis_with_tc2_mc2() -> None:
    decl = _declarations(_pou("MAIN")[0])
    assert {decl[n][0] for n in ("fbPower", "fbMove", "fbHalt")} == {
        "MC_Power", "MC_MoveVelocity", "MC_Halt"}
    body = _pou("MAIN")[1]
    for call in ("fbPower(", "fbMove(", "fbHalt(", "fbWatchdog(", "F_StoppingSpeed("):
        assert call in body
    # The envelope reads the drive's acceleration, toward each limit.
    assert "fAccelToward := Axis.NcToPlc.ActAcc" in body
    assert "fAccelToward := -Axis.NcToPlc.ActAcc" in body


def _stopping_speed_from_st() -> object:
    decl, body = _pou("F_StoppingSpeed")
    margin = float(_declarations(decl)["BRAKING_MARGIN"][1])
    py = body.replace(":=", "=").replace(";", "").replace("MAX(", "max(").replace(
        "SQRT(", "math.sqrt(").replace("BRAKING_MARGIN", repr(margin))
    source = ("def f(fDistance, fVeloToward, fAccelToward, fAccel, fTau, fTauAccel, "
              "fReaction):\n") + "".join(
        f"    {line.strip()}\n" for line in py.strip().splitlines()) + \
        "    return F_StoppingSpeed\n"
    # SEL(G, IN0, IN1) is IEC 61131-3's selection: IN1 when G, else IN0.
    namespace: dict[str, object] = {"math": math, "SEL": lambda g, in0, in1: in1 if g else in0}
    exec(compile(source, "F_StoppingSpeed.TcPOU", "exec"), namespace)  # noqa: S102
    return namespace["f"]


def test_braking_margin_is_the_client_s() -> None:
    decl = _declarations(_pou("F_StoppingSpeed")[0])
    assert float(decl["BRAKING_MARGIN"][1]) == BRAKING_MARGIN


@settings(max_examples=300, deadline=None)
@given(distance=st.floats(-50.0, 600.0), velocity=st.floats(-500.0, 500.0),
       acceleration=st.floats(-50_000.0, 50_000.0), accel=st.floats(100.0, 50_000.0),
       tau=st.floats(0.0005, 0.05), tau_accel=st.sampled_from([0.0, 0.001, 0.004]),
       reaction=st.floats(0.0005, 0.05))
def test_st_stopping_speed_equals_feedvib_safety(distance: float, velocity: float,
                                                 acceleration: float, accel: float, tau: float,
                                                 tau_accel: float, reaction: float) -> None:
    plc = _stopping_speed_from_st()(distance, velocity, acceleration, accel, tau, tau_accel,
                                    reaction)
    braking = Braking(accel, tau, tau_accel, reaction)
    pc = float(stopping_speed_mm_s(distance, velocity, acceleration, braking))
    assert math.isclose(plc, pc, rel_tol=1e-12, abs_tol=1e-9)


def test_main_declares_the_optional_command_cycle_and_drives_the_latched_command() -> None:
    decl_text, body = _pou("MAIN")
    program, name = CFG.ads.symbols.command_cycle.split(".")
    assert program == "MAIN"
    assert _declarations(decl_text)[name][0] == symbols.COMMAND_CYCLE_PLC_TYPE
    code = re.sub(r"\(\*.*?\*\)", "", body, flags=re.S)
    # Latched when nCycle reaches it (modulo 2**32) or when it is 0; the checks and the
    # clamp work on the latched command, never on fSetVelo directly.
    assert re.search(rf"\({name} = 0\) OR \(\(nCycle - {name}\) < 16#80000000\)", code)
    assert re.search(r"fLatchedVelo := fSetVelo;", code)
    assert re.search(r"fCmd := fLatchedVelo;", code)
    assert not re.search(r"fCmd := fSetVelo;", code)
    assert "ERR_BAD_COMMAND" in code.split(f"({name} - nCycle)")[1].split("END_IF")[0]
