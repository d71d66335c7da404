"""The rig file: one TOML file describes one axis, real or simulated.

Every section maps onto a frozen dataclass; unknown keys, wrong types and values out of range
raise :class:`~feedvib.errors.ConfigError` naming the offending key. The embedded reference rig
(docs/design.md §3) is :func:`reference_rig`, also shipped as ``feedvib/rigs/reference.toml``.

Example::

    name = "my-axis"

    [axis]
    tau_v_s = 0.008
    accel_limit_mm_s2 = 10000.0

    [[modes]]
    freq_hz = 12.0
    damping = 0.02

    [randomize]
    freq_hz = [8.0, 16.0]
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from feedvib.errors import ConfigError

MAX_ACCEL_LAG_RATIO = 0.5
"""Largest ``tau_accel_s / tau_v_s``: a second-order loop damped at least ``½√2``. Below that
its velocity overshoots the command enough to carry the carriage past a soft limit through
the envelope (measured: 0.02 mm at damping 0.6, 0.18 mm at 0.5; none at 0.7)."""


@dataclass(frozen=True)
class AxisParams:
    """The translator: a velocity-controlled linear direct drive."""

    tau_v_s: float = 0.008
    """Time constant of the velocity loop, s: its proportional gain is 1/τ (mm/s² per mm/s
    of velocity error). With ``tau_accel_s`` = 0 the loop is a first-order lag."""
    tau_accel_s: float = 0.0
    """Lag of the drive's acceleration behind the velocity loop's demand (the current loop),
    s. 0 keeps the loop first order; above 0 it is second order, with natural frequency
    ``1/√(τ·τ_a)`` and damping ``½√(τ/τ_a)``."""
    accel_limit_mm_s2: float = 10_000.0
    """Acceleration limit of the drive, mm/s²."""
    coulomb_mm_s2: float = 20.0
    """Coulomb friction as a deceleration, mm/s², acting against the commanded direction."""
    viscous_1_s: float = 0.2
    """Viscous friction coefficient, 1/s (deceleration = coefficient × velocity)."""
    stroke_min_mm: float = 0.0
    """Hard end of travel at the low end, mm."""
    stroke_max_mm: float = 500.0
    """Hard end of travel at the high end, mm."""

    def validate(self) -> None:
        _positive("axis.tau_v_s", self.tau_v_s)
        _non_negative("axis.tau_accel_s", self.tau_accel_s)
        if self.tau_accel_s > MAX_ACCEL_LAG_RATIO * self.tau_v_s:
            raise ConfigError(
                f"axis.tau_accel_s ({self.tau_accel_s}) is more than half of axis.tau_v_s "
                f"({self.tau_v_s}): a velocity loop damped below 0.71 overshoots its command, "
                f"and the safety envelope does not cover that (retune the drive's loop)")
        _positive("axis.accel_limit_mm_s2", self.accel_limit_mm_s2)
        _non_negative("axis.coulomb_mm_s2", self.coulomb_mm_s2)
        _non_negative("axis.viscous_1_s", self.viscous_1_s)
        if not self.stroke_max_mm > self.stroke_min_mm:
            raise ConfigError(
                f"axis.stroke_max_mm ({self.stroke_max_mm}) must be greater than "
                f"axis.stroke_min_mm ({self.stroke_min_mm})"
            )


@dataclass(frozen=True)
class ModeParams:
    """One vibration mode of the flexible attachment, base-excited by the translator."""

    freq_hz: float = 12.0
    """Undamped natural frequency, Hz."""
    damping: float = 0.02
    """Damping ratio ζ (dimensionless, 0 ≤ ζ < 1)."""
    gain: float = 1.0
    """Participation γ: q̈ + 2ζωq̇ + ω²q = −γẍ."""

    def validate(self, where: str = "modes") -> None:
        _positive(f"{where}.freq_hz", self.freq_hz)
        if not 0.0 <= self.damping < 1.0:
            raise ConfigError(f"{where}.damping must be in [0, 1), got {self.damping}")
        _finite(f"{where}.gain", self.gain)


@dataclass(frozen=True)
class SensorParams:
    """Measurement models of the axis and deflection sensors."""

    encoder_resolution_mm: float = 0.001
    """Position encoder quantisation step, mm."""
    camera_fps: float = 120.0
    """Camera frame rate, frames per second."""
    camera_latency_s: float = 1.0 / 120.0
    """Time from exposure until the frame's deflection is available, s."""
    camera_noise_mm: float = 0.005
    """Standard deviation of the deflection measurement noise, mm."""
    camera_drop_prob: float = 0.01
    """Probability that a frame is dropped (the last value is held)."""

    def validate(self) -> None:
        _positive("sensors.encoder_resolution_mm", self.encoder_resolution_mm)
        _positive("sensors.camera_fps", self.camera_fps)
        _non_negative("sensors.camera_latency_s", self.camera_latency_s)
        _non_negative("sensors.camera_noise_mm", self.camera_noise_mm)
        if not 0.0 <= self.camera_drop_prob < 1.0:
            raise ConfigError(
                f"sensors.camera_drop_prob must be in [0, 1), got {self.camera_drop_prob}"
            )


