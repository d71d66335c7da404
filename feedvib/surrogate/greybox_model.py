"""The grey-box plant model: the docs/design.md §3 plant, cycle by cycle, in fit-friendly form.

What :mod:`feedvib.surrogate.greybox` identifies from recordings and simulates on them:

* drive: ``v̇ = (u − v)/τ − c·v − f·sign(u)`` (lag regime) or ``v̇ = ±a_max − c·v − f·sign(u)``
  when ``|u − v| > a_max·τ`` at the cycle's start (saturated regime), both integrated exactly
  over the PLC cycle (:func:`simulate_velocity`, vectorised over runs); with a second-order
  velocity loop (``tau_accel_s`` > 0) that demand, less the friction, reaches the
  acceleration through a lag, ``ȧ = (demand − f·sign(u) − a)/τ_a``, ``v̇ = a − c·v``;
* modes: ``q̈ᵢ + 2ζᵢωᵢq̇ᵢ + ωᵢ²qᵢ = −γᵢ v̇``, deflection ``y = Σ qᵢ``
  (:func:`deflection_grid`: every mode an exact linear filter of the cycle's velocity change),
  read between samples by cubic interpolation (:func:`sample_at`).

The same structure as :mod:`feedvib.plant.dynamics`, written so that one residual evaluation of
the fit is a few numpy calls; no fitting here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

#: Names of the fit coordinates of the drive (:meth:`DriveEstimate.coords`; log where the
#: parameter is positive).
TRANSLATOR_COORDS = ("log_tau_v_s", "log_accel_limit_mm_s2", "coulomb_mm_s2", "viscous_1_s")
#: The same for a second-order velocity loop: one more, the acceleration lag.
SECOND_ORDER_COORDS = (*TRANSLATOR_COORDS, "log_tau_accel_s")
#: Names of the fit coordinates of one mode.
MODE_COORDS = ("log_freq_hz", "log_damping", "gain")


@dataclass(frozen=True)
class DriveEstimate:
    """The drive parameters the identification estimates, in natural units (the subset of
    :class:`feedvib.config.AxisParams` that a recording determines)."""

    tau_v_s: float
    accel_limit_mm_s2: float
    coulomb_mm_s2: float
    viscous_1_s: float
    tau_accel_s: float = 0.0
    """0 for a first-order velocity loop."""

    @property
    def second_order(self) -> bool:
        return self.tau_accel_s > 0

    @property
    def coord_names(self) -> tuple[str, ...]:
        return SECOND_ORDER_COORDS if self.second_order else TRANSLATOR_COORDS

    def coords(self) -> np.ndarray:
        """Fit coordinates: four, five for a second-order loop (see :attr:`coord_names`)."""
        x = [np.log(self.tau_v_s), np.log(self.accel_limit_mm_s2), self.coulomb_mm_s2,
             self.viscous_1_s]
        return np.array(x + [np.log(self.tau_accel_s)] if self.second_order else x)

    @classmethod
    def from_coords(cls, x: np.ndarray) -> DriveEstimate:
        # A lag far below a cycle is numerically a first-order loop; kept off 0 so that the
        # fit's steps never leave the second-order model.
        lag = max(float(np.exp(x[4])), 1e-5) if len(x) > 4 else 0.0
        return cls(float(np.exp(x[0])), float(np.exp(x[1])), float(x[2]), float(x[3]), lag)


@dataclass(frozen=True)
class Mode:
    """One vibration mode in natural units."""

    freq_hz: float
    damping: float
    gain: float


def simulate_velocity(tr: DriveEstimate, v0_mm_s: np.ndarray, command_mm_s: np.ndarray,
                      dt_s: float) -> np.ndarray:
    """Velocity of ``S`` independent runs of the drive, cycle by cycle, vectorised over runs.

    :param v0_mm_s: (S,) initial velocities.
    :param command_mm_s: (S, L) command held over each cycle.
    :returns: (S, L+1) velocity at the start of every cycle and after the last.
    """
    if tr.second_order:
        return _simulate_second_order(tr, v0_mm_s, command_mm_s, dt_s)
    runs, steps = command_mm_s.shape
    alpha_lag = -1.0 / tr.tau_v_s - tr.viscous_1_s
    e_lag = np.exp(alpha_lag * dt_s)
    g_lag = np.expm1(alpha_lag * dt_s) / alpha_lag
    if abs(tr.viscous_1_s) > 1e-12:
        e_sat = np.exp(-tr.viscous_1_s * dt_s)
        g_sat = np.expm1(-tr.viscous_1_s * dt_s) / -tr.viscous_1_s
    else:
        e_sat, g_sat = 1.0, dt_s
    friction = _friction(tr, command_mm_s)
    # Input terms of both regimes for every cycle, computed at once; the loop only decides
    # the regime, which depends on the velocity reached.
    w_lag = (command_mm_s / tr.tau_v_s - friction) * g_lag
    w_sat_pos = (tr.accel_limit_mm_s2 - friction) * g_sat
    w_sat_neg = (-tr.accel_limit_mm_s2 - friction) * g_sat
    band = tr.accel_limit_mm_s2 * tr.tau_v_s
    out = np.empty((runs, steps + 1))
    v = np.asarray(v0_mm_s, dtype=np.float64).copy()
    out[:, 0] = v
    for k in range(steps):
        error = command_mm_s[:, k] - v
        v_lag = e_lag * v + w_lag[:, k]
        v_sat = e_sat * v + np.where(error > 0, w_sat_pos[:, k], w_sat_neg[:, k])
        v = np.where(np.abs(error) > band, v_sat, v_lag)
        out[:, k + 1] = v
    return out


def _friction(tr: DriveEstimate, command_mm_s: np.ndarray) -> np.ndarray:
    # As in the plant: friction opposes the commanded direction but never exceeds |u|/τ, so
    # a command too small to overcome it leaves the axis standing.
    friction = np.sign(command_mm_s) * np.minimum(abs(tr.coulomb_mm_s2),
                                                  np.abs(command_mm_s) / tr.tau_v_s)
    return friction * np.sign(tr.coulomb_mm_s2)


def _simulate_second_order(tr: DriveEstimate, v0_mm_s: np.ndarray, command_mm_s: np.ndarray,
                           dt_s: float) -> np.ndarray:
    """:func:`simulate_velocity` for a second-order loop: state (v, a) from a = 0, the same
    regimes."""
    runs, steps = command_mm_s.shape
    tau, tau_a, c = tr.tau_v_s, tr.tau_accel_s, tr.viscous_1_s
    transitions = []
    for a_va, a_aa, b_a in ((-1.0 / (tau * tau_a), -1.0 / tau_a, 1.0 / (tau * tau_a)),
                            (0.0, -1.0 / tau_a, 1.0 / tau_a)):
        # [v, a, u0, f]: v̇ = a − c·v, ȧ = a_va·v + a_aa·a + b_a·u0 − f/τ_a (friction lowers
        # the loop's demand, as in the plant).
        aug = np.array([[-c, 1.0, 0.0, 0.0], [a_va, a_aa, b_a, -1.0 / tau_a], [0.0] * 4,
                        [0.0] * 4])
        transitions.append(scipy.linalg.expm(aug * dt_s)[:2])
    (lag, sat) = transitions
    friction = _friction(tr, command_mm_s)
    band = tr.accel_limit_mm_s2 * tr.tau_v_s
    out = np.empty((runs, steps + 1))
    v = np.asarray(v0_mm_s, dtype=np.float64).copy()
    a = np.zeros(runs)
    out[:, 0] = v
    for k in range(steps):
        u, f = command_mm_s[:, k], friction[:, k]
        error = u - v
        saturated = np.abs(error) > band
        u0 = np.where(saturated, np.sign(error) * tr.accel_limit_mm_s2, u)
        m = np.where(saturated[:, None, None], sat, lag)  # (S, 2, 4)
        v, a = (m[:, 0, 0] * v + m[:, 0, 1] * a + m[:, 0, 2] * u0 + m[:, 0, 3] * f,
                m[:, 1, 0] * v + m[:, 1, 1] * a + m[:, 1, 2] * u0 + m[:, 1, 3] * f)
        out[:, k + 1] = v
    return out


@dataclass
class Motion:
    """The drive's simulated motion: what excites the modes, cycle by cycle."""

    velocity_mm_s: np.ndarray
    """(N,) velocity at every sample."""
    saturated: np.ndarray
    """(N,) True where cycle ``k`` (from sample k to k+1) runs acceleration-limited."""
    alpha_lag_1_s: float
    """Velocity pole of the lag regime, ``−1/τ − c``, 1/s."""
    alpha_sat_1_s: float
    """Velocity pole of the saturated regime, ``−c``, 1/s."""

    def part(self, start: int, stop: int) -> Motion:
        return Motion(self.velocity_mm_s[start:stop], self.saturated[start:stop],
                      self.alpha_lag_1_s, self.alpha_sat_1_s)


