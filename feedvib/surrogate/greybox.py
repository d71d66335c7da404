"""Grey-box identification: the docs/design.md §3 plant fitted by nonlinear least squares.

The model (drive and modes, cycle by cycle) is :mod:`feedvib.surrogate.greybox_model`, the
least-squares problem :mod:`feedvib.surrogate.greybox_problem`. The
fit runs in three stages so that every stage starts close to its minimum:

1. the drive from command → measured velocity (ARX start, then simulation error over short
   segments that start from the measured velocity, simulated all at once with numpy), first
   or second order (:mod:`feedvib.surrogate.greybox_drive`);
2. the modes from the simulated velocity → measured deflection, per candidate number of
   modes (spectral-peak start, latency by a grid search, then least squares), the number
   chosen by BIC when asked for ``auto``; every mode is a linear filter (``lfilter``);
3. everything jointly, with residuals weighted by their noise levels.

The 95 % intervals come from :mod:`feedvib.surrogate.uncertainty` applied to the joint fit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize

from feedvib.errors import InputError
from feedvib.surrogate import spectral
from feedvib.surrogate.data import NEEDED, FitData
from feedvib.surrogate.greybox_drive import fit_loop_order, fit_translator
from feedvib.surrogate.greybox_model import (
    MODE_COORDS,
    DriveEstimate,
    Mode,
    Motion,
    motion_of,
    simulate_velocity,
)
from feedvib.surrogate.greybox_problem import (
    Problem,
    central_jacobian,
    drive_steps,
    mode_bounds,
    mode_coords,
    modes_from,
)
from feedvib.surrogate.uncertainty import (
    add_block_uncertainty,
    interval,
    jackknife_cov,
    sandwich_covariance,
    standard_errors,
)

#: Names of the sensor coordinates.
SENSOR_COORDS = ("latency_s", "offset_mm")

#: Command delays (PLC cycles) tried for recordings sampled once per control step.
SPARSE_COMMAND_DELAYS = range(0, 6)

MAX_AUTO_MODES = 3
#: With ``--modes auto``, a candidate whose fit drives a mode's damping above this is rejected:
#: it is no resonance (no vibration-free move can be planned on it), it soaks up model error.
MAX_MODE_DAMPING = 0.3
#: With ``--modes auto``, a fitted mode must stay within this relative distance of the
#: spectral peak it started from (else the data do not support it as that resonance).
MAX_PEAK_DRIFT = 0.1
#: With ``--modes auto``, one more mode must remove at least this fraction of the deflection
#: residual: a BIC gain alone is won by fitting structured noise (sensor timing jitter, a
#: sample-and-hold) with a tiny, barely damped "mode".
MIN_RSS_REDUCTION = 0.1
@dataclass
class GreyBoxFit:
    """Result of :func:`fit_greybox`."""

    translator: DriveEstimate
    modes: list[Mode]
    latency_s: float
    offset_mm: float
    coords: np.ndarray
    """Estimate in fit coordinates (see :attr:`names`)."""
    cov: np.ndarray
    """Covariance of :attr:`coords` (sandwich, Newey–West)."""
    names: list[str]
    sigma_velocity_mm_s: float
    """Residual standard deviation of the velocity fit."""
    sigma_deflection_mm: float
    """Residual standard deviation of the deflection fit."""
    sensor_noise_mm: float
    """The part of the deflection residual that does not grow with the deflection rate: the
    sensor's own noise (see :func:`split_noise`)."""
    timing_jitter_s: float
    """Standard deviation of the frames' time stamps about latency + log time, s."""
    command_delay_cycles: int
    selection: dict[str, Any] = field(default_factory=dict)
    """Number-of-modes selection: BIC per candidate and the choice."""
    initial: dict[str, Any] = field(default_factory=dict)
    """The spectral/ARX initial estimates."""
    stats: dict[str, Any] = field(default_factory=dict)
    """Solver statistics (evaluations, time per stage)."""

    def estimates(self) -> dict[str, tuple[float, tuple[float, float], float]]:
        """Value, 95 % interval and standard error of every parameter, in natural units.

        Keys: ``tau_v_s``, ``accel_limit_mm_s2``, ``coulomb_mm_s2``, ``viscous_1_s``,
        ``modes[i].freq_hz`` / ``.damping`` / ``.gain``, ``latency_s``, ``offset_mm``.
        """
        std = standard_errors(self.cov, self.coords)
        out = {}
        for name, x, s in zip(self.names, self.coords, std, strict=True):
            log = ".log_" in name or name.startswith("log_")
            key = name.replace("log_", "")
            out[key] = interval(float(x), float(s), log_scale=log)
        return out


