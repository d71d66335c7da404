"""The PLC's own copy of the rig's limits, checked against the rig file when feedvib connects.

The shipped TwinCAT program (``plc/MAIN.TcPOU``) keeps its configuration in ``VAR
PERSISTENT``: the velocity limit, the soft limits, the watchdog, the acceleration limit it
brakes with and the velocity loop's time constants its braking envelope counts (``fTauV``,
and ``fTauAccel`` for a second-order loop). The PLC enforces them on its own, so that an axis
stays safe when the PC misbehaves; that only holds when they are no looser than the rig
file's (a longer lag only brakes earlier). ``plc/README.md`` (step 7) asks the user to copy
them by hand; :func:`setting_problems` says where the copy is unsafe.

The variables sit in the program that holds ``fSetVelo`` (``MAIN.`` by default). A PLC
program without them (not the shipped one) is not checked. Nothing here imports pyads.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Literal

from feedvib.config import RigConfig

Bound = Literal["at_most", "at_least", "equal"]


@dataclass(frozen=True)
class SettingSpec:
    """One configuration variable of the PLC program."""

    variable: str
    """Name inside the program, e.g. ``fTauV``."""
    plc_type: Literal["LREAL", "TIME"]
    """IEC type (TIME is read as whole milliseconds)."""
    rig_key: str
    """What it must equal in the rig file, for messages."""
    rig_value: Callable[[RigConfig], float]
    """The rig file's value, in the PLC's unit."""
    bound: Bound
    """Where the PLC's value is safe: at most the rig's, at least it, or equal."""
    why: str
    """What a value on the unsafe side does, for the message."""


SETTINGS: tuple[SettingSpec, ...] = (
    SettingSpec("fVeloLimit", "LREAL", "limits.velocity_mm_s",
                lambda c: c.limits.velocity_mm_s, "at_most",
                "the PLC lets faster commands through"),
    SettingSpec("fSoftMin", "LREAL", "limits.soft_min_mm",
                lambda c: c.limits.soft_min_mm, "at_least",
                "the PLC lets the axis further out"),
    SettingSpec("fSoftMax", "LREAL", "limits.soft_max_mm",
                lambda c: c.limits.soft_max_mm, "at_most",
                "the PLC lets the axis further out"),
    SettingSpec("tWatchdog", "TIME", "limits.watchdog_s (in ms)",
                lambda c: round(1000.0 * c.limits.watchdog_s), "at_most",
                "the PLC stops the axis later after the PC falls silent"),
    SettingSpec("fAccelLimit", "LREAL", "axis.accel_limit_mm_s2",
                lambda c: c.axis.accel_limit_mm_s2, "at_most",
                "the PLC's envelope counts on harder braking than the drive has"),
    SettingSpec("fTauV", "LREAL", "axis.tau_v_s",
                lambda c: c.axis.tau_v_s, "at_least",
                "the PLC's envelope brakes too late and the axis overshoots the soft limits"),
    SettingSpec("fTauAccel", "LREAL", "axis.tau_accel_s",
                lambda c: c.axis.tau_accel_s, "at_least",
                "the PLC's envelope brakes too late and the axis overshoots the soft limits"),
    SettingSpec("fCycleTime", "LREAL", "timing.plc_cycle_s",
                lambda c: c.timing.plc_cycle_s, "equal",
                "the PLC's envelope and watchdog run on the wrong clock"),
)
"""The checked variables (the rest of ``VAR PERSISTENT`` is not a limit)."""

RELATIVE_TOLERANCE = 1e-6
"""Relative slack of a comparison (an LREAL typed in by hand from the rig file)."""


def setting_symbol(set_velo_symbol: str, variable: str) -> str:
    """Full name of ``variable`` in the program that holds ``set_velo_symbol``
    (``MAIN.fSetVelo`` → ``MAIN.fTauV``)."""
    program, dot, _ = set_velo_symbol.rpartition(".")
    return f"{program}{dot}{variable}"


def setting_problems(plc_values: Mapping[str, float], config: RigConfig) -> list[str]:
    """What is unsafe about the PLC's configuration, one phrase per variable.

    :param plc_values: variable name (e.g. ``fTauV``) → value read from the PLC; variables
        the PLC does not have are simply absent.
    :param config: the rig file.
    :returns: phrases such as ``"fTauAccel is 0, below axis.tau_accel_s is 0.0032: the PLC's
        envelope brakes too late …"``; empty when all is safe.
    """
    problems = []
    for spec in SETTINGS:
        if spec.variable not in plc_values:
            continue
        plc = float(plc_values[spec.variable])
        rig = float(spec.rig_value(config))
        slack = RELATIVE_TOLERANCE * max(abs(rig), abs(plc), 1e-12)
        above, below = plc > rig + slack, plc < rig - slack
        if not math.isfinite(plc):
            side = "where"
        elif above and spec.bound in ("at_most", "equal"):
            side = "above"
        elif below and spec.bound in ("at_least", "equal"):
            side = "below"
        else:
            continue
        problems.append(f"{spec.variable} is {plc:g}, {side} {spec.rig_key} is {rig:g}: "
                        f"{spec.why}")
    return problems


def plc_declarations(config: RigConfig) -> list[str]:
    """The checked variables as Structured Text declarations with the rig file's values, to
    paste into the PLC program's ``VAR PERSISTENT`` (``feedvib rig plc-settings``)."""
    lines = []
    for spec in SETTINGS:
        value = spec.rig_value(config)
        literal = (f"T#{int(value)}MS" if spec.plc_type == "TIME"
                   else repr(float(value)))
        lines.append(f"    {spec.variable:<14} : {spec.plc_type:<5} := {literal};"
                     f"  (* {spec.rig_key} *)")
    return lines