def motion_of(tr: DriveEstimate, velocity_mm_s: np.ndarray, command_mm_s: np.ndarray) -> Motion:
    """The :class:`Motion` of a velocity trace under the drive model ``tr``."""
    saturated = np.abs(command_mm_s - velocity_mm_s) > tr.accel_limit_mm_s2 * tr.tau_v_s
    if tr.second_order:
        # The acceleration is a state: it changes little within a cycle, so the modes see
        # it as about constant there in both regimes (the within-cycle shape shifts the
        # response by a fraction of a cycle, which the latency absorbs).
        return Motion(velocity_mm_s, saturated, -tr.viscous_1_s, -tr.viscous_1_s)
    return Motion(velocity_mm_s, saturated, -1.0 / tr.tau_v_s - tr.viscous_1_s,
                  -tr.viscous_1_s)


def mode_filters(mode: Mode, dt_s: float, alphas: tuple[float, ...]
                 ) -> tuple[list[np.ndarray], np.ndarray]:
    """Exact discrete filters from a cycle's velocity change to the mode's deflection.

    Within a cycle the drive's velocity relaxes exponentially with pole ``α`` (one per
    regime), so its acceleration is ``Δv · α e^{αs} / (e^{α dt} − 1)``. The mode's state
    after the cycle is ``Φ x + Γ(α) Δv`` with ``Φ = e^{A dt}`` and
    ``Γ(α) = α/(e^{α dt} − 1) · (A − αI)⁻¹ (Φ − e^{α dt} I) B``, ``B = (0, −γ)``: no
    approximation, the same numbers as the plant's matrix exponential. Closed forms for ζ < 1.

    :returns: one numerator per ``α`` and the common denominator; the output at sample ``k``
        is ``q(t_k)``.
    """
    omega = 2.0 * np.pi * mode.freq_hz
    sigma = mode.damping * omega
    omega_d = omega * np.sqrt(1.0 - mode.damping**2)
    decay = np.exp(-sigma * dt_s)
    c, s = np.cos(omega_d * dt_s), np.sin(omega_d * dt_s)
    phi = decay * np.array([[c + sigma / omega_d * s, s / omega_d],
                            [-omega**2 / omega_d * s, c - sigma / omega_d * s]])
    a_mat = np.array([[0.0, 1.0], [-omega**2, -2.0 * sigma]])
    den = np.array([1.0, -(phi[0, 0] + phi[1, 1]), phi[0, 0] * phi[1, 1] - phi[0, 1] * phi[1, 0]])
    nums = []
    for alpha in alphas:
        m = a_mat - alpha * np.eye(2)
        weight = alpha / np.expm1(alpha * dt_s) if abs(alpha * dt_s) > 1e-12 else 1.0 / dt_s
        rhs = (phi - np.exp(alpha * dt_s) * np.eye(2)) @ np.array([0.0, -mode.gain])
        gamma = weight * np.linalg.solve(m, rhs)
        nums.append(np.array([0.0, gamma[0], phi[0, 1] * gamma[1] - phi[1, 1] * gamma[0]]))
    return nums, den


