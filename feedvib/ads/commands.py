"""The smallest useful hardware operations, each one library call for the ``feedvib rig`` CLI.

Everything here goes through the same envelope as a recording or an evaluation:
:class:`~feedvib.ads.axis.PyadsAxis` → :class:`~feedvib.ads.safety.SafeAxis` →
:class:`~feedvib.ads.loop.ControlLoop`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

from feedvib.ads.axis import PyadsAxis
from feedvib.ads.axis_io import AxisState
from feedvib.ads.loop import ControlLoop
from feedvib.ads.safety import SafeAxis
from feedvib.config import RigConfig, validate_net_id
from feedvib.errors import ConfigError
from feedvib.plc.symbols import describe_error

MAX_JOG_S = 60.0
"""Longest jog, s: a jog is for checking an axis, not for running it."""
RT_PRIORITY = 20
"""SCHED_FIFO priority the control loop asks for (granted to root or CAP_SYS_NICE)."""


def resolve_plc(config: RigConfig, net_id: str | None, ip: str | None,
                rig_given: bool, moves: bool) -> RigConfig:
    """The rig config with the PLC address from the options applied.

    :param net_id: ``--ads NETID``; when given without ``--ip``, the IP is the rig file's (with
        a rig file) or the Net ID's first four numbers (the TwinCAT convention).
    :param ip: ``--ip``.
    :param rig_given: a rig file was named (it names the PLC too).
    :param moves: the operation moves the axis: then the PLC must be named explicitly.
    :raises ConfigError: a moving command without ``--ads`` or ``--rig``, or a bad Net ID.
    """
    if moves and net_id is None and not rig_given:
        raise ConfigError("this command moves an axis: name its PLC with --ads NETID "
                          "(e.g. --ads 5.12.34.56.1.1) or with --rig FILE")
    ads = config.ads
    if net_id is not None:
        validate_net_id(net_id, "--ads")
        default_ip = ads.ip if rig_given else ".".join(net_id.split(".")[:4])
        ads = dataclasses.replace(ads, net_id=net_id, ip=ip or default_ip)
    elif ip is not None:
        ads = dataclasses.replace(ads, ip=ip)
    return config.replace(ads=ads)


def state_dict(state: AxisState) -> dict[str, Any]:
    """An :class:`AxisState` as a plain dict, with the fault spelled out."""
    out = dataclasses.asdict(state)
    out["error_text"] = describe_error(state.error_id) if state.error else ""
    return out


def status(config: RigConfig) -> dict[str, Any]:
    """Connect, read the state once, disconnect; the drive is not touched.

    :returns: ``{"plc": address, "state": {...}}``.
    """
    axis = PyadsAxis(config).open()
    try:
        state = axis.read_state()
    finally:
        axis.close()  # read-only: no stop() either, another client may be moving the axis
    return {"plc": axis.address, "state": state_dict(state)}


def _wait_standstill(axis: SafeAxis, timeout_s: float, speed_mm_s: float = 0.5) -> AxisState:
    """Poll until the axis has come to rest (or ``timeout_s`` passed); the last state."""
    deadline = time.monotonic() + timeout_s
    state = axis.read_state()
    while abs(state.velocity_mm_s) > speed_mm_s and time.monotonic() < deadline:
        time.sleep(0.005)
        state = axis.read_state()
    return state


def jog(config: RigConfig, velocity_mm_s: float, duration_s: float) -> dict[str, Any]:
    """Enable, move at a constant velocity for a while, stop and disable.

    The velocity passes the envelope every step (it slows and stops before a soft limit);
    Ctrl-C, SIGTERM, a PLC fault or a lost link end the jog with the axis commanded to zero.

    :param velocity_mm_s: requested velocity (within ±``limits.velocity_mm_s``).
    :param duration_s: how long, s (at most :data:`MAX_JOG_S`).
    :returns: the final state, the loop's timing and what the envelope changed.
    """
    limit = config.limits.velocity_mm_s
    if not math.isfinite(velocity_mm_s) or abs(velocity_mm_s) > limit:
        raise ConfigError(f"--velocity must be a number within ±{limit:g} mm/s "
                          f"(limits.velocity_mm_s), got {velocity_mm_s}")
    if not (math.isfinite(duration_s) and 0 < duration_s <= MAX_JOG_S):
        raise ConfigError(f"--duration must be in (0, {MAX_JOG_S:g}] s, got {duration_s}")
    axis = PyadsAxis(config, rt_priority=RT_PRIORITY).open()
    with SafeAxis(axis, config) as safe:
        start = safe.read_state()
        safe.enable()
        loop = ControlLoop(safe, lambda state, step: velocity_mm_s,
                           config.timing.control_step_s, rt_priority=RT_PRIORITY)
        stats = loop.run(duration_s=duration_s)
        loop.clock.sleep_until(loop.next_deadline_s)  # the last step's command runs its step
        safe.stop()
        end = _wait_standstill(safe, timeout_s=1.0)
    return {"plc": axis.address, "velocity_mm_s": velocity_mm_s,
            "moved_mm": end.position_mm - start.position_mm,
            "clamped_steps": safe.n_clamped, "state": state_dict(end), "loop": stats.to_dict()}