@dataclass(frozen=True)
class TimingParams:
    """Clocks of the PLC and of the agent."""

    plc_cycle_s: float = 0.001
    """PLC task cycle and physics step, s."""
    control_step_s: float = 0.020
    """Agent (control) step, s; a whole number of PLC cycles."""
    command_lead_s: float | None = None
    """On a PLC with the optional command cycle (``ads.symbols.command_cycle``): how long
    after the PLC cycle of the state it read the PC's command takes effect, s (a whole number
    of PLC cycles, shorter than the control step; None: half the control step). The PC keeps
    these cycles a whole control step apart, so the drive sees every command change exactly
    one control step after the last, however the PC's write jitters, as long as it arrives
    within the lead. On the virtual PLC beside two busy processes a 5 ms lead left 727 of
    about 1,800 commands late (applied on arrival), 10 ms none."""

    def validate(self) -> None:
        _positive("timing.plc_cycle_s", self.plc_cycle_s)
        _positive("timing.control_step_s", self.control_step_s)
        if self.command_lead_s is None:
            return
        lead = self.command_lead_s / self.plc_cycle_s
        if not 0.0 <= self.command_lead_s < self.control_step_s or abs(lead - round(lead)) > 1e-6:
            raise ConfigError(
                f"timing.command_lead_s ({self.command_lead_s}) must be a whole number of PLC "
                f"cycles ({self.plc_cycle_s}), at least 0 and shorter than the control step "
                f"({self.control_step_s})")
        ratio = self.control_step_s / self.plc_cycle_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"timing.control_step_s ({self.control_step_s}) must be a whole number of "
                f"PLC cycles ({self.plc_cycle_s})"
            )

    @property
    def cycles_per_step(self) -> int:
        """PLC cycles in one control step."""
        return round(self.control_step_s / self.plc_cycle_s)

    @property
    def command_lead_cycles(self) -> int:
        """``command_lead_s`` in PLC cycles (half a control step when None)."""
        if self.command_lead_s is None:
            return self.cycles_per_step // 2
        return round(self.command_lead_s / self.plc_cycle_s)


@dataclass(frozen=True)
class LimitParams:
    """The safety envelope: feedvib clamps every command to these, and so does the PLC."""

    velocity_mm_s: float = 400.0
    """Largest commanded speed, mm/s; also the action scale of the agent."""
    soft_min_mm: float = 5.0
    """Soft position limit at the low end, mm."""
    soft_max_mm: float = 495.0
    """Soft position limit at the high end, mm."""
    watchdog_s: float = 0.1
    """Time without heartbeat after which the PLC ramps the axis to a stop, s."""

    def validate(self) -> None:
        _positive("limits.velocity_mm_s", self.velocity_mm_s)
        _positive("limits.watchdog_s", self.watchdog_s)
        if not self.soft_max_mm > self.soft_min_mm:
            raise ConfigError(
                f"limits.soft_max_mm ({self.soft_max_mm}) must be greater than "
                f"limits.soft_min_mm ({self.soft_min_mm})"
            )


