"""Fitting data as plain arrays: from recordings, from the simulated rig, and its segments.

The fitting core never sees a file format. One recording becomes one :class:`FitData`:

* axis samples on the PLC cycle grid ``time_s[k] = t₀ + k·dt``: the state (position,
  velocity) measured at ``t_k`` and the velocity command sent at ``t_k``, which acts over
  ``[t_k, t_{k+1})``;
* deflection frames at the times they were *logged* (``frame_time_s``); the sensor latency
  (logged minus exposed) is a fit parameter, not something the data carry.

A recording over ADS from a PLC with the sample buffer holds every PLC cycle, like ``--sim``
(a stall longer than the buffer leaves a gap, bridged below). One read over ADS once per
control step (a PLC without the buffer: one axis sample every ``k`` PLC cycles,
stamped with ``plc_cycle``, with jitter and the occasional missed step) is placed on the same
PLC-cycle grid by :func:`to_cycle_grid`: the state is *measured* only at the cycles it was read
(``measured``), the command is known at every cycle (each recorder logs with a sample the
command that was in force over the interval ending at it, see :func:`to_cycle_grid`), and the
fit simulates the exact plant cycle by cycle, comparing with the measurements where they exist.

Held frames (a camera repeating its last value after a dropped frame, or a logger writing
the latest frame every cycle) are removed: only a change of value is a new frame.

:func:`simulate_recording` produces the same arrays from the simulated rig with known true
parameters (docs/design.md §3 sensors: 1 µm encoder, 120 fps camera, latency, noise, drops).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from feedvib.config import LimitParams, SensorParams
from feedvib.errors import InputError
from feedvib.plant.dynamics import BatchPlant
from feedvib.plant.model import OUT_DEFLECTION, OUT_POSITION, OUT_VELOCITY
from feedvib.plant.params import PlantBatchParams
from feedvib.plant.sensors import quantize_position

#: The shortest recording the fit accepts, s.
MIN_DURATION_S = 5.0
#: The fewest deflection frames the fit accepts.
MIN_FRAMES = 200

NEEDED = ("a recording of at least 10 s of fast moves (e.g. `feedvib record --sim --program "
          "moves --duration 60`) with the axis state and a deflection channel")


@dataclass
class FitData:
    """One recording as arrays (see the module docstring for the time conventions)."""

    time_s: np.ndarray
    """(N,) axis sample times on a uniform grid, s."""
    command_mm_s: np.ndarray
    """(N,) velocity command sent at each sample, mm/s."""
    position_mm: np.ndarray
    """(N,) measured position, mm."""
    velocity_mm_s: np.ndarray
    """(N,) measured velocity, mm/s."""
    frame_time_s: np.ndarray
    """(F,) times at which deflection frames were logged, s (increasing)."""
    deflection_mm: np.ndarray
    """(F,) measured deflection of each frame, mm."""
    name: str = "<arrays>"
    """Where the data came from (file name)."""
    info: dict[str, Any] = field(default_factory=dict)
    """Extra facts about the source (sha256, metadata, true parameters for simulations)."""
    measured: np.ndarray | None = None
    """(N,) True at the grid samples where position and velocity were measured (None: all).
    Elsewhere they are interpolated and only serve as plot/spectral input, never as data."""

    @property
    def measured_mask(self) -> np.ndarray:
        """(N,) bool: where the axis state was measured."""
        if self.measured is None:
            return np.ones(len(self.time_s), dtype=bool)
        return np.asarray(self.measured, dtype=bool)

    @property
    def sample_step_cycles(self) -> int:
        """Typical spacing of the measured axis samples, in grid samples (1 for 1 kHz logs)."""
        if self.measured is None:
            return 1
        return max(int(np.median(np.diff(np.flatnonzero(self.measured_mask)))), 1)

    @property
    def dt_s(self) -> float:
        """The axis sample period, s."""
        return float(self.time_s[1] - self.time_s[0])

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def frame_period_s(self) -> float:
        """Estimated frame period: mean of the frame intervals that are not drops, s."""
        intervals = np.diff(self.frame_time_s)
        median = np.median(intervals)
        return float(intervals[intervals < 1.5 * median].mean())

    @property
    def drop_fraction(self) -> float:
        """Fraction of frames missing, from the gaps between logged frames."""
        period = self.frame_period_s
        expected = (self.frame_time_s[-1] - self.frame_time_s[0]) / period + 1.0
        return float(max(0.0, 1.0 - len(self.frame_time_s) / expected))

    def validate(self) -> FitData:
        """Check that the data can identify the plant.

        :raises InputError: too short, missing deflection, no excitation or constant signals;
            the message says what recording is needed.
        """
        n = len(self.time_s)
        for name in ("command_mm_s", "position_mm", "velocity_mm_s"):
            if len(getattr(self, name)) != n:
                raise InputError(f"{self.name}: axis column {name} has {len(getattr(self, name))}"
                                 f" samples, time has {n}")
        if n < 3 or self.duration_s < MIN_DURATION_S:
            raise InputError(f"{self.name} is too short ({max(self.duration_s, 0.0):.1f} s of "
                             f"axis data; at least {MIN_DURATION_S:.0f} s needed): use {NEEDED}")
        steps = np.diff(self.time_s)
        if not np.allclose(steps, steps[0], rtol=1e-3, atol=1e-9) or steps[0] <= 0:
            raise InputError(f"{self.name}: axis samples are not on a uniform PLC-cycle grid "
                             f"(gaps or reordering); record with the PLC cycle as the time base "
                             f"or repair the file with `feedvib recover`")
        if len(self.frame_time_s) == 0:
            raise InputError(f"{self.name} has no deflection samples: the fit needs {NEEDED}")
        if len(self.frame_time_s) < MIN_FRAMES:
            raise InputError(f"{self.name} has only {len(self.frame_time_s)} deflection frames "
                             f"(at least {MIN_FRAMES} needed): use {NEEDED}")
        for name in ("command_mm_s", "velocity_mm_s", "deflection_mm"):
            values = getattr(self, name)
            if not np.all(np.isfinite(values)):
                raise InputError(f"{self.name}: {name} holds NaN or infinite values")
        if np.ptp(self.command_mm_s) == 0.0 or np.ptp(self.velocity_mm_s) == 0.0:
            raise InputError(f"{self.name}: the velocity command/velocity is constant, so "
                             f"nothing excites the plant: use {NEEDED}")
        if np.ptp(self.deflection_mm) == 0.0:
            raise InputError(f"{self.name}: the deflection signal is constant (sensor not "
                             f"tracking?): use {NEEDED}")
        # A plant is identifiable only if the axis accelerates noticeably: ask for moves that
        # reach at least 5 % of a typical velocity limit.
        if np.ptp(self.velocity_mm_s) < 20.0:
            raise InputError(f"{self.name}: the axis barely moves (velocity range "
                             f"{np.ptp(self.velocity_mm_s):.2f} mm/s), so there is no "
                             f"excitation to identify: use {NEEDED}")
        return self


def frames_from_samples(time_s: np.ndarray, value_mm: np.ndarray,
                        valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frames from a logged deflection column: drop invalid rows and held (repeated) values.

    :param time_s: (R,) times of the logged rows.
    :param value_mm: (R,) logged deflection.
    :param valid: (R,) optional mask of rows whose quality is good.
    :returns: frame times and values (a new frame is a change of value).
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    value_mm = np.asarray(value_mm, dtype=np.float64)
    keep = np.isfinite(value_mm) & np.isfinite(time_s)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool)
    time_s, value_mm = time_s[keep], value_mm[keep]
    order = np.argsort(time_s, kind="stable")
    time_s, value_mm = time_s[order], value_mm[order]
    if len(value_mm) == 0:
        return time_s, value_mm
    new = np.concatenate([[True], np.diff(value_mm) != 0.0])
    return time_s[new], value_mm[new]


def from_recording(recording: Any, name: str = "<recording>") -> FitData:
    """Arrays from a :class:`feedvib.recording.reader.Recording` (pandas DataFrames).

    :raises InputError: a needed channel or column is missing.
    """
    axis = getattr(recording, "axis", None)
    deflection = getattr(recording, "deflection", None)
    columns = ("time_s", "position_mm", "velocity_mm_s", "command_mm_s")
    if axis is None or len(axis) == 0:
        raise InputError(f"{name} has no /axis/state samples: the fit needs {NEEDED}")
    missing = [c for c in columns if c not in axis.columns]
    if missing:
        raise InputError(f"{name}: /axis/state lacks {', '.join(missing)}: the fit needs {NEEDED}")
    if deflection is None or len(deflection) == 0 or "deflection_mm" not in deflection.columns:
        raise InputError(f"{name} has no /deflection channel: the fit needs {NEEDED}")
    axis = axis.sort_values("time_s", kind="stable")
    valid = None
    if "quality" in deflection.columns:
        quality = deflection["quality"]
        if quality.dtype.kind in "fiub":
            valid = quality.to_numpy(dtype=float) > 0
        else:
            valid = ~quality.astype(str).str.lower().isin(["dropped", "lost", "bad", "invalid"])
            valid = valid.to_numpy()
    # time_s is the exposure time; the sample reached the logger latency_s later (when the
    # recorder knew it). The fit estimates the whole exposure-to-availability latency from
    # the availability times, so that it works whether or not latency_s was logged.
    logged = deflection["time_s"].to_numpy(dtype=np.float64)
    recorded_latency = None
    if "latency_s" in deflection.columns:
        lat = pd_float(deflection["latency_s"])
        if np.isfinite(lat).any():
            recorded_latency = float(np.nanmedian(lat))
            logged = logged + np.where(np.isfinite(lat), lat, recorded_latency)
    frame_t, frame_y = frames_from_samples(logged, deflection["deflection_mm"].to_numpy(
        dtype=np.float64, na_value=np.nan), valid)
    raw = pd_float(deflection["deflection_mm"])
    raw = raw[np.isfinite(raw)]
    if len(raw) >= MIN_FRAMES and np.ptp(raw) == 0.0:
        # Removing held frames would leave one; say what is actually wrong.
        raise InputError(f"{name}: the deflection signal is constant ({raw[0]:g} mm in all "
                         f"{len(raw)} samples; sensor not tracking?): use {NEEDED}")
    metadata = getattr(recording, "metadata", {}) or {}
    info = {"metadata": metadata, "recorded_latency_s": recorded_latency,
            "deflection": _deflection_sampling(deflection, logged, valid)}
    columns = {c: axis[c].to_numpy(dtype=np.float64) for c in columns}
    cycles = axis["plc_cycle"].to_numpy() if "plc_cycle" in axis.columns else None
    if cycles is not None and len(cycles) > 2 and np.any(np.diff(cycles) > 1):
        # One sample per control step (ADS without the sample buffer), decimated, or gaps
        # where a PLC's sample buffer overran: place the samples by PLC cycle.
        plc_cycle_s = _plc_cycle_s(metadata, columns["time_s"], cycles)
        grid = to_cycle_grid(cycles, columns["position_mm"], columns["velocity_mm_s"],
                             columns["command_mm_s"], plc_cycle_s, name)
        # The command logged with the first sample was in force before it: what a delayed
        # start of the next command leaves acting.
        info["command_before_mm_s"] = float(columns["command_mm_s"][0])
        info["axis_step_cycles"] = int(np.median(np.diff(np.unique(cycles))))
        info["missed_steps"] = int(np.sum(np.diff(np.unique(cycles))
                                          > 1.5 * info["axis_step_cycles"]))
        return FitData(*grid[:4], frame_time_s=frame_t, deflection_mm=frame_y, name=name,
                       info=info, measured=grid[4])
    command = columns["command_mm_s"]
    if cycles is not None and len(command) > 1:
        # Every PLC cycle, logged by feedvib's recorders with the command of the cycle that
        # ends at the sample (to_cycle_grid): FitData's command acts over the cycle after its
        # sample, so each sample takes the next one's. Left to the fit as a delay of −1, a
        # second-order loop's lag (which a first-order fit reads as a delay ≥ 0) hid it, and
        # τ and τ_a came out 10–35 % short.
        command = np.append(command[1:], command[-1])
    return FitData(
        time_s=columns["time_s"], command_mm_s=command,
        position_mm=columns["position_mm"], velocity_mm_s=columns["velocity_mm_s"],
        frame_time_s=frame_t, deflection_mm=frame_y, name=name, info=info)


def _deflection_sampling(deflection: Any, logged_s: np.ndarray, valid: np.ndarray | None
                         ) -> dict[str, Any]:
    """How the deflection was logged: its source and the spacing of the logged rows, s.

    Held values make the frames sparser than the rows; the two together tell a sensor's own
    rate from a log that holds one row per control step
    (:func:`~feedvib.surrogate.spectral.observable_band`).
    """
    source = None
    if "source" in deflection.columns and len(deflection):
        source = str(deflection["source"].astype(str).mode().iloc[0])
    keep = np.isfinite(logged_s) if valid is None else np.isfinite(logged_s) & valid
    rows = np.unique(logged_s[keep])
    period = float(np.median(np.diff(rows))) if len(rows) > 2 else None
    return {"source": source, "logged_period_s": period}


def _plc_cycle_s(metadata: dict[str, Any], time_s: np.ndarray, cycles: np.ndarray) -> float:
    """The PLC cycle: from the file's metadata, else from ``time_s / plc_cycle``."""
    value = (metadata.get("feedvib") or {}).get("plc_cycle_s") if isinstance(
        metadata.get("feedvib"), dict) else None
    if value:
        return float(value)
    span = float(cycles[-1] - cycles[0])
    return float((time_s[-1] - time_s[0]) / span) if span > 0 else 0.001