def latency_grid_search(problem: Problem, modes: list[Mode], velocity_full: Motion,
                        max_latency_s: float = 0.1) -> tuple[float, np.ndarray, float]:
    """Latency on a 1-cycle grid, with the gains and offset by linear least squares.

    This is the cross-correlation of measured and modelled deflection, made exact for
    several modes: for each candidate latency the best linear combination of the unit-gain
    mode responses is found.

    :returns: latency (s), gains (M,) and offset (mm).
    """
    y = problem.measured_frames()
    grids = problem.unit_grids(modes, velocity_full)
    best = None
    for latency in np.arange(0.0, max_latency_s + 1e-12, problem.dt_s):
        basis = problem.unit_responses(grids, latency)
        basis = np.concatenate([basis, np.ones((len(y), 1))], axis=1)
        coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
        rss = float(np.sum((basis @ coef - y) ** 2))
        if best is None or rss < best[0]:
            best = (rss, latency, coef)
    _, latency, coef = best
    return float(latency), coef[:-1], float(coef[-1])


def deflection_terms(problem: Problem, x: np.ndarray, velocity_full: Motion,
                     jac: bool = True, step: float = 1e-6
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """Deflection residual and its Jacobian in the mode coordinates, cheaply.

    ``x`` = per mode (log f, log ζ, γ), then latency and offset. The gains and the offset
    enter linearly (their columns are the unit-gain responses and ones), the latency's column
    is the negative slope of the response, and only frequency and damping need a finite
    difference, one filter run each.
    """
    m = (len(x) - 2) // 3
    modes = modes_from(x[:3 * m])
    latency, offset = x[3 * m], x[3 * m + 1]
    gains = np.array([md.gain for md in modes])
    grids = problem.unit_grids(modes, velocity_full)
    basis = problem.unit_responses(grids, latency)
    residual = basis @ gains + offset - problem.measured_frames()
    if not jac:
        return residual, None
    out = np.zeros((len(residual), 3 * m + 2))
    out[:, 3 * m + 1] = 1.0
    slopes = problem.unit_responses([np.gradient(g, problem.dt_s, axis=0) for g in grids],
                                    latency)
    out[:, 3 * m] = -(slopes @ gains)
    for i, md in enumerate(modes):
        out[:, 3 * i + 2] = basis[:, i]
        for k, changed in ((0, Mode(md.freq_hz * np.exp(step), md.damping, 1.0)),
                           (1, Mode(md.freq_hz, md.damping * np.exp(step), 1.0))):
            moved = problem.unit_responses(problem.unit_grids([changed], velocity_full), latency)
            out[:, 3 * i + k] = md.gain * (moved[:, 0] - basis[:, i]) / step
    return residual, out


def fit_modes(problem: Problem, modes: list[Mode], latency_s: float, offset_mm: float,
              velocity_full: Motion, max_nfev: int = 60
              ) -> tuple[list[Mode], float, float, Any]:
    """Stage 2: least squares of the deflection for a fixed simulated velocity."""
    m = len(modes)
    x0 = np.concatenate([mode_coords(modes), [latency_s, offset_mm]])
    lo, hi = mode_bounds(m, problem.dt_s, min(d.frame_period_s for d in problem.data))
    lo, hi = lo + [-0.05, -np.inf], hi + [0.5, np.inf]
    x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    sol = scipy.optimize.least_squares(
        lambda x: deflection_terms(problem, x, velocity_full, jac=False)[0], x0,
        jac=lambda x: deflection_terms(problem, x, velocity_full)[1],
        method="trf", x_scale="jac", bounds=(lo, hi), max_nfev=max_nfev)
    return modes_from(sol.x[:3 * m]), float(sol.x[3 * m]), float(sol.x[3 * m + 1]), sol


def reject_candidate(modes: list[Mode], start: list[Mode], rss: float,
                     rss_fewer: float | None) -> str | None:
    """Why a candidate number of modes is not a resonance model (None if it is one).

    :param modes: the fitted modes (same order as ``start``).
    :param start: the spectral peaks they started from.
    :param rss: deflection residual sum of squares of the candidate.
    :param rss_fewer: that of the candidate with one mode fewer (None for the first).
    """
    for md, peak in zip(modes, start, strict=True):
        if md.damping >= MAX_MODE_DAMPING:
            return f"{md.freq_hz:.3g} Hz mode damping {md.damping:.2f} ≥ {MAX_MODE_DAMPING}"
        if abs(md.freq_hz - peak.freq_hz) > MAX_PEAK_DRIFT * peak.freq_hz:
            return (f"{md.freq_hz:.3g} Hz mode left its spectral peak at "
                    f"{peak.freq_hz:.3g} Hz")
    if rss_fewer is not None and rss > (1.0 - MIN_RSS_REDUCTION) * rss_fewer:
        return (f"one more mode removes only {100 * (1 - rss / rss_fewer):.1f} % of the "
                f"deflection residual (< {100 * MIN_RSS_REDUCTION:.0f} %)")
    return None


def block_jackknife(data: list[FitData], masks: list[np.ndarray], command_delay: int,
                    x: np.ndarray, n_modes: int, n_blocks: int = 8) -> np.ndarray:
    """Delete-one-block jackknife covariance of all coordinates of the staged fit.

    Without each of ``n_blocks`` contiguous blocks (of every recording) the drive and then
    the modes are refitted, starting from the estimate ``x`` (a few solver steps suffice).
    """
    nd = len(x) - 3 * n_modes - 2  # drive coordinates: 4, or 5 for a second-order loop
    modes = modes_from(x[nd:nd + 3 * n_modes])
    latency, offset = x[nd + 3 * n_modes], x[nd + 1 + 3 * n_modes]
    refits = []
    for b in range(n_blocks):
        kept = []
        for d, mask in zip(data, masks, strict=True):
            n = len(d.time_s)
            drop = np.zeros(n, dtype=bool)
            drop[b * n // n_blocks:(b + 1) * n // n_blocks] = True
            kept.append(mask & ~drop)
        problem = Problem(data, kept, command_delay=command_delay)
        tr, _ = fit_translator(problem, DriveEstimate.from_coords(x[:nd]), max_nfev=4)
        modes_b, latency_b, offset_b, _ = fit_modes(problem, modes, latency, offset,
                                                    problem.motion(tr), max_nfev=6)
        refits.append(np.concatenate([tr.coords(), mode_coords(modes_b),
                                      [latency_b, offset_b]]))
    return jackknife_cov(np.array(refits))


def fit_greybox(data: list[FitData], train_masks: list[np.ndarray] | None = None,
                n_modes: int | str = "auto", start: str = "spectral",
                nominal: tuple[DriveEstimate, list[Mode], float] | None = None,
                loop_order: int | str = "auto") -> GreyBoxFit:
    """Identify the plant from recordings.

    :param data: validated recordings (same PLC cycle).
    :param train_masks: per recording, True where a sample may be used (default: all).
    :param n_modes: number of modes, or ``"auto"`` (1…3 by BIC).
    :param start: ``"spectral"`` (ARX + spectral peaks, no guess needed) or ``"nominal"`` (start
        every stage from ``nominal``, the stock alternative the benchmark compares against).
    :param nominal: (drive, modes, latency) start for ``start="nominal"``.
    :param loop_order: velocity-loop order, 1, 2 or ``"auto"`` (:func:`fit_loop_order`).
    :raises InputError: no resonance is visible, or fewer than ``n_modes``.
    """
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    timings: dict[str, float] = {}
    masks = train_masks or [np.ones(len(d.time_s), dtype=bool) for d in data]
    if start == "spectral":
        arx = spectral.translator_arx(data)
        guess = DriveEstimate(arx.tau_v_s, arx.accel_limit_mm_s2, arx.coulomb_mm_s2,
                           arx.viscous_1_s)
        delay = arx.command_delay_cycles
    else:
        if nominal is None:
            raise ValueError("start='nominal' needs nominal=(translator, modes, latency)")
        guess, delay, arx = nominal[0], 0, None
    if start == "spectral" and max(d.sample_step_cycles for d in data) > 1:
        # Sampled once per control step: the delay from a read to the PLC applying the new
        # command (a few PLC cycles over ADS) is chosen by the drive's simulation error.
        trials = []
        for trial in SPARSE_COMMAND_DELAYS:
            candidate = Problem(data, masks, command_delay=trial)
            tr_trial, info = fit_translator(candidate, guess, max_nfev=12)
            trials.append((info["cost"], trial, tr_trial))
        _, delay, guess = min(trials, key=lambda t: t[0])
    problem = Problem(data, masks, command_delay=delay)
    translator, stage1 = fit_translator(problem, guess)
    if start == "spectral":
        translator, second_delay, loop = fit_loop_order(data, masks, delay, translator, stage1,
                                                        loop_order)
        if second_delay != delay:
            delay = second_delay
            problem = Problem(data, masks, command_delay=delay)
    else:
        loop = {"chosen": 2 if guess.second_order else 1, "requested": "nominal"}
    timings["drive_s"] = time.perf_counter() - t_start
    v_full = problem.motion(translator)
    sigma_v = float(np.std(problem.velocity_residual(v_full)))

    # Stage 2: candidate numbers of modes.
    t2 = time.perf_counter()
    if start == "spectral":
        # One recording suffices for a start: the one whose deflection is sampled fastest,
        # which sees the most modes (spectral.observable_band); the first of equals.
        d = data[int(np.argmax([-d_.frame_period_s for d_ in data]))]
        f, g, coh = spectral.frequency_response(d, v_full.velocity_mm_s[: len(d.time_s)]
                                                if len(data) == 1 else None)
        peaks = spectral.mode_peaks(f, g, coh, MAX_AUTO_MODES, fs_hz=1.0 / d.frame_period_s)
        peaks = spectral.require_peaks(peaks, d.name)
        candidates = ([int(n_modes)] if n_modes != "auto" else
                      list(range(1, min(MAX_AUTO_MODES, len(peaks)) + 1)))
        if candidates[-1] > len(peaks):
            raise InputError(f"{data[0].name}: {n_modes} modes asked for but only {len(peaks)} "
                             f"resonance(s) are visible in the deflection spectrum; use "
                             f"--modes auto or {NEEDED}")
    else:
        candidates = [len(nominal[1]) if n_modes == "auto" else int(n_modes)]
    results = {}
    for m in candidates:
        if start == "spectral":
            init = sorted((Mode(p.freq_hz, p.damping, p.gain) for p in peaks[:m]),
                          key=lambda mode: mode.freq_hz)
            latency, gains, offset = latency_grid_search(problem, init, v_full)
            init = [Mode(md.freq_hz, md.damping, float(g)) for md, g in
                    zip(init, gains, strict=True)]
        else:
            init = list(nominal[1])[:m] + [Mode(20.0 * (i + 1), 0.05, 0.1)
                                           for i in range(m - len(nominal[1]))]
            latency, offset = nominal[2], 0.0
        modes, latency, offset, sol = fit_modes(problem, init, latency, offset, v_full)
        n = len(sol.fun)
        rss = float(np.sum(sol.fun**2))
        bic = n * np.log(rss / n) + (3 * m + 2) * np.log(n)
        rejected = reject_candidate(modes, init, rss, results.get(m - 1, {}).get("rss"))
        results[m] = {"modes": modes, "latency": latency, "offset": offset, "rss": rss,
                      "bic": float(bic) if rejected is None else float("inf"),
                      "nfev": int(sol.nfev), "rejected": rejected}
        if m - 1 in results and results[m]["bic"] >= results[m - 1]["bic"]:
            break  # one more mode did not pay for its parameters; more will not either
    chosen = min(results, key=lambda m: (results[m]["bic"], m))
    best = results[chosen]
    timings["modes_s"] = time.perf_counter() - t2

    # Stage 3: joint refinement with noise-weighted residuals.
    t3 = time.perf_counter()
    sigma_y = float(np.sqrt(best["rss"] / max(problem.n_frames, 1)))
    w_v = 1.0 / max(sigma_v, 1e-6)
    w_y = 1.0 / max(sigma_y, 1e-9)
    m = chosen
    n_v = problem.n_velocity

    nd = len(translator.coords())

    def unpack(x: np.ndarray) -> tuple[DriveEstimate, list[Mode], float, float]:
        return DriveEstimate.from_coords(x[:nd]), modes_from(x[nd:nd + 3 * m]), \
            x[nd + 3 * m], x[nd + 1 + 3 * m]

    def residual(x: np.ndarray) -> np.ndarray:
        full = problem.motion(DriveEstimate.from_coords(x[:nd]))
        return np.concatenate([w_v * problem.velocity_residual(full),
                               w_y * deflection_terms(problem, x[nd:], full, jac=False)[0]])

    def jacobian(x: np.ndarray) -> np.ndarray:
        # Block structure: the velocity residual does not depend on the mode coordinates;
        # only the drive columns need whole re-simulations (finite differences).
        full = problem.motion(DriveEstimate.from_coords(x[:nd]))
        r_y, j_yy = deflection_terms(problem, x[nd:], full)
        out = np.zeros((n_v + len(r_y), len(x)))
        out[n_v:, nd:] = w_y * j_yy
        out[:, :nd] = central_jacobian(lambda xd: residual(np.concatenate([xd, x[nd:]])),
                                       x[:nd], drive_steps(x[:nd]))
        return out

    x0 = np.concatenate([translator.coords(), mode_coords(best["modes"]),
                         [best["latency"], best["offset"]]])
    lo, hi = mode_bounds(m, problem.dt_s, min(d.frame_period_s for d in data))
    bounds = ([-np.inf] * nd + lo + [-0.05, -np.inf], [np.inf] * nd + hi + [0.5, np.inf])
    x0 = np.clip(x0, np.array(bounds[0]) + 1e-9, np.array(bounds[1]) - 1e-9)
    sol = scipy.optimize.least_squares(residual, x0, jac=jacobian, method="trf", x_scale="jac",
                                       bounds=bounds, xtol=1e-10, ftol=1e-10, max_nfev=30)
    timings["joint_s"] = time.perf_counter() - t3
    jac, res = sol.jac, sol.fun
    jac = jac.toarray() if hasattr(jac, "toarray") else np.asarray(jac)
    cov = sandwich_covariance([(jac[:n_v], res[:n_v], None), (jac[n_v:], res[n_v:], None)])
    tr, modes, latency, offset = unpack(sol.x)
    full = problem.motion(tr)
    sigma_v = float(np.std(problem.velocity_residual(full)))
    r_y, j_y = deflection_terms(problem, sol.x[nd:], full)
    sigma_y = float(np.std(r_y))
    # The latency column is minus the modelled deflection rate at each frame.
    noise_y, jitter_s = split_noise(r_y, -j_y[:, 3 * m])
    # Report modes lowest frequency first (the coordinates follow the same order).
    order = np.argsort([md.freq_hz for md in modes])
    perm = np.concatenate([np.arange(nd)] + [nd + 3 * i + np.arange(3) for i in order]
                          + [np.array([nd + 3 * m, nd + 1 + 3 * m])])
    names = list(tr.coord_names) + [f"modes[{i}].{c}" for i in range(m) for c in MODE_COORDS] \
        + list(SENSOR_COORDS)
    t4 = time.perf_counter()
    # The drive's cost is not smooth (regime switches), so the Jacobian alone understates
    # the spread; the jackknife's covariance is used where it is larger.
    jk_cov = block_jackknife(data, masks, delay, sol.x, m)
    cov = add_block_uncertainty(cov, jac, np.arange(len(sol.x)), jk_cov)
    timings["jackknife_s"] = time.perf_counter() - t4
    timings["total_s"] = time.perf_counter() - t_start
    # CPU time of this process: the one-core cost, independent of other load on the machine.
    timings["cpu_s"] = time.process_time() - cpu_start
    return GreyBoxFit(
        translator=tr, modes=[modes[i] for i in order], latency_s=float(latency),
        offset_mm=float(offset), coords=sol.x[perm], cov=cov[np.ix_(perm, perm)], names=names,
        sigma_velocity_mm_s=sigma_v, sigma_deflection_mm=sigma_y, sensor_noise_mm=noise_y,
        timing_jitter_s=jitter_s, command_delay_cycles=delay,
        selection={"chosen": chosen, "requested": n_modes,
                   "bic": {str(k): v["bic"] for k, v in results.items()},
                   "rejected": {str(k): v["rejected"] for k, v in results.items()
                                if v["rejected"]},
                   "nfev": {str(k): v["nfev"] for k, v in results.items()},
                   "loop_order": loop},
        initial={"translator": None if arx is None else arx.__dict__,
                 "peaks": [] if start != "spectral" else [p.__dict__ for p in peaks]},
        stats={"nfev_drive": stage1["nfev"], "nfev_joint": int(sol.nfev), **timings})


def split_noise(residual_mm: np.ndarray, rate_mm_s: np.ndarray, calm_fraction: float = 0.2
                ) -> tuple[float, float]:
    """Split a deflection residual into sensor noise and time-stamp jitter.

    A frame stamped ``δ`` off its true time is off by ``ẏ·δ``; so with noise ``σ_n`` and stamp
    jitter ``σ_t`` (both independent of the signal), ``E[r²] = σ_n² + σ_t² ẏ²``. ``σ_n`` is
    the robust spread (1.4826 × MAD: tracking glitches are drops, not noise) of the residual
    at the calmest ``calm_fraction`` of the frames (smallest ``|ẏ|``), ``σ_t`` the slope of the
    rest of ``r²`` against ``ẏ²``. A sensor symbol read once per control step, for example,
    shows a frame 0…1 frame period old: σ_t ≈ period/√12, which is not noise (at rest the
    reading is as good as the sensor), and the goal test of the env would never pass with it.

    :param residual_mm: (F,) deflection residual at the frames.
    :param rate_mm_s: (F,) modelled deflection rate at the frames.
    :returns: ``σ_n`` (mm) and ``σ_t`` (s), each ≥ 0.
    """
    residual_mm, rate_mm_s = np.asarray(residual_mm), np.abs(np.asarray(rate_mm_s))
    if len(residual_mm) < 20:
        return float(np.std(residual_mm)), 0.0
    calm = rate_mm_s <= np.quantile(rate_mm_s, calm_fraction)
    r = residual_mm[calm]
    spread2 = float(1.4826 * np.median(np.abs(r - np.median(r)))) ** 2
    x = rate_mm_s**2
    noise2, slope = spread2, 0.0
    for _ in range(3):  # the calm frames still carry a little jitter: take it out
        slope = max(float(np.sum(x * (residual_mm**2 - noise2))
                          / max(float(np.sum(x * x)), 1e-300)), 0.0)
        noise2 = max(spread2 - slope * float(np.mean(x[calm])), 0.0)
    return float(np.sqrt(noise2)), float(np.sqrt(slope))


def blocks(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs ``[start, stop)`` of True in a boolean mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(),
                    strict=True))


@dataclass
class Simulation:
    """The grey-box model's simulated response on one recording's evaluation blocks."""

    velocity_mm_s: np.ndarray
    """(N,) simulated velocity (free run from each block's first measured velocity)."""
    deflection_mm: np.ndarray
    """(F,) simulated deflection at the recording's frames."""
    axis_mask: np.ndarray
    """(N,) measured samples inside the evaluation blocks."""
    frame_mask: np.ndarray
    """(F,) frames inside the evaluation blocks."""


def simulate(fit: GreyBoxFit, data: FitData, mask: np.ndarray) -> Simulation:
    """Simulate the fitted model on the blocks where ``mask`` is True.

    In each block the velocity runs free from the block's first measured velocity, driven
    only by the command; the deflection is the modes' response to the simulated motion of the
    whole recording (so the modes enter a block with the state the model gives them).
    """
    problem = Problem([data], [np.ones(len(data.time_s), dtype=bool)],
                      command_delay=fit.command_delay_cycles, skip_s=0.0)
    v = problem.motion(fit.translator).velocity_mm_s.copy()
    runs = blocks(mask)
    measured = data.measured_mask
    if runs:
        # Each block runs free from the last measured velocity at or before its start.
        where = np.flatnonzero(measured)
        first = [int(where[max(np.searchsorted(where, start, side="right") - 1, 0)])
                 for start, _ in runs]
        length = max(stop - f for f, (_, stop) in zip(first, runs, strict=True))
        idx = np.clip(np.array(first)[:, None] + np.arange(length)[None, :], 0, len(v) - 1)
        sim = simulate_velocity(fit.translator, problem.v_meas[idx[:, 0]],
                                problem.command[idx[:, :-1]], problem.dt_s)
        for row, ((start, stop), f) in enumerate(zip(runs, first, strict=True)):
            v[start:stop] = sim[row, start - f:stop - f]
    motion = motion_of(fit.translator, v, problem.command)
    y = problem.deflection_predictions(fit.modes, fit.latency_s, fit.offset_mm, motion)[0]
    k = np.clip(np.round((data.frame_time_s - data.time_s[0]) / problem.dt_s).astype(int), 0,
                len(data.time_s) - 1)
    # Velocity is compared only where it was measured.
    return Simulation(v, y, mask & measured, mask[k])