@dataclass(frozen=True)
class TaskParams:
    """The decision problem (docs/design.md §4): goal tolerances, horizon, move sampling."""

    horizon_steps: int = 150
    """Control steps per episode (150 × 20 ms = 3 s)."""
    position_tol_frac: float = 0.01
    """Position tolerance as a fraction of the move distance."""
    position_tol_min_mm: float = 0.1
    """Smallest position tolerance, mm."""
    vibration_tol_mm: float = 0.05
    """Largest |deflection| over the last deflection samples that counts as settled, mm."""
    deflection_history: int = 5
    """Deflection samples in the observation (and in the settled test)."""
    min_move_mm: float = 20.0
    """Shortest random move, mm."""
    max_move_mm: float = 400.0
    """Longest random move, mm (also bounded by the soft limits)."""

    def validate(self) -> None:
        if self.horizon_steps < 1:
            raise ConfigError(f"task.horizon_steps must be ≥ 1, got {self.horizon_steps}")
        _positive("task.position_tol_frac", self.position_tol_frac)
        _positive("task.position_tol_min_mm", self.position_tol_min_mm)
        _positive("task.vibration_tol_mm", self.vibration_tol_mm)
        if self.deflection_history < 1:
            raise ConfigError(
                f"task.deflection_history must be ≥ 1, got {self.deflection_history}"
            )
        _positive("task.min_move_mm", self.min_move_mm)
        if not self.max_move_mm >= self.min_move_mm:
            raise ConfigError(
                f"task.max_move_mm ({self.max_move_mm}) must be ≥ task.min_move_mm "
                f"({self.min_move_mm})"
            )


Range = tuple[float, float]


@dataclass(frozen=True)
class RandomizeParams:
    """Ranges of plant parameters drawn per episode (domain randomisation).

    A range given applies to every mode (for ``freq_hz``, ``damping``, ``gain``) or to the
    axis; a range left out keeps the rig's nominal value.
    """

    freq_hz: Range | None = None
    """Natural frequency of the first mode, Hz, drawn uniformly."""
    damping: Range | None = None
    """Damping ratio of every mode, drawn log-uniformly."""
    gain: Range | None = None
    """Participation of every mode, drawn uniformly."""
    tau_v_s: Range | None = None
    """Velocity-loop time constant, s, drawn uniformly."""
    tau_accel_s: Range | None = None
    """Acceleration lag of a second-order velocity loop, s, drawn uniformly (only for a rig
    whose ``axis.tau_accel_s`` is above 0: a batch is all first or all second order)."""
    accel_limit_mm_s2: Range | None = None
    """Acceleration limit of the drive, mm/s², drawn uniformly."""
    coulomb_mm_s2: Range | None = None
    """Coulomb friction deceleration, mm/s², drawn uniformly."""
    viscous_1_s: Range | None = None
    """Viscous friction coefficient, 1/s, drawn uniformly."""
    mode_freq_hz: tuple[Range, ...] | None = None
    """Per-mode natural frequency ranges, Hz, one per ``[[modes]]`` entry, drawn uniformly;
    overrides ``freq_hz`` (a fitted surrogate sets these from its confidence intervals)."""
    mode_damping: tuple[Range, ...] | None = None
    """Per-mode damping ranges, one per ``[[modes]]`` entry, drawn log-uniformly; overrides
    ``damping``."""
    mode_gain: tuple[Range, ...] | None = None
    """Per-mode participation ranges, one per ``[[modes]]`` entry, drawn uniformly; overrides
    ``gain``."""
    second_mode_prob: float = 0.0
    """Probability that a rig has a second mode."""
    second_mode_freq_ratio: Range = (2.0, 4.0)
    """Second mode frequency as a multiple of the first's."""
    second_mode_gain: Range = (0.1, 0.4)
    """Participation of the second mode when drawn."""

    def validate(self) -> None:
        for name in ("freq_hz", "damping", "gain", "tau_v_s", "tau_accel_s", "accel_limit_mm_s2",
                     "coulomb_mm_s2", "viscous_1_s", "second_mode_freq_ratio",
                     "second_mode_gain"):
            _check_range(f"randomize.{name}", getattr(self, name))
        for name in ("mode_freq_hz", "mode_damping", "mode_gain"):
            for i, value in enumerate(getattr(self, name) or ()):
                _check_range(f"randomize.{name}[{i}]", value)
        for name in ("freq_hz", "tau_v_s", "tau_accel_s", "accel_limit_mm_s2",
                     "second_mode_freq_ratio"):
            value = getattr(self, name)
            if value is not None and value[0] <= 0:
                raise ConfigError(f"randomize.{name} must be positive, got {list(value)}")
        for name in ("coulomb_mm_s2", "viscous_1_s"):
            value = getattr(self, name)
            if value is not None and value[0] < 0:
                raise ConfigError(f"randomize.{name} must be ≥ 0, got {list(value)}")
        for i, value in enumerate(self.mode_freq_hz or ()):
            if value[0] <= 0:
                raise ConfigError(f"randomize.mode_freq_hz[{i}] must be positive, got {list(value)}")
        dampings = [("damping", self.damping)] + [
            (f"mode_damping[{i}]", v) for i, v in enumerate(self.mode_damping or ())]
        for name, value in dampings:
            if value is not None and not (0 < value[0] and value[1] < 1):
                raise ConfigError(f"randomize.{name} must lie in (0, 1), got {list(value)}")
        if not 0.0 <= self.second_mode_prob <= 1.0:
            raise ConfigError(
                f"randomize.second_mode_prob must be in [0, 1], got {self.second_mode_prob}"
            )


