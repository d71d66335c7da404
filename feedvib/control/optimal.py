"""The model-based time-optimal move: a linear program over the exactly discretised plant.

Find the fewest control steps N and commands ``u₀…u_{N−1}`` (held for a step each, within
the velocity limit) that take the model from rest at 0 to rest at the distance ``d``: position
``d``, velocity 0 and every mode state 0, i.e. no residual vibration at all.

Keeping the model linear. The drive saturates its acceleration whenever
``|u − v| > a_max·τ`` at a PLC cycle's start (see :mod:`feedvib.rig.plant`); the LP forbids
that at every cycle, so the lag regime's exact zero-order-hold model is the whole truth. The
Coulomb friction ``coulomb·sign(u)`` is made a known input by restricting the commands to the
move's direction (``u ≥ ε > 0`` while the move lasts, 0 after it): the friction is then the
constant ``coulomb`` for N steps and 0 afterwards, matching the plant exactly.

For a given N every state is affine in ``u``: with the one-cycle transition ``Φ, Γ`` of the
lag regime and its tabulated powers, the state at cycle j of step k is
``Φʲ s_k + Γⱼ [u_k, f]`` and ``s_{k+1} = Φᴷ s_k + Γ_K [u_k, f]``. Feasibility in N is
monotone in practice, so the smallest feasible N is found by doubling then bisection on
feasibility LPs (HiGHS via ``scipy.optimize.linprog``); the final LP at that N picks, among
the fastest moves, the one with the least peak |deflection|. The solution is then replayed on
:class:`~feedvib.rig.plant.BatchPlant` (the simulator, with its regime switching) as a check.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse

from feedvib.config import RigConfig
from feedvib.control.moves import model_params, model_plant, simulate_commands
from feedvib.errors import ConfigError
from feedvib.rig.plant import (
    OUT_DEFLECTION,
    OUT_VELOCITY,
    PlantBatchParams,
    continuous_model,
    discretize,
    output_matrix,
    power_tables,
)

MIN_COMMAND_FRACTION = 1e-6
"""Smallest command during the move as a fraction of the limit (keeps sign(u) = +1)."""
SATURATION_MARGIN = 1e-6
"""Relative margin below a_max·τ, so that round-off never tips a cycle into saturation."""
DEFLECTION_SAMPLE_CYCLES = 5
"""PLC cycles between the deflection samples whose peak the final LP minimises."""


@dataclass(frozen=True)
class OptimalMove:
    """A solved move and what the model predicts for it."""

    commands_mm_s: np.ndarray
    """(N,) velocity commands, one per control step (signed)."""
    states: np.ndarray
    """(N+1, n) predicted model states ``[x, v, q₁, q̇₁, …]`` at the step boundaries."""
    deflection_mm: np.ndarray
    """(N·K+1,) predicted deflection at every PLC cycle."""
    distance_mm: float
    """The signed distance, mm."""
    step_s: float
    """Control step, s."""
    peak_deflection_mm: float
    """Largest predicted |deflection| during the move, mm."""
    verify_error: float
    """Largest |final state − rest at the target| when replayed on the simulator (mm, mm/s)."""
    solve_time_s: float
    """Wall time spent in the LPs, s."""

    @property
    def n_steps(self) -> int:
        return int(self.commands_mm_s.shape[0])

    @property
    def duration_s(self) -> float:
        """Time until the model is at rest at the target, s."""
        return self.n_steps * self.step_s


class OptimalPlanner:
    """Solves time-optimal moves on one model; caches solutions per distance.

    :param config: the rig (velocity limit, timing, nominal model).
    :param params: model parameters (one rig) instead of the rig's nominal ones, e.g. the
        TRUE plant to get the physical limit of a move.
    """

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None) -> None:
        self.config = config
        self.params = params if params is not None else model_params(config)
        if self.params.batch_size != 1:
            raise ConfigError("the optimal planner needs the parameters of exactly one rig")
        self.step_s = config.timing.control_step_s
        self.cycles = config.timing.cycles_per_step
        self.velocity_mm_s = config.limits.velocity_mm_s
        self.coulomb_mm_s2 = float(self.params.coulomb_mm_s2[0])
        self.accel_band_mm_s = float(self.params.accel_limit_mm_s2[0] * self.params.tau_v_s[0])
        phi, gamma = discretize(*continuous_model(self.params, saturated=False),
                                config.timing.plc_cycle_s)
        phis, gammas = power_tables(phi, gamma, self.cycles)
        self._phis, self._gammas = phis[0], gammas[0]  # (K+1, n, n), (K+1, n, 2)
        self._c = output_matrix(self.params.n_modes)
        self._cache: dict[float, OptimalMove] = {}

    # --- the LP -------------------------------------------------------------------------

    def _affine(self, n_steps: int) -> tuple[np.ndarray, ...]:
        """States as affine functions of the (scaled) commands ``x = u / v_max``.

        :returns: ``P`` (N+1, n, N) and ``c`` (N+1, n) with ``s_k = P_k x + c_k`` at step
            boundaries, and the velocity/deflection at every cycle start of every step as
            ``(Av, bv)``, ``(Ay, by)`` of shapes (N, K, N), (N, K).
        """
        n = self._phis.shape[1]
        k_cyc = self.cycles
        vmax, f = self.velocity_mm_s, self.coulomb_mm_s2
        phi_k, gam_k = self._phis[k_cyc], self._gammas[k_cyc]
        p = np.zeros((n_steps + 1, n, n_steps))
        c = np.zeros((n_steps + 1, n))
        for k in range(n_steps):
            p[k + 1] = phi_k @ p[k]
            p[k + 1, :, k] += gam_k[:, 0] * vmax
            c[k + 1] = phi_k @ c[k] + gam_k[:, 1] * f
        rows = self._c[[OUT_VELOCITY, OUT_DEFLECTION]]  # (2, n)
        out_phi = np.einsum("on,jnm->jom", rows, self._phis[:k_cyc])  # (K, 2, n)
        out_gam = np.einsum("on,jnm->jom", rows, self._gammas[:k_cyc])  # (K, 2, 2)
        a = np.einsum("jon,knm->okjm", out_phi, p[:-1])  # (2, N, K, N)
        idx = np.arange(n_steps)
        a[:, idx, :, idx] += (out_gam[:, :, 0] * vmax).T[None, :, :]
        b = np.einsum("jon,kn->okj", out_phi, c[:-1]) + (out_gam[:, :, 1] * f).T[:, None, :]
        return p, c, a[0], b[0], a[1], b[1]

    def _solve(self, distance_mm: float, n_steps: int, objective: bool
               ) -> np.ndarray | None:
        """Scaled commands for a positive distance in ``n_steps``, or None if infeasible."""
        p, c, av, bv, ay, by = self._affine(n_steps)
        n = p.shape[1]
        band = self.accel_band_mm_s * (1.0 - SATURATION_MARGIN)
        vmax = self.velocity_mm_s
        # u_k − v_{k,j} ≤ band and v_{k,j} − u_k ≤ band, per step k and cycle j.
        # In the lag regime |u − v| decays within a step (up to the friction offset
        # (c·v + f)·τ < 1 mm/s ≪ a_max·τ), so the first and last cycle bound all of them;
        # the replay on the simulator in _predict checks every cycle.
        check = [0, self.cycles - 1]
        av, bv = av[:, check], bv[:, check]
        eye = np.zeros((n_steps, len(check), n_steps))
        eye[np.arange(n_steps), :, np.arange(n_steps)] = vmax
        lag = (eye - av).reshape(-1, n_steps)
        lag_b = bv.reshape(-1)
        a_ub = np.vstack([lag, -lag])
        b_ub = np.concatenate([band + lag_b, band - lag_b])
        a_eq = p[-1]
        target = np.zeros(n)
        target[0] = distance_mm
        b_eq = target - c[-1]
        # Row scaling: velocities and mode rates to about the size of positions.
        scale = np.ones(n)
        scale[1] = self.step_s
        omega = 2 * np.pi * self.params.freq_hz[0]
        scale[3::2] = 1.0 / omega
        a_eq, b_eq = a_eq * scale[:, None], b_eq * scale
        bounds = [(MIN_COMMAND_FRACTION, 1.0)] * n_steps
        cost = np.zeros(n_steps)
        if objective:
            # Extra variable t ≥ |y| at every cycle: minimise the peak deflection.
            # Sampled every DEFLECTION_SAMPLE_CYCLES cycles (the peak of a ≤ 30 Hz mode is
            # then within 1 − cos(π·30·0.005) ≈ 1 % of the sampled one).
            every = slice(0, None, DEFLECTION_SAMPLE_CYCLES)
            y = ay[:, every].reshape(-1, n_steps)
            yb = by[:, every].reshape(-1)
            col = -np.ones((y.shape[0], 1))
            a_ub = np.vstack([np.hstack([a_ub, np.zeros((a_ub.shape[0], 1))]),
                              np.hstack([y, col]), np.hstack([-y, col])])
            b_ub = np.concatenate([b_ub, -yb, yb])
            a_eq = np.hstack([a_eq, np.zeros((n, 1))])
            bounds.append((0.0, None))
            cost = np.concatenate([cost, [1.0]])
        result = scipy.optimize.linprog(
            cost, A_ub=scipy.sparse.csr_matrix(a_ub), b_ub=b_ub,
            A_eq=scipy.sparse.csr_matrix(a_eq), b_eq=b_eq, bounds=bounds,
            # The interior-point solver is 3–5× faster than simplex on these dense LPs.
            method="highs-ipm")
        if result.status != 0:
            return None
        return np.asarray(result.x[:n_steps])

    # --- the search ---------------------------------------------------------------------

    def solve(self, distance_mm: float) -> OptimalMove:
        """The time-optimal rest-to-rest move over ``distance_mm`` (signed) on the model.

        :raises ConfigError: the distance is not finite, or no move within 4× the unshaped
            duration exists (which would mean a broken model).
        """
        if not math.isfinite(distance_mm):
            raise ConfigError(f"move distance must be finite, got {distance_mm}")
        key = round(float(distance_mm), 9)
        if key in self._cache:
            return self._cache[key]
        started = time.perf_counter()
        d = abs(distance_mm)
        if d == 0:
            x = np.zeros(0)
        else:
            x = self._search(d)
        sign = 1.0 if distance_mm >= 0 else -1.0
        commands = sign * x * self.velocity_mm_s
        move = self._predict(commands, float(distance_mm), time.perf_counter() - started)
        self._cache[key] = move
        return move

    def _search(self, d: float) -> np.ndarray:
        # Start near the usual answer (the distance at full speed plus the ramps' cost) and
        # walk: down while feasible, or up until feasible. Feasibility is monotone in N.
        at_speed = d / (self.velocity_mm_s * self.step_s)
        ramp = 2.0 * self.velocity_mm_s / (0.9 * self.accel_band_mm_s) / 2.0
        guess = max(1, math.ceil(at_speed + min(ramp, at_speed)))
        limit = 4 * guess + 40
        n = guess
        if self._solve(d, n, objective=False) is not None:
            while n > 1 and self._solve(d, n - 1, objective=False) is not None:
                n -= 1
        else:
            n += 1
            while self._solve(d, n, objective=False) is None:
                n += 1
                if n > limit:
                    raise ConfigError(f"no vibration-free move of {d} mm found within {limit} "
                                      "control steps; check the rig's model")
        x = self._solve(d, n, objective=True)
        if x is None:  # the same polytope as the feasibility LP; HiGHS tolerances only
            x = self._solve(d, n, objective=False)
        assert x is not None
        return x

    def _predict(self, commands: np.ndarray, distance_mm: float, solve_time_s: float
                 ) -> OptimalMove:
        plant = model_plant(self.config, self.params)
        states = simulate_commands(plant, commands, tail_steps=0)[0]
        target = np.zeros(states.shape[1])
        target[0] = distance_mm
        verify = float(np.max(np.abs(states[-1] - target))) if len(commands) else 0.0
        # Deflection at every PLC cycle, for the peak and for plots.
        plant.reset(0.0)
        deflection = [np.zeros(1)]
        cycles = np.arange(1, self.cycles + 1)
        for cmd in commands:
            out = plant.step(np.array([cmd]), cycles)
            deflection.append(out[0, :, OUT_DEFLECTION])
        deflection_mm = np.concatenate(deflection)
        return OptimalMove(
            commands_mm_s=commands, states=states, deflection_mm=deflection_mm,
            distance_mm=distance_mm, step_s=self.step_s,
            peak_deflection_mm=float(np.max(np.abs(deflection_mm))),
            verify_error=verify, solve_time_s=solve_time_s)


def optimal_move(config: RigConfig, distance_mm: float,
                 params: PlantBatchParams | None = None) -> OptimalMove:
    """Solve one time-optimal move (no caching across calls; use :class:`OptimalPlanner`)."""
    return OptimalPlanner(config, params).solve(distance_mm)
