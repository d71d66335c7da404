"""The grey-box identification's least-squares problem: the recordings on the cycle grid, the
residuals of the drive and the deflection, and the fit coordinates (logs of the positive
parameters) with their bounds and difference steps. The stages that solve it are
:mod:`feedvib.surrogate.greybox`."""

from __future__ import annotations

from typing import Any

import numpy as np

from feedvib.surrogate import spectral
from feedvib.surrogate.data import FitData
from feedvib.surrogate.greybox_model import (
    DriveEstimate,
    Mode,
    Motion,
    deflection_grid,
    motion_of,
    sample_at,
    simulate_velocity,
)


class Problem:
    """The data of one or more recordings arranged for fast residual evaluation.

    :param data: recordings (same PLC cycle).
    :param train_masks: per recording, (N,) True where a sample may be used for fitting.
    :param command_delay: command transport delay applied to every recording, cycles.
    :param segment: axis samples per simulated segment.
    :param warmup: samples simulated before each segment so that its start-up error decays.
    :param skip_s: initial time whose frames are ignored (the modes' unknown initial state).
    """

    def __init__(self, data: list[FitData], train_masks: list[np.ndarray],
                 command_delay: int = 0, segment: int = 250, warmup: int = 60,
                 skip_s: float = 0.5) -> None:
        self.data = data
        self.dt_s = data[0].dt_s
        self.command_delay = command_delay
        self.segment, self.warmup = segment, warmup
        lengths = [len(d.time_s) for d in data]
        self.offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
        self.v_meas = np.concatenate([d.velocity_mm_s for d in data])
        self.measured = np.concatenate([d.measured_mask for d in data])
        self.command = np.concatenate(
            [spectral.shift_command(d.command_mm_s, command_delay,
                                    d.info.get("command_before_mm_s")) for d in data])
        # Every segment owns the samples (s, s + segment] and is simulated from a measured
        # sample at least ``warmup`` before s (the recording's first sample at the latest).
        # With every cycle measured that is s − warmup; with one measurement per control
        # step it is the last measurement before that.
        rows = []
        for off, d, n in zip(self.offsets, data, lengths, strict=True):
            where = np.flatnonzero(d.measured_mask)
            for s in range(0, n - 1, segment):
                k = np.searchsorted(where, s - warmup, side="right") - 1
                rows.append((off + (where[k] if k >= 0 else where[0]), off + s,
                             off + min(s + segment, n - 1)))
        start = np.array([r[0] for r in rows])
        owned_from = np.array([r[1] for r in rows])
        owned_to = np.array([r[2] for r in rows])
        width = int((owned_to - start).max()) + 1
        self.seg_idx = start[:, None] + np.arange(width)[None, :]
        self.seg_idx = np.minimum(self.seg_idx, owned_to[:, None])
        self.seg_command = self.command[self.seg_idx[:, :-1]]
        owned = (self.seg_idx > owned_from[:, None]) & (self.seg_idx <= owned_to[:, None])
        # A row's cycles after its last owned sample repeat that sample (clipped indices);
        # they are never owned, so what they simulate does not matter.
        owned[:, 1:] &= self.seg_idx[:, 1:] != self.seg_idx[:, :-1]
        self.owned_valid = owned
        self.owned_idx = self.seg_idx[owned]
        train = np.concatenate(train_masks)
        self.v_train = train[self.owned_idx] & self.measured[self.owned_idx]
        # Frames: logged time, value, and which ones count.
        self.frames = []
        for d, mask in zip(data, train_masks, strict=True):
            k = np.clip(np.round((d.frame_time_s - d.time_s[0]) / self.dt_s).astype(int), 0,
                        len(d.time_s) - 1)
            use = mask[k] & (d.frame_time_s - d.time_s[0] >= skip_s)
            self.frames.append((d.frame_time_s, d.deflection_mm, use))
        self.n_velocity = int(self.v_train.sum())
        self.n_frames = int(sum(f[2].sum() for f in self.frames))

    # --- drive --------------------------------------------------------------------------

    def motion(self, tr: DriveEstimate) -> Motion:
        """Simulated motion at every sample (segments from the measured velocity)."""
        v0 = self.v_meas[self.seg_idx[:, 0]]
        sim = simulate_velocity(tr, v0, self.seg_command, self.dt_s)
        full = self.v_meas.copy()
        full[self.owned_idx] = sim[self.owned_valid]
        return motion_of(tr, full, self.command)

    def velocity_residual(self, motion: Motion) -> np.ndarray:
        return (motion.velocity_mm_s - self.v_meas)[self.owned_idx][self.v_train]

    # --- modes --------------------------------------------------------------------------

    def deflection_predictions(self, modes: list[Mode], latency_s: float, offset_mm: float,
                               velocity_full: Motion) -> list[np.ndarray]:
        """Modelled deflection at every logged frame of every recording."""
        out = []
        for d, off in zip(self.data, self.offsets, strict=True):
            y = deflection_grid(modes, velocity_full.part(off, off + len(d.time_s)), self.dt_s)
            out.append(sample_at(y, d.time_s, d.frame_time_s - latency_s) + offset_mm)
        return out

    def deflection_residual(self, modes: list[Mode], latency_s: float, offset_mm: float,
                            velocity_full: Motion) -> np.ndarray:
        pred = self.deflection_predictions(modes, latency_s, offset_mm, velocity_full)
        return np.concatenate([(p - y)[use] for p, (_, y, use) in zip(pred, self.frames,
                                                                        strict=True)])

    def unit_grids(self, modes: list[Mode], velocity_full: Motion) -> list[np.ndarray]:
        """Per recording, (N, M) deflection of each mode with unit gain on the axis grid."""
        out = []
        for d, off in zip(self.data, self.offsets, strict=True):
            part = velocity_full.part(off, off + len(d.time_s))
            out.append(np.stack([deflection_grid([Mode(m.freq_hz, m.damping, 1.0)], part,
                                                 self.dt_s) for m in modes], axis=1))
        return out

    def unit_responses(self, grids: list[np.ndarray], latency_s: float) -> np.ndarray:
        """(n_used_frames, M) unit-gain mode responses at the used frames for a latency."""
        rows = []
        for d, grid, (t, _, use) in zip(self.data, grids, self.frames, strict=True):
            rows.append(sample_at(grid, d.time_s, t[use] - latency_s))
        return np.concatenate(rows)

    def measured_frames(self) -> np.ndarray:
        return np.concatenate([y[use] for _, y, use in self.frames])