_NET_ID = re.compile(r"^(\d{1,3}\.){5}\d{1,3}$")


@dataclass(frozen=True)
class SymbolNames:
    """ADS symbol names of the PLC contract (docs/design.md §5)."""

    act_pos: str = "MAIN.fActPos"
    act_velo: str = "MAIN.fActVelo"
    set_velo: str = "MAIN.fSetVelo"
    enable: str = "MAIN.bEnable"
    heartbeat: str = "MAIN.nHeartbeat"
    cycle: str = "MAIN.nCycle"
    deflection: str = "MAIN.fDeflection"
    error: str = "MAIN.bError"
    error_id: str = "MAIN.nErrorId"
    samples: str = "MAIN.aSamples"
    """Optional ring buffer of the PLC's last cycles' samples (see feedvib.plc.symbols)."""
    command_cycle: str = "MAIN.nCommandCycle"
    """Optional PC→PLC cycle from which the written command applies (see feedvib.plc.symbols)."""

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+", value):
                raise ConfigError(
                    f"ads.symbols.{f.name}: {value!r} is not a PLC symbol name like MAIN.fActPos"
                )


@dataclass(frozen=True)
class AdsParams:
    """How to reach the PLC over ADS."""

    net_id: str = "127.0.0.1.1.1"
    """AMS Net ID of the PLC (six numbers)."""
    ip: str = "127.0.0.1"
    """IP address of the PLC (the ADS router), or host:port for a non-default TCP port."""
    port: int = 851
    """ADS port of the PLC runtime (851 = first TwinCAT 3 PLC)."""
    deflection_source: str = "camera"
    """``camera`` or the ADS symbol that carries the deflection, e.g. ``MAIN.fDeflection``."""
    symbols: SymbolNames = field(default_factory=SymbolNames)
    """Symbol names of the contract."""
    local_net_id: str | None = None
    """AMS Net ID this PC uses on Linux (the route on the PLC points to it); None keeps the
    ADS library's default."""
    connect_timeout_s: float = 2.0
    """How long to keep retrying (with back-off) to reach the PLC before giving up, s."""

    def validate(self) -> None:
        validate_net_id(self.net_id, "ads.net_id")
        if self.local_net_id is not None:
            validate_net_id(self.local_net_id, "ads.local_net_id")
        _positive("ads.connect_timeout_s", self.connect_timeout_s)
        if not 1 <= self.port <= 65535:
            raise ConfigError(f"ads.port must be in 1..65535, got {self.port}")
        self.symbols.validate()
        if self.deflection_source != "camera" and not re.fullmatch(
            r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+", self.deflection_source
        ):
            raise ConfigError(
                f"ads.deflection_source must be 'camera' or an ADS symbol, got "
                f"{self.deflection_source!r}"
            )


def validate_net_id(net_id: str, where: str = "AMS Net ID") -> str:
    """Check an AMS Net ID such as ``5.12.34.56.1.1``; return it unchanged."""
    if not _NET_ID.match(net_id) or any(int(p) > 255 for p in net_id.split(".")):
        raise ConfigError(
            f"{where}: {net_id!r} is not an AMS Net ID (six numbers 0-255, e.g. 5.12.34.56.1.1)"
        )
    return net_id