def deflection_grid(modes: list[Mode], motion: Motion, dt_s: float) -> np.ndarray:
    """Modelled deflection at every axis sample, from rest, driven by ``motion``."""
    dv = np.append(np.diff(motion.velocity_mm_s), 0.0)
    dv_sat = np.where(motion.saturated, dv, 0.0)
    dv_lag = dv - dv_sat
    y = np.zeros_like(dv)
    for mode in modes:
        (b_lag, b_sat), a = mode_filters(mode, dt_s, (motion.alpha_lag_1_s,
                                                      motion.alpha_sat_1_s))
        y += scipy.signal.lfilter(b_lag, a, dv_lag)
        if motion.saturated.any():
            y += scipy.signal.lfilter(b_sat, a, dv_sat)
    return y


def sample_at(values: np.ndarray, time_s: np.ndarray, query_s: np.ndarray) -> np.ndarray:
    """Values of a uniformly sampled signal at arbitrary times, by cubic Lagrange interpolation.

    Linear interpolation would shrink a ringing deflection between samples (by ``(ωΔt)²/8``,
    about a µm here, a bias on the mode gain); the 4-point cubic's error is ``O((ωΔt)⁴)``.
    Times outside the grid take the end values.

    :param values: (N,) or (N, M) samples at ``time_s`` (uniform).
    """
    dt = time_s[1] - time_s[0]
    n = len(time_s)
    pos = np.clip((query_s - time_s[0]) / dt, 0.0, n - 1.0)
    i = np.clip(np.floor(pos).astype(int), 1, n - 3)
    f = pos - i
    w = np.stack([-f * (f - 1) * (f - 2) / 6, (f + 1) * (f - 1) * (f - 2) / 2,
                  -(f + 1) * f * (f - 2) / 2, (f + 1) * f * (f - 1) / 6])
    if values.ndim == 1:
        return sum(w[k] * values[i - 1 + k] for k in range(4))
    return sum(w[k][:, None] * values[i - 1 + k] for k in range(4))