#: Longest gap between axis samples bridged by the command-hold rule, in PLC cycles; the PLC
#: watchdog (100 ms) halts the axis long before, so a longer gap means the log is broken.
MAX_GAP_CYCLES = 200


def to_cycle_grid(plc_cycle: np.ndarray, position_mm: np.ndarray, velocity_mm_s: np.ndarray,
                  command_mm_s: np.ndarray, plc_cycle_s: float, name: str = "<recording>"
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Axis samples stamped with PLC cycles on the PLC-cycle grid.

    Both recorders log with a sample the command in force over the interval that *ends* at
    it: :func:`~feedvib.recording.recorder.record_axis` logs ``AxisState.command_mm_s``, the
    command sent after the previous read (the new one is sent after this read, and logged
    with the next sample); :func:`~feedvib.recording.recorder.record_sim` logs with cycle
    ``c`` the command of the step that cycle ends. So the command over grid cycle
    ``[c, c+1)`` is the one logged with the first sample after ``c``. This holds across a
    missed step too (the last command stays in force until the next read). The transport
    delay from the read to the PLC applying a new command is left to the fit.

    :param plc_cycle: (R,) PLC cycle of every sample (increasing, duplicates dropped).
    :param plc_cycle_s: the PLC cycle, s.
    :returns: time, command, position, velocity on the grid (position and velocity linearly
        interpolated between samples) and the mask of measured samples.
    :raises InputError: the cycles go backwards or leave a gap no control loop survives.
    """
    cycles = np.asarray(plc_cycle, dtype=np.int64)
    if np.any(np.diff(cycles) < 0):
        raise InputError(f"{name}: the PLC cycle counter goes backwards (a wrap or a PLC "
                         f"restart); record again or split the file")
    cycles, first = np.unique(cycles, return_index=True)
    gaps = np.diff(cycles)
    if gaps.size and gaps.max() > MAX_GAP_CYCLES:
        raise InputError(f"{name}: {int(gaps.max())} PLC cycles pass between two axis samples "
                         f"(at most {MAX_GAP_CYCLES} can be bridged): the recording is broken "
                         f"there; record again or repair the file with `feedvib recover`")
    grid = np.arange(cycles[0], cycles[-1] + 1)
    index = cycles - cycles[0]
    measured = np.zeros(len(grid), dtype=bool)
    measured[index] = True
    position = np.interp(grid, cycles, np.asarray(position_mm, dtype=np.float64)[first])
    velocity = np.interp(grid, cycles, np.asarray(velocity_mm_s, dtype=np.float64)[first])
    logged = np.asarray(command_mm_s, dtype=np.float64)[first]
    # Command over [c, c+1): the one logged with the first sample at a cycle > c.
    after = np.searchsorted(cycles, grid, side="right")
    command = logged[np.minimum(after, len(cycles) - 1)]
    return grid * plc_cycle_s, command, position, velocity, measured


def pd_float(column: Any) -> np.ndarray:
    """A pandas column as float64 with missing values as NaN."""
    return column.to_numpy(dtype=np.float64, na_value=np.nan)


# --- held-out blocks -----------------------------------------------------------------------


def holdout_mask(n_samples: int, dt_s: float, holdout: float, block_s: float = 5.0
                 ) -> np.ndarray:
    """Which axis samples are held out: evenly spaced blocks covering ``holdout`` of the data.

    :param n_samples: axis samples of the recording.
    :param holdout: fraction to hold out (0 = none).
    :param block_s: block length, s.
    :returns: (N,) bool, True where held out.
    """
    mask = np.zeros(n_samples, dtype=bool)
    if holdout <= 0:
        return mask
    block = max(int(round(block_s / dt_s)), 1)
    if n_samples < 4 * block:
        # A short recording: five blocks, so that one of them is about 20 %, not half.
        block = max(n_samples // 5, 1)
    n_blocks = max(n_samples // block, 1)
    n_hold = min(max(int(round(holdout * n_blocks)), 1), max(n_blocks - 1, 1))
    # Spread the held-out blocks over the recording, never the very first one (start-up).
    chosen = np.unique(np.round(np.linspace(0, n_blocks - 1, n_hold + 2)[1:-1]).astype(int))
    for b in chosen:
        mask[b * block:(b + 1) * block] = True
    return mask


# --- the simulated rig ---------------------------------------------------------------------


class _MovesProgram:
    """Random moves: targets within the soft limits, random speeds, random dwell times.

    The command is a saturated proportional position loop, so a move starts with a velocity
    step (the drive saturates) and ends with a decelerating approach (the lag regime): both
    regimes of the drive and a broad band of frequencies are excited.
    """

    def __init__(self, rng: np.random.Generator, batch_size: int, step_s: float,
                 limits: LimitParams) -> None:
        self.rng, self.step_s, self.limits = rng, step_s, limits
        self.batch = batch_size
        self.target = np.full(batch_size, np.nan)
        self.speed = np.zeros(batch_size)
        self.dwell_s = np.zeros(batch_size)
        self.gain_1_s = np.zeros(batch_size)

    def __call__(self, position_mm: np.ndarray) -> np.ndarray:
        lo, hi = self.limits.soft_min_mm + 10.0, self.limits.soft_max_mm - 10.0
        new = np.isnan(self.target)
        if new.any():
            k = int(new.sum())
            self.target[new] = self.rng.uniform(lo, hi, size=k)
            self.speed[new] = self.rng.uniform(0.15, 1.0, size=k) * self.limits.velocity_mm_s
            self.gain_1_s[new] = self.rng.uniform(10.0, 60.0, size=k)
            self.dwell_s[new] = self.rng.uniform(0.2, 1.2, size=k)
        error = self.target - position_mm
        cmd = np.clip(self.gain_1_s * error, -self.speed, self.speed)
        arrived = np.abs(error) < 0.5
        self.dwell_s[arrived] -= self.step_s
        done = arrived & (self.dwell_s <= 0)
        self.target[done] = np.nan
        return cmd


def simulate_recording(params: PlantBatchParams, sensors: SensorParams, duration_s: float,
                       rng: np.random.Generator, *, dt_s: float = 0.001,
                       command_period_s: float = 0.01, velocity_noise_mm_s: float = 0.2,
                       limits: LimitParams | None = None, start_mm: float = 250.0
                       ) -> list[FitData]:
    """Record random moves on a batch of simulated rigs with known parameters.

    The plant is the exact one of :mod:`feedvib.plant.dynamics`; the command is updated every
    ``command_period_s`` (like an agent) and held; the encoder quantises position; the
    velocity reading carries white noise; the camera exposes frames at ``camera_fps``, logs
    them ``camera_latency_s`` later (rounded to the cycle), adds Gaussian noise and drops
    frames with ``camera_drop_prob``.

    :returns: one :class:`FitData` per rig, with the true parameters in ``info["true"]``.
    """
    limits = limits or LimitParams()
    k = max(int(round(command_period_s / dt_s)), 1)
    n_steps = int(round(duration_s / (k * dt_s)))
    batch = params.batch_size
    plant = BatchPlant(params, dt_s, k)
    plant.reset(start_mm)
    program = _MovesProgram(rng, batch, k * dt_s, limits)
    n = n_steps * k + 1
    out = np.empty((batch, n, 3))
    cmd = np.zeros((batch, n))
    out[:, 0] = np.stack([plant.position_mm, plant.velocity_mm_s, plant.deflection_mm], axis=1)
    cycles = np.arange(1, k + 1)
    for step in range(n_steps):
        u = program(out[:, step * k, OUT_POSITION])
        cmd[:, step * k:(step + 1) * k] = u[:, None]
        out[:, step * k + 1:(step + 1) * k + 1] = plant.step(u, cycles)
    cmd[:, -1] = cmd[:, -2]
    time_s = np.arange(n) * dt_s
    latency_cycles = int(round(sensors.camera_latency_s / dt_s))
    n_frames = int((n - 1 - latency_cycles) * dt_s * sensors.camera_fps)
    exposure = np.round(np.arange(n_frames) / sensors.camera_fps / dt_s).astype(int)
    data = []
    for b in range(batch):
        values = out[b, exposure, OUT_DEFLECTION] + rng.normal(
            0.0, sensors.camera_noise_mm, size=n_frames)
        kept = rng.random(n_frames) >= sensors.camera_drop_prob
        true = params.subset(slice(b, b + 1))
        data.append(FitData(
            time_s=time_s, command_mm_s=cmd[b],
            position_mm=quantize_position(out[b, :, OUT_POSITION], sensors.encoder_resolution_mm),
            velocity_mm_s=out[b, :, OUT_VELOCITY] + rng.normal(0.0, velocity_noise_mm_s, n),
            frame_time_s=time_s[exposure[kept] + latency_cycles],
            deflection_mm=values[kept], name=f"simulated rig {b}",
            info={"true": {k_: v[0].tolist() for k_, v in true.__dict__.items()},
                  "latency_s": latency_cycles * dt_s, "noise_mm": sensors.camera_noise_mm,
                  "true_deflection_mm": out[b, :, OUT_DEFLECTION]}))
    return data