@dataclass(frozen=True)
class RigConfig:
    """Everything that describes one axis: plant, sensors, clocks, limits, task, ADS."""

    name: str = "reference"
    """Human-readable name of the rig."""
    axis: AxisParams = field(default_factory=AxisParams)
    modes: tuple[ModeParams, ...] = (ModeParams(),)
    sensors: SensorParams = field(default_factory=SensorParams)
    timing: TimingParams = field(default_factory=TimingParams)
    limits: LimitParams = field(default_factory=LimitParams)
    task: TaskParams = field(default_factory=TaskParams)
    randomize: RandomizeParams = field(default_factory=RandomizeParams)
    ads: AdsParams = field(default_factory=AdsParams)

    def validate(self) -> RigConfig:
        """Check every section; return self so that calls chain."""
        self.axis.validate()
        if not self.modes:
            raise ConfigError("a rig needs at least one [[modes]] entry")
        for i, mode in enumerate(self.modes):
            mode.validate(f"modes[{i}]")
        self.sensors.validate()
        self.timing.validate()
        self.limits.validate()
        self.task.validate()
        self.randomize.validate()
        for name in ("mode_freq_hz", "mode_damping", "mode_gain"):
            ranges = getattr(self.randomize, name)
            if ranges is not None and len(ranges) != len(self.modes):
                raise ConfigError(
                    f"randomize.{name} has {len(ranges)} ranges but the rig has "
                    f"{len(self.modes)} [[modes]]; give one range per mode")
        if self.randomize.tau_accel_s is not None and self.axis.tau_accel_s == 0:
            raise ConfigError("randomize.tau_accel_s needs a second-order velocity loop: set "
                              "axis.tau_accel_s above 0 (a batch is all first or all second "
                              "order)")
        self.ads.validate()
        if not (self.axis.stroke_min_mm <= self.limits.soft_min_mm
                and self.limits.soft_max_mm <= self.axis.stroke_max_mm):
            raise ConfigError("limits.soft_min_mm/soft_max_mm must lie inside the axis stroke")
        return self

    @property
    def max_modes(self) -> int:
        """Largest number of modes a rig drawn from this config can have."""
        return max(len(self.modes), 2 if self.randomize.second_mode_prob > 0 else 1)

    def replace(self, **changes: Any) -> RigConfig:
        """A copy with some top-level sections replaced, validated."""
        return dataclasses.replace(self, **changes).validate()

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML/JSON friendly) of the whole config."""
        return _to_plain(self)


def reference_rig() -> RigConfig:
    """The embedded reference rig of docs/design.md §3."""
    return RigConfig().validate()


def load_rig(path: str | Path | None) -> RigConfig:
    """Load and validate a rig TOML file; ``None`` gives the reference rig.

    :param path: the rig file.
    :raises ConfigError: the file is missing, not TOML, or holds bad values.
    """
    if path is None:
        return reference_rig()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"rig file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"rig file {path} cannot be read: {exc}") from None
    return rig_from_toml(text, source=str(path))


def rig_from_toml(text: str, source: str = "<string>") -> RigConfig:
    """Parse and validate rig TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"rig file {source} is not valid TOML: {exc}") from None
    return rig_from_dict(data, source=source)


def rig_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigConfig:
    """Build and validate a :class:`RigConfig` from a plain dict."""
    try:
        config = _build(RigConfig, data, "")
        return config.validate()
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def to_toml(config: RigConfig) -> str:
    """Serialise a rig config as TOML text that :func:`rig_from_toml` reads back."""
    plain = config.to_dict()
    lines: list[str] = [f"name = {_toml_value(plain.pop('name'))}", ""]
    modes = plain.pop("modes")
    for section, values in plain.items():
        nested = {k: v for k, v in values.items() if isinstance(v, dict)}
        flat = {k: v for k, v in values.items() if not isinstance(v, dict) and v is not None}
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in flat.items()]
        lines.append("")
        for sub, subvalues in nested.items():
            lines.append(f"[{section}.{sub}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in subvalues.items()]
            lines.append("")
    for mode in modes:
        lines.append("[[modes]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in mode.items()]
        lines.append("")
    return "\n".join(lines)


# --- helpers -------------------------------------------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'top level'} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown key {where + '.' if where else ''}{unknown[0]} "
            f"(known: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where + '.' if where else ''}{name}")
    return cls(**kwargs)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(inner[0], value, where)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must have {len(args)} elements, got {len(value)}")
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=False)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    return value


def _check_range(name: str, value: Range | None) -> None:
    if value is None:
        return
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi) and hi >= lo):
        raise ConfigError(f"{name} must be [low, high] with low ≤ high")


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value}")


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be positive, got {value}")


def _non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} must be ≥ 0, got {value}")
