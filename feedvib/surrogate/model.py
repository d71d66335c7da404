"""The surrogate file: a fitted plant with its uncertainty, as JSON, and as a rig config.

A surrogate holds, for every parameter of the docs/design.md §3 plant structure, the estimate and
its 95 % confidence interval, plus the deflection sensor's latency, noise and frame rate, the
fit quality and where the data came from. :meth:`Surrogate.to_rig_config` turns it into a
:class:`~feedvib.config.RigConfig` whose nominal plant is the fitted one and whose
``[randomize]`` ranges are the confidence intervals, so that training randomises exactly
within what the data could not pin down::

    from feedvib.surrogate.model import load_surrogate
    config = load_surrogate("surrogate.json").to_rig_config()

File layout (``format = "feedvib-surrogate"``, ``format_version = 1``)::

    {"format": ..., "format_version": 1, "feedvib_version": "0.1.0", "model": "greybox",
     "axis":  {"tau_v_s": {"value": .., "ci95": [lo, hi], "std": ..}, ...},
     "modes": [{"freq_hz": {...}, "damping": {...}, "gain": {...}}, ...],
     "sensor": {"latency_s": {...}, "noise_mm": .., "drop_prob": .., "frame_rate_hz": ..},
     "fit": {...}, "sources": [{"path": .., "sha256": .., "duration_s": ..}], "neural": null}
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from feedvib import __version__
from feedvib.config import ModeParams, RandomizeParams, RigConfig, reference_rig
from feedvib.errors import ConfigError, InputError, OutputError
from feedvib.jsonsafe import to_jsonable

FORMAT = "feedvib-surrogate"
FORMAT_VERSION = 1

#: DriveEstimate parameters, named as in :class:`feedvib.config.AxisParams`.
AXIS_PARAMETERS = ("tau_v_s", "accel_limit_mm_s2", "coulomb_mm_s2", "viscous_1_s")
#: Axis parameters only a second-order velocity loop has (absent: a first-order loop).
SECOND_ORDER_PARAMETERS = ("tau_accel_s",)
#: Parameters of one vibration mode, named as in :class:`feedvib.config.ModeParams`.
MODE_PARAMETERS = ("freq_hz", "damping", "gain")


@dataclass(frozen=True)
class Estimate:
    """One identified parameter: its value, 95 % confidence interval and standard error."""

    value: float
    ci95: tuple[float, float]
    """Lower and upper end of the 95 % confidence interval (may be ±inf if unidentified)."""
    std: float
    """Standard error of the estimate (inf if the data do not determine it)."""

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies inside the confidence interval."""
        return self.ci95[0] <= value <= self.ci95[1]

    @property
    def identified(self) -> bool:
        """Whether the interval is finite."""
        return math.isfinite(self.ci95[0]) and math.isfinite(self.ci95[1])

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "ci95": [_num(self.ci95[0]), _num(self.ci95[1])],
                "std": _num(self.std)}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> Estimate:
        if isinstance(data, (int, float)) and not isinstance(data, bool):
            return cls(float(data), (float(data), float(data)), 0.0)
        if not isinstance(data, dict) or "value" not in data:
            raise ConfigError(f"{where} must be {{'value': .., 'ci95': [lo, hi], 'std': ..}}")
        value = _float(data["value"], f"{where}.value")
        ci = data.get("ci95", [value, value])
        if not (isinstance(ci, list) and len(ci) == 2):
            raise ConfigError(f"{where}.ci95 must be [low, high]")
        lo = -math.inf if ci[0] is None else _float(ci[0], f"{where}.ci95[0]")
        hi = math.inf if ci[1] is None else _float(ci[1], f"{where}.ci95[1]")
        if not lo <= value <= hi:
            raise ConfigError(f"{where}: value {value} lies outside its ci95 [{lo}, {hi}]")
        std = data.get("std")
        return cls(value, (lo, hi), math.inf if std is None else _float(std, f"{where}.std"))


@dataclass(frozen=True)
class SensorEstimate:
    """What the fit learned about the deflection measurement."""

    latency_s: Estimate
    """Time from exposure until the sample is logged, s."""
    noise_mm: float
    """Standard deviation of the measurement noise (fit residual), mm."""
    drop_prob: float
    """Fraction of frames missing from the recording."""
    frame_rate_hz: float
    """Frame rate of the deflection samples, Hz."""


