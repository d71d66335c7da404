"""The linear model of a batch of rigs (docs/design.md §3): each regime's continuous state
space, its exact discretisation and tabulated powers, and the rows that read the outputs.

The translator is a velocity-controlled drive: its velocity follows the command like a
first-order lag with time constant ``tau_v_s``, except that its acceleration is limited to
``accel_limit_mm_s2``; viscous and Coulomb friction decelerate it. Each vibration mode of the
attachment is base-excited by the translator's acceleration::

    q̈ᵢ + 2ζᵢωᵢ q̇ᵢ + ωᵢ² qᵢ = −γᵢ ẍ,        y = Σ qᵢ

State per rig: ``[x, v, q₁, q̇₁, …, q_M, q̇_M]`` (mm, mm/s). In every PLC cycle the drive is in
one of two linear regimes:

=============  ============================================  =============================
regime         translator                                    when (at the cycle's start)
=============  ============================================  =============================
saturated      v̇ = ±a_max − c·v − f                          \\|v_cmd − v\\| > a_max·τ
lag            v̇ = (v_cmd − v)/τ − c·v − f                   otherwise
=============  ============================================  =============================

with ``f = sign(v_cmd)·min(coulomb, |v_cmd|/τ)`` (:func:`coulomb_deceleration`).

A second-order velocity loop (``tau_accel_s`` = τ_a > 0) adds the drive's acceleration ``a``
as the last state: the loop's demand (``(v_cmd − v)/τ`` or ±a_max, same switch, less ``f``) lags
by τ_a, ``ȧ = (demand − a)/τ_a``, ``v̇ = a − c·v``: ``1/(τ τ_a s² + τ s + 1)``; τ_a → 0 is first order.

Every function here is pure; :mod:`feedvib.plant.dynamics` steps the state with them.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from feedvib.plant.params import PlantBatchParams

#: Row indices into the outputs of :meth:`~feedvib.plant.dynamics.BatchPlant.step`.
OUT_POSITION, OUT_VELOCITY, OUT_DEFLECTION = 0, 1, 2


def state_size(n_modes: int, second_order: bool = False) -> int:
    """Length of a rig's state: position, velocity, two per mode, and the drive's
    acceleration for a second-order velocity loop."""
    return 2 + 2 * n_modes + int(second_order)


def mode_deflection(state: np.ndarray, n_modes: int) -> np.ndarray:
    """Deflection ``y = Σ qᵢ`` of states ``(..., n)``."""
    return state[..., 2:2 + 2 * n_modes:2].sum(axis=-1)


def continuous_model(params: PlantBatchParams, saturated: bool) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time matrices ``ṡ = A s + B u`` of one regime for every rig.

    Inputs ``u = [u₀, f]``: in the lag regime ``u₀`` is the velocity command (mm/s), in the
    saturated regime the drive's acceleration ±a_max (mm/s²); ``f`` is the Coulomb
    deceleration (mm/s²).

    :returns: ``A`` of shape (B, n, n) and ``B`` of shape (B, n, 2), n = :func:`state_size`.
    """
    batch, n_modes = params.batch_size, params.n_modes
    second_order = params.second_order
    n = state_size(n_modes, second_order)
    a = np.zeros((batch, n, n))
    b = np.zeros((batch, n, 2))
    a[:, 0, 1] = 1.0
    # The translator's acceleration v̇ as a row over [state; u0; f]: every mode is excited
    # by it.
    accel_row = np.zeros((batch, n + 2))
    accel_row[:, 1] = -params.viscous_1_s
    accel_row[:, n + 1] = -1.0
    if second_order:
        # Friction lowers the loop's demand, so that it is also what the acceleration
        # balances at standstill: at rest with the command 0 the acceleration is 0 too.
        drive = n - 1
        tau_a = params.tau_accel_s
        accel_row[:, drive] = 1.0
        accel_row[:, n + 1] = 0.0
        a[:, drive, drive] = -1.0 / tau_a
        b[:, drive, 1] = -1.0 / tau_a
        if saturated:
            b[:, drive, 0] = 1.0 / tau_a
        else:
            a[:, drive, 1] = -1.0 / (params.tau_v_s * tau_a)
            b[:, drive, 0] = 1.0 / (params.tau_v_s * tau_a)
    elif saturated:
        accel_row[:, n] = 1.0
    else:
        accel_row[:, 1] -= 1.0 / params.tau_v_s
        accel_row[:, n] = 1.0 / params.tau_v_s
    a[:, 1, :] += accel_row[:, :n]
    b[:, 1, :] += accel_row[:, n:]
    omega = 2.0 * np.pi * params.freq_hz
    for i in range(n_modes):
        r = 2 + 2 * i
        g = params.gain[:, i][:, None]
        a[:, r, r + 1] = 1.0
        a[:, r + 1, r] = -omega[:, i] ** 2
        a[:, r + 1, r + 1] = -2.0 * params.damping[:, i] * omega[:, i]
        # Base excitation by the translator's acceleration.
        a[:, r + 1, :] -= g * accel_row[:, :n]
        b[:, r + 1, :] -= g * accel_row[:, n:]
    return a, b


def discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of a batch of linear systems.

    :returns: ``Φ = e^{A dt}`` (B, n, n) and ``Γ = ∫₀^dt e^{Aτ} dτ B`` (B, n, m).
    """
    batch, n, _ = a.shape
    m = b.shape[2]
    aug = np.zeros((batch, n + m, n + m))
    aug[:, :n, :n] = a * dt_s
    aug[:, :n, n:] = b * dt_s
    e = scipy.linalg.expm(aug)
    return e[:, :n, :n], e[:, :n, n:]


def power_tables(phi: np.ndarray, gamma: np.ndarray, k_max: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``Φʲ`` and ``Γⱼ = Σ_{i<j} Φⁱ Γ`` for j = 0…k_max: the j-cycle transition of a held input.

    :returns: arrays of shape (B, k_max+1, n, n) and (B, k_max+1, n, m).
    """
    batch, n, _ = phi.shape
    m = gamma.shape[2]
    phis = np.empty((batch, k_max + 1, n, n))
    gammas = np.empty((batch, k_max + 1, n, m))
    phis[:, 0] = np.eye(n)
    gammas[:, 0] = 0.0
    for j in range(k_max):
        phis[:, j + 1] = phi @ phis[:, j]
        gammas[:, j + 1] = phi @ gammas[:, j] + gamma
    return phis, gammas


def output_matrix(n_modes: int, second_order: bool = False) -> np.ndarray:
    """Rows selecting position, velocity and deflection ``y = Σ qᵢ`` from the state, (3, n)."""
    c = np.zeros((3, state_size(n_modes, second_order)))
    c[OUT_POSITION, 0] = 1.0
    c[OUT_VELOCITY, 1] = 1.0
    c[OUT_DEFLECTION, 2:2 + 2 * n_modes:2] = 1.0
    return c


def coulomb_deceleration(velocity_cmd_mm_s: np.ndarray, coulomb_mm_s2: np.ndarray,
                         tau_v_s: np.ndarray) -> np.ndarray:
    """Coulomb friction as a deceleration against the commanded direction, mm/s².

    Its magnitude is ``coulomb``, except that it never exceeds ``|v_cmd|/τ``: a command too
    small to overcome friction leaves the axis standing (the steady-state velocity
    ``v_cmd − τ·f`` is then 0) instead of driving it backwards.
    """
    cmd = np.asarray(velocity_cmd_mm_s)
    return np.sign(cmd) * np.minimum(coulomb_mm_s2, np.abs(cmd) / tau_v_s)


def static_deflection_mm(params: PlantBatchParams, accel_mm_s2: np.ndarray) -> np.ndarray:
    """Deflection at rest under a constant acceleration: ``−Σ γᵢ a / ωᵢ²`` per rig."""
    omega = 2.0 * np.pi * params.freq_hz
    return -(params.gain / omega**2).sum(axis=1) * accel_mm_s2
