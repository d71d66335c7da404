"""The PLC's own limits against the rig file (feedvib.plc.settings), without a PLC."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from feedvib.config import reference_rig
from feedvib.plc.settings import SETTINGS, setting_problems, setting_symbol

CFG = reference_rig()
SECOND_ORDER = CFG.replace(axis=dataclasses.replace(CFG.axis, tau_accel_s=0.003))
"""A rig on which every setting has an unsafe side (the reference rig's fTauAccel is 0)."""


def _rig_values(cfg=CFG) -> dict[str, float]:
    return {spec.variable: spec.rig_value(cfg) for spec in SETTINGS}


def test_the_rig_files_own_values_are_safe() -> None:
    assert setting_problems(_rig_values(), CFG) == []
    assert setting_problems({}, CFG) == []  # a program without them is not checked


@pytest.mark.parametrize("spec", SETTINGS, ids=lambda s: s.variable)
@given(factor=st.floats(1.01, 10.0))
def test_only_the_unsafe_side_of_each_limit_is_a_problem(spec, factor: float) -> None:
    values = _rig_values(SECOND_ORDER)
    rig = values[spec.variable]
    for value, unsafe in ((rig * factor, spec.bound in ("at_most", "equal")),
                          (rig / factor, spec.bound in ("at_least", "equal"))):
        problems = setting_problems({**values, spec.variable: value}, SECOND_ORDER)
        assert bool(problems) == unsafe
        if unsafe:
            assert len(problems) == 1 and problems[0].startswith(f"{spec.variable} is ")
            assert spec.rig_key in problems[0]


def test_a_value_typed_from_the_rig_file_is_within_the_tolerance() -> None:
    values = _rig_values()
    values["fTauV"] *= 1 - 1e-9
    values["fVeloLimit"] *= 1 + 1e-9
    assert setting_problems(values, CFG) == []


def test_a_nan_on_the_plc_is_a_problem() -> None:
    problems = setting_problems({"fAccelLimit": math.nan}, CFG)
    assert problems and problems[0].startswith("fAccelLimit is nan")


def test_a_first_order_plc_envelope_is_refused_on_a_second_order_axis() -> None:
    # The shipped program's default fTauAccel is 0; fTauV is τ alone, and an old program's
    # τ + τ_a there only brakes earlier.
    (problem,) = setting_problems({"fTauV": CFG.axis.tau_v_s, "fTauAccel": 0.0}, SECOND_ORDER)
    assert problem.startswith("fTauAccel is 0, below axis.tau_accel_s is 0.003: ")
    assert setting_problems({"fTauV": 0.011, "fTauAccel": 0.003}, SECOND_ORDER) == []


def test_the_watchdog_is_compared_in_milliseconds() -> None:
    assert setting_problems({"tWatchdog": round(CFG.limits.watchdog_s * 1000)}, CFG) == []
    assert setting_problems({"tWatchdog": round(CFG.limits.watchdog_s * 1000) + 1}, CFG)


def test_settings_live_next_to_the_velocity_command() -> None:
    assert setting_symbol("MAIN.fSetVelo", "fTauV") == "MAIN.fTauV"
    assert setting_symbol("GVL_Axis.Cmd.fSetVelo", "fTauV") == "GVL_Axis.Cmd.fTauV"
    assert setting_symbol("fSetVelo", "fTauV") == "fTauV"


def test_every_checked_variable_is_declared_by_the_shipped_program() -> None:
    from tests.test_ads_plc_program import _declarations, _pou

    declared = _declarations(_pou("MAIN")[0])
    for spec in SETTINGS:
        assert spec.variable in declared
        assert declared[spec.variable][0] == spec.plc_type