@dataclass(frozen=True)
class Surrogate:
    """A fitted plant: translator, modes and deflection sensor with their uncertainty."""

    axis: dict[str, Estimate]
    """Estimates keyed by :data:`AXIS_PARAMETERS`, and :data:`SECOND_ORDER_PARAMETERS` for
    a second-order velocity loop."""
    modes: tuple[dict[str, Estimate], ...]
    """One dict per mode keyed by :data:`MODE_PARAMETERS`, lowest frequency first."""
    sensor: SensorEstimate
    model: str = "greybox"
    """``greybox`` (the plant above is the model) or ``neural`` (a network was also fitted;
    the plant above is still the grey-box one used as a simulator)."""
    fit: dict[str, Any] = field(default_factory=dict)
    """Fit quality: NRMSE per channel on held-out data, residual std, mode-number selection."""
    sources: tuple[dict[str, Any], ...] = ()
    """The recordings the model was fitted on (path, sha256, duration)."""
    neural: str | None = None
    """Path (relative to the surrogate file) of the neural model's weights, if any."""
    feedvib_version: str = __version__

    @property
    def band(self) -> dict[str, Any] | None:
        """The mode frequencies the recordings could show (``fit.band``: ``low_hz``,
        ``high_hz``, ``blind_above_hz``, ``limited_by``, ``warning``), or None when unknown
        (a surrogate made from a rig file). A mode above the band may exist unseen."""
        band = self.fit.get("band")
        return band if isinstance(band, dict) else None

    def to_rig_config(self, base: RigConfig | None = None, *, widen: float = 1.0) -> RigConfig:
        """A rig whose nominal plant is this surrogate, randomised within its 95 % intervals.

        Timing, limits, task and ADS settings come from ``base`` (the reference rig if None);
        the plant, the deflection sensor and the ``[randomize]`` ranges come from the fit.
        Parameters the data left unidentified (infinite interval) are not randomised.

        :param base: rig to take the non-plant settings from.
        :param widen: factor on the half-widths of the intervals (1 = the 95 % intervals).
        """
        if not (math.isfinite(widen) and widen >= 0):
            raise ConfigError(f"widen must be a non-negative number, got {widen}")
        base = base or reference_rig()
        axis_values = {name: est.value for name, est in self.axis.items()}
        axis_values.setdefault("tau_accel_s", 0.0)  # a first-order loop, whatever base has
        axis_values["coulomb_mm_s2"] = max(axis_values["coulomb_mm_s2"], 0.0)
        axis_values["viscous_1_s"] = max(axis_values["viscous_1_s"], 0.0)
        axis = dataclasses.replace(base.axis, **axis_values)
        modes = tuple(
            ModeParams(freq_hz=m["freq_hz"].value, damping=min(max(m["damping"].value, 0.0), 0.99),
                       gain=m["gain"].value)
            for m in self.modes)
        sensors = dataclasses.replace(
            base.sensors, camera_latency_s=max(self.sensor.latency_s.value, 0.0),
            camera_noise_mm=max(self.sensor.noise_mm, 0.0),
            camera_drop_prob=min(max(self.sensor.drop_prob, 0.0), 0.99),
            camera_fps=self.sensor.frame_rate_hz)

        def rng(est: Estimate, low: float = -math.inf, high: float = math.inf
                ) -> tuple[float, float]:
            lo = est.value - widen * (est.value - est.ci95[0])
            hi = est.value + widen * (est.ci95[1] - est.value)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                return (est.value, est.value)
            return (min(max(lo, low), est.value), max(min(hi, high), est.value))

        def positive(est: Estimate) -> tuple[float, float]:
            lo, hi = rng(est, 0.0)
            # A positive quantity's interval is kept off zero (log-uniform draws, ω > 0).
            return (max(lo, 0.1 * est.value), hi)

        mode_freq = tuple(positive(m["freq_hz"]) for m in self.modes)
        mode_damping = tuple(_clip(positive(m["damping"]), 1e-4, 0.99) for m in self.modes)
        mode_gain = tuple(rng(m["gain"]) for m in self.modes)
        randomize = RandomizeParams(
            # The all-mode fields mirror the first mode for readers that only know them; the
            # per-mode fields (which override them) carry every mode.
            freq_hz=mode_freq[0], damping=mode_damping[0], gain=mode_gain[0],
            tau_v_s=positive(self.axis["tau_v_s"]),
            tau_accel_s=positive(self.axis["tau_accel_s"]) if "tau_accel_s" in self.axis
            else None,
            accel_limit_mm_s2=positive(self.axis["accel_limit_mm_s2"]),
            coulomb_mm_s2=_clip_low(rng(self.axis["coulomb_mm_s2"], 0.0), axis.coulomb_mm_s2),
            viscous_1_s=_clip_low(rng(self.axis["viscous_1_s"], 0.0), axis.viscous_1_s),
            mode_freq_hz=mode_freq, mode_damping=mode_damping, mode_gain=mode_gain,
            second_mode_prob=0.0)
        return dataclasses.replace(
            base, name=f"surrogate ({len(self.modes)} mode{'s' if len(self.modes) > 1 else ''})",
            axis=axis, modes=modes, sensors=sensors, randomize=randomize).validate()

    @classmethod
    def from_rig(cls, config: RigConfig, rel_halfwidth: float = 0.05) -> Surrogate:
        """A surrogate that is exactly a rig's nominal plant, with ±``rel_halfwidth`` intervals.

        For tests and for users who know their plant: it needs no recording.
        """
        def est(value: float) -> Estimate:
            half = abs(value) * rel_halfwidth
            return Estimate(value, (value - half, value + half), half / 1.96)

        names = AXIS_PARAMETERS + (SECOND_ORDER_PARAMETERS if config.axis.tau_accel_s > 0
                                   else ())
        axis = {name: est(getattr(config.axis, name)) for name in names}
        modes = tuple({name: est(getattr(m, name)) for name in MODE_PARAMETERS}
                      for m in config.modes)
        s = config.sensors
        sensor = SensorEstimate(est(s.camera_latency_s), s.camera_noise_mm, s.camera_drop_prob,
                                s.camera_fps)
        return cls(axis=axis, modes=modes, sensor=sensor, fit={"source": "rig file"})

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of the surrogate file."""
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "feedvib_version": self.feedvib_version,
            "model": self.model,
            "axis": {name: self.axis[name].to_dict()
                     for name in AXIS_PARAMETERS + SECOND_ORDER_PARAMETERS if name in self.axis},
            "modes": [{name: m[name].to_dict() for name in MODE_PARAMETERS} for m in self.modes],
            "sensor": {"latency_s": self.sensor.latency_s.to_dict(),
                       "noise_mm": self.sensor.noise_mm, "drop_prob": self.sensor.drop_prob,
                       "frame_rate_hz": self.sensor.frame_rate_hz},
            "fit": to_jsonable(self.fit),
            "sources": to_jsonable(list(self.sources)),
            "neural": self.neural,
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> Surrogate:
        """Parse and check a surrogate document.

        :raises ConfigError: a field is missing or malformed (the message names it).
        """
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ConfigError(f"{source} is not a feedvib surrogate file (no format: "
                              f"{FORMAT!r}); create one with `feedvib fit`")
        if data.get("format_version") != FORMAT_VERSION:
            raise ConfigError(f"{source}: surrogate format_version {data.get('format_version')!r}"
                              f" is not supported (expected {FORMAT_VERSION}); refit it")
        try:
            axis_data = _table(data.get("axis"), "axis")
            axis = {n: Estimate.from_dict(axis_data.get(n), f"axis.{n}")
                    for n in AXIS_PARAMETERS}
            axis.update({n: Estimate.from_dict(axis_data[n], f"axis.{n}")
                         for n in SECOND_ORDER_PARAMETERS if n in axis_data})
            modes_data = data.get("modes")
            if not isinstance(modes_data, list) or not modes_data:
                raise ConfigError("modes must be a non-empty list")
            modes = tuple(
                {n: Estimate.from_dict(_table(m, f"modes[{i}]").get(n), f"modes[{i}].{n}")
                 for n in MODE_PARAMETERS}
                for i, m in enumerate(modes_data))
            s = _table(data.get("sensor"), "sensor")
            sensor = SensorEstimate(
                latency_s=Estimate.from_dict(s.get("latency_s"), "sensor.latency_s"),
                noise_mm=_float(s.get("noise_mm"), "sensor.noise_mm"),
                drop_prob=_float(s.get("drop_prob", 0.0), "sensor.drop_prob"),
                frame_rate_hz=_float(s.get("frame_rate_hz"), "sensor.frame_rate_hz"))
            model = data.get("model", "greybox")
            if model not in ("greybox", "neural"):
                raise ConfigError(f"model must be 'greybox' or 'neural', got {model!r}")
            return cls(axis=axis, modes=modes, sensor=sensor, model=model,
                       fit=dict(data.get("fit") or {}), sources=tuple(data.get("sources") or ()),
                       neural=data.get("neural"),
                       feedvib_version=str(data.get("feedvib_version", "unknown")))
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def save(self, path: str | Path, force: bool = True) -> Path:
        """Write the surrogate file (JSON).

        :raises OutputError: it exists and ``force`` is false, or it cannot be written.
        """
        path = Path(path)
        if path.exists() and not force:
            raise OutputError(f"{path} exists; pass --force to overwrite it")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise OutputError(f"cannot write surrogate file {path}: {exc}") from None
        return path


def load_surrogate(path: str | Path) -> Surrogate:
    """Read a surrogate file written by ``feedvib fit``.

    :raises InputError: the file is missing or not JSON.
    :raises ConfigError: it is JSON but not a valid surrogate.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"surrogate file {path} does not exist; create it with "
                         f"`feedvib fit RECORDING.mcap -o {path}`") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"surrogate file {path} cannot be read: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"surrogate file {path} is not JSON ({exc}); "
                         f"create it with `feedvib fit`") from None
    return Surrogate.from_dict(data, source=str(path))


# --- helpers -------------------------------------------------------------------------------


def _clip_low(bounds: tuple[float, float], value: float) -> tuple[float, float]:
    return (max(bounds[0], 0.0), max(bounds[1], value))


def _clip(bounds: tuple[float, float], low: float, high: float) -> tuple[float, float]:
    return (min(max(bounds[0], low), high), min(max(bounds[1], low), high))


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be an object")
    return value