def mode_coords(modes: list[Mode]) -> np.ndarray:
    return np.array([c for m in modes for c in (np.log(m.freq_hz), np.log(m.damping), m.gain)])


def modes_from(x: np.ndarray) -> list[Mode]:
    return [Mode(float(np.exp(x[3 * i])), float(np.exp(x[3 * i + 1])), float(x[3 * i + 2]))
            for i in range(len(x) // 3)]


def mode_bounds(n_modes: int, dt_s: float, frame_period_s: float) -> tuple[list, list]:
    f_max = min(0.5 / dt_s, 2.0 / frame_period_s)
    lo = [np.log(0.1), np.log(1e-4), -np.inf] * n_modes
    hi = [np.log(f_max), np.log(0.9), np.inf] * n_modes
    return lo, hi


def drive_steps(x: np.ndarray) -> np.ndarray:
    """Central-difference steps of the drive coordinates (``x``: those coordinates).

    The drive's regime is decided at each cycle's start, so the simulated velocity jumps
    (by a few % of a cycle's velocity change) when a parameter moves a regime switch by one
    cycle. A tiny step may straddle one such jump and see a huge slope; steps of 0.1 %
    average over many switch events and give the slope of the smooth trend.
    """
    steps = [1e-3, 1e-3, 1e-3 * max(abs(x[2]), 1.0), 1e-3 * max(abs(x[3]), 0.1)]
    return np.array(steps + [1e-3] if len(x) > 4 else steps)


def central_jacobian(fun: Any, x: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Jacobian of ``fun`` by central differences with the given steps."""
    cols = []
    for k, h in enumerate(steps):
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        cols.append((fun(xp) - fun(xm)) / (2.0 * h))
    return np.stack(cols, axis=1)
