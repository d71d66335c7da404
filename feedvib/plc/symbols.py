"""The ADS symbol contract of docs/design.md §5: names, PLC types, directions and error ids.

The names themselves are configurable (``[ads.symbols]`` in the rig file,
:class:`~feedvib.config.SymbolNames`); this module fixes what every name must *be* on the PLC,
so that the pyads client, the virtual PLC and the TwinCAT program in ``plc/`` agree. Nothing
here imports pyads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from feedvib.config import SymbolNames

PlcType = Literal["LREAL", "BOOL", "UDINT"]
Direction = Literal["plc_to_pc", "pc_to_plc"]


@dataclass(frozen=True)
class SymbolSpec:
    """One entry of the contract."""

    field: str
    """Attribute of :class:`~feedvib.config.SymbolNames` that holds the name."""
    plc_type: PlcType
    """IEC 61131-3 type the PLC declares."""
    direction: Direction
    """Who writes it."""
    meaning: str
    """One line for tables and error messages."""


CONTRACT: tuple[SymbolSpec, ...] = (
    SymbolSpec("act_pos", "LREAL", "plc_to_pc", "actual position, mm"),
    SymbolSpec("act_velo", "LREAL", "plc_to_pc", "actual velocity, mm/s"),
    SymbolSpec("cycle", "UDINT", "plc_to_pc", "PLC cycle counter (1 ms)"),
    SymbolSpec("deflection", "LREAL", "plc_to_pc", "deflection from a sensor, mm (optional)"),
    SymbolSpec("error", "BOOL", "plc_to_pc", "drive fault"),
    SymbolSpec("error_id", "UDINT", "plc_to_pc", "drive fault id"),
    SymbolSpec("set_velo", "LREAL", "pc_to_plc", "velocity command, mm/s"),
    SymbolSpec("enable", "BOOL", "pc_to_plc", "drive enable"),
    SymbolSpec("heartbeat", "UDINT", "pc_to_plc", "incremented every control step"),
)

SPECS: dict[str, SymbolSpec] = {spec.field: spec for spec in CONTRACT}

# --- the optional sample buffer ----------------------------------------------------------------
#
# ``MAIN.aSamples : ARRAY [0..SAMPLE_SLOTS * 5 - 1] OF LREAL`` (``ads.symbols.samples``,
# PLC→PC, optional): the PLC's last SAMPLE_SLOTS cycles, slot ``nCycle MOD SAMPLE_SLOTS``
# holding ``(nCycle, fActPos, fActVelo, fDeflection, fActiveVelo)`` of that cycle, the last
# being the velocity the PLC commanded the drive over the cycle that ended there (after its
# checks and clamp, 0 while halted). Read in the same sum-read as the rest, it gives the PC
# every PLC cycle: ``feedvib record`` logs them all (1 kHz; modes up to 500 Hz, as far as the
# deflection sensor reaches), with the command as the drive got it, to the cycle, however late
# the PC's write arrived; also those of steps a stalled or preempted PC missed:
# SAMPLE_SLOTS cycles are 128 ms at 1 ms, more than the PLC's 100 ms watchdog, so a PC still in
# control never loses one. A PLC without the symbol works as before (the step's own sample
# only, one per control step).

SAMPLE_SLOTS = 128
"""Cycles the sample buffer holds."""
SAMPLE_COLUMNS = ("cycle", "position_mm", "velocity_mm_s", "deflection_mm", "command_mm_s")
"""What each slot holds, in this order (all LREAL; the cycle is exact below 2**53)."""
SAMPLES_PLC_TYPE = f"ARRAY [0..{SAMPLE_SLOTS * len(SAMPLE_COLUMNS) - 1}] OF LREAL"
"""IEC type the PLC declares for the buffer."""

# --- the optional command cycle ----------------------------------------------------------------
#
# ``MAIN.nCommandCycle : UDINT`` (``ads.symbols.command_cycle``, PC→PLC, optional), written in
# the same sum-write as fSetVelo: the PLC keeps driving the previous command until the first
# cycle whose nCycle reaches it (modulo 2**32), then latches fSetVelo; 0 latches at once (stop,
# enable, a PC that does not schedule). A PC that reads nCycle = r schedules its command for
# r + the lead (``timing.command_lead_s``) and keeps those cycles a whole control step apart,
# so the drive sees each command change exactly one control step after the last, whatever
# the write's own jitter, where a command applied on arrival lands 1–2 cycles early or late
# on a loaded PC (and an input shaper's or a planned move's timing is what cancels the
# vibration). A cycle further ahead than the watchdog is a bad command (ERROR_BAD_COMMAND):
# the axis would otherwise keep an old command while the heartbeat says the PC is in control.
# A PLC without the symbol applies every command on arrival.

COMMAND_CYCLE_PLC_TYPE = "UDINT"
"""IEC type the PLC declares for the command cycle."""


def cycle_reached(cycle: int, scheduled: int) -> bool:
    """Whether counter value ``cycle`` is at or past ``scheduled`` (both modulo 2**32)."""
    return ((cycle - scheduled) & 0xFFFFFFFF) < 0x80000000


# nErrorId values. Small numbers are feedvib's own; a drive/NC fault passes the NC error id
# through (TwinCAT NC ids start at 0x4000), so the two never collide.
ERROR_NONE = 0
ERROR_WATCHDOG = 1
"""The heartbeat stalled past ``limits.watchdog_s``; the axis was ramped to a stop."""
ERROR_SOFT_LIMIT = 2
"""The axis was outside a soft position limit and moving (or commanded) further out."""
ERROR_BAD_COMMAND = 3
"""The velocity command was not a finite number (the PLC used 0), or its command cycle lay
further ahead than the watchdog."""
ERROR_END_STOP = 4
"""The carriage hit the hard end of travel (virtual rig only)."""

ERROR_TEXT: dict[int, str] = {
    ERROR_NONE: "no error",
    ERROR_WATCHDOG: "watchdog: heartbeat stalled, axis ramped to a stop",
    ERROR_SOFT_LIMIT: "soft position limit violated",
    ERROR_BAD_COMMAND: "velocity command not finite, or scheduled past the watchdog",
    ERROR_END_STOP: "hard end stop hit",
}


def describe_error(error_id: int) -> str:
    """Human text of an nErrorId."""
    if error_id in ERROR_TEXT:
        return ERROR_TEXT[error_id]
    if error_id >= 0x4000:
        return f"drive/NC error 0x{error_id:04X} (see the TwinCAT NC error list)"
    return f"unknown error id {error_id}"


def read_fields(with_deflection: bool) -> tuple[str, ...]:
    """Fields read by the one sum-read per control step (PLC→PC), in a fixed order.

    :param with_deflection: include the deflection symbol (only when the rig reads it over ADS).
    """
    return tuple(spec.field for spec in CONTRACT if spec.direction == "plc_to_pc"
                 and (with_deflection or spec.field != "deflection"))


def names_of(symbols: SymbolNames, fields: tuple[str, ...]) -> list[str]:
    """The configured symbol names of some contract fields."""
    return [getattr(symbols, f) for f in fields]


def uses_ads_deflection(deflection_source: str, symbols: SymbolNames) -> str | None:
    """The symbol that carries the deflection, or None when the camera does.

    ``ads.deflection_source`` is ``camera`` or a symbol name, usually ``symbols.deflection``;
    another name wins (a rig may wire a laser sensor to another variable).
    """
    return None if deflection_source == "camera" else deflection_source
