"""The model-based time-optimal move: linear programs over the exactly discretised plant.

Find the fewest control steps N and commands ``u₀…u_{N−1}`` (held for a step each, within
the velocity limit) that take the model from rest at 0 to rest at the distance ``d``: position
``d``, velocity 0 and every mode state 0, i.e. no residual vibration at all.

Keeping the model linear. In every PLC cycle the drive is either in its lag regime or
saturates its acceleration (``|u − v| > a_max·τ`` at the cycle's start, see
:mod:`feedvib.plant.model`); both regimes are linear. Given a *regime pattern* — for each step,
how many leading cycles saturate and in which direction — every state is an affine function
of the commands (tabulated powers of each regime's exact zero-order-hold transition), and the
pattern itself is a set of linear inequalities (``|u − v| ≤ a_max·τ`` in lag cycles,
``±(u − v) > a_max·τ`` in saturated ones). So for a fixed N and pattern, "reach rest at the
target" is a linear feasibility problem (HiGHS, :mod:`feedvib.control.lp`).

Friction. The plant's Coulomb friction is ``sign(u)·min(coulomb, |u|/τ)``. Commands are kept
beyond the stiction band ``coulomb·τ`` and in the move's direction, so the friction is the
known input ``+coulomb``; a forward command can then never stop the axis in finite time, so
the last step brakes with a small reverse command (friction ``−coulomb``) that ends exactly
at rest (a second-order loop: within a band of rest, see ``_solve``). After the move the
command is 0 and the axis stays put.

The search.

1. All-lag pattern (the drive never saturates, the brief's "linear lag model is exact"):
   gallop and bisect from a good guess to the smallest feasible N (feasibility is monotone
   in N); the guess uses the lengths already found for neighbouring distances.
2. Saturating patterns: the regime patterns of the MZV and ZV moves (which use the
   acceleration limit fully) seed LPs that keep the pattern and re-plan every command; lag
   steps are then dropped from the cruise while the LP stays feasible.

The shortest feasible pattern wins (``use_saturation=False`` keeps step 1 only); the final LP
at that pattern picks, among those moves, the one with the least peak |deflection|. The
solution is replayed on :class:`~feedvib.plant.dynamics.BatchPlant` (the simulator, with its own
regime switching) and the remaining error is reported as ``verify_error``.

Limits. The result is the shortest move within these patterns, not a proof of global
optimality over all hybrid patterns. It is time-optimal to EXACT rest; §7's settling time
only asks for |deflection| ≤ the vibration tolerance, so on a stiff, well damped mode (e.g.
30 Hz, ζ = 0.1, where even the unshaped move rings below 0.05 mm within a few steps) a move
that is not exactly at rest can settle a step earlier. On the reference rig it settles no
later than any shaper on every move tried (``tests/test_optimal.py``,
``benchmarks/bench_optimal.py``). With ``start_mm`` it also keeps inside the safety envelope,
which a policy reading only the observation can not know about.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.lp import solve_lp
from feedvib.control.moves import (
    cycle_deflections_mm,
    model_params,
    model_plant,
    shaped_move,
    simulate_commands,
)
from feedvib.control.optimal_envelope import EnvelopeLimits
from feedvib.control.pattern_search import bracketed_guess, drop_cruise, fewest_feasible
from feedvib.control.shapers import design_shaper
from feedvib.errors import ConfigError
from feedvib.plant.model import (
    OUT_DEFLECTION,
    OUT_VELOCITY,
    continuous_model,
    discretize,
    output_matrix,
    power_tables,
)
from feedvib.plant.params import PlantBatchParams
from feedvib.safety import room_to_limit_mm

MIN_COMMAND_FRACTION = 1e-6
"""Smallest command during the move as a fraction of the limit (keeps sign(u) = +1)."""
SATURATION_MARGIN = 1e-6
"""Relative margin below a_max·τ, so that round-off never tips a cycle into saturation."""
SATURATION_SEEDS = ("mzv", "zv")
"""Shapers whose moves seed the regime patterns of the saturating search."""
REST_VELOCITY_MM_S = 0.01
"""A second-order loop's move ends with |v| and |τ_a·a| at most this, mm/s (see ``_solve``):
afterwards the carriage drifts ``τ·(v + τ_a·a)`` < 0.2 µm and the modes get an impulse
that rings below 1 µm (exact rest of both together would ask for an exponential approach)."""
LAZY_ROW_TOLERANCE_MM_S = 1e-6
"""A lazy regime row (see ``_solve``) counts as broken when the solution exceeds it by more
than this, mm/s (HiGHS's own feasibility tolerance is 1e-7 on the scaled rows)."""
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
    :param use_saturation: also search moves that saturate the acceleration limit in a
        fixed pattern (see the module docstring); False keeps the drive linear throughout.
    """

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None,
                 use_saturation: bool = True) -> None:
        self.config = config
        self.params = params if params is not None else model_params(config)
        if self.params.batch_size != 1:
            raise ConfigError("the optimal planner needs the parameters of exactly one rig")
        self.step_s = config.timing.control_step_s
        self.cycles = config.timing.cycles_per_step
        self.velocity_mm_s = config.limits.velocity_mm_s
        self.coulomb_mm_s2 = float(self.params.coulomb_mm_s2[0])
        self.accel_band_mm_s = float(self.params.accel_limit_mm_s2[0] * self.params.tau_v_s[0])
        self.accel_mm_s2 = float(self.params.accel_limit_mm_s2[0])
        self._envelope = EnvelopeLimits.of_model(self.params, self.velocity_mm_s, self.step_s)
        if self.params.second_order:
            self._rest_accel_mm_s2 = REST_VELOCITY_MM_S / float(self.params.tau_accel_s[0])
        self.use_saturation = use_saturation
        self.lazy_regime_rows = True
        """A second-order loop's regime rows other than a first-order loop's join the LP only
        once a solution breaks them (False: all from the start, the same moves, slower)."""
        tables = []
        for saturated in (False, True):
            phi, gamma = discretize(*continuous_model(self.params, saturated=saturated),
                                    config.timing.plc_cycle_s)
            phis, gammas = power_tables(phi, gamma, self.cycles)
            tables.append((phis[0], gammas[0]))  # (K+1, n, n), (K+1, n, 2)
        self._lag, self._sat = tables
        self._c = output_matrix(self.params.n_modes, self.params.second_order)
        self._plant = model_plant(config, self.params)
        self._cache: dict[tuple[float, float | None], OptimalMove] = {}
        self.reuse_lengths = True
        """The all-lag search starts from the lengths found for neighbouring distances
        (False: from the at-speed estimate alone; the same moves, more LPs)."""
        self._linear_lengths: dict[float, int] = {}
        """The all-lag length found per distance: the next search's first guess."""
        self.lp_solves = 0
        """LPs solved so far (HiGHS runs, lazy-row re-solves included)."""

    # --- the LP -------------------------------------------------------------------------

    def _affine(self, pattern: np.ndarray) -> tuple[np.ndarray, ...]:
        """States as affine functions of the scaled commands ``x = u / v_max``.

        :param pattern: (N,) signed saturated-cycle counts: step k starts with
            ``|pattern[k]|`` cycles saturated at ``sign(pattern[k])·a_max``, then lags.
        :returns: ``p_end`` (n, N), ``c_end`` (n,) with the final state ``p_end x + c_end``;
            velocity and deflection at every cycle start as ``av, bv, ay, by`` of shapes
            (N, K, N), (N, K), (N, K, N), (N, K); the state at every step's start as
            ``start_p`` (N, n, N), ``start_c`` (N, n).
        """
        n_steps = len(pattern)
        n = self._lag[0].shape[1]
        k_cyc = self.cycles
        vmax = self.velocity_mm_s
        friction = self.coulomb_mm_s2 * self._direction(n_steps)
        rows = self._c[[OUT_VELOCITY, OUT_DEFLECTION]]  # (2, n)
        (lag_phi, lag_gam), (sat_phi, sat_gam) = self._lag, self._sat
        p = np.zeros((n, n_steps))
        c = np.zeros(n)
        a_out = np.zeros((2, n_steps, k_cyc, n_steps))
        b_out = np.zeros((2, n_steps, k_cyc))
        start_p = np.zeros((n_steps, n, n_steps))
        start_c = np.zeros((n_steps, n))
        for k in range(n_steps):
            start_p[k], start_c[k] = p, c
            f = friction[k]
            m = abs(int(pattern[k]))
            accel = math.copysign(self.accel_mm_s2, pattern[k]) if m else 0.0
            if m:
                # Saturated cycles 0…m: the command does not act, only ±a_max and friction.
                sat_p = sat_phi[:m + 1] @ p  # (m+1, n, N)
                sat_c = sat_phi[:m + 1] @ c + sat_gam[:m + 1] @ np.array([accel, f])
                a_out[:, k, :m] = np.einsum("on,jnm->ojm", rows, sat_p[:m])
                b_out[:, k, :m] = (sat_c[:m] @ rows.T).T
                p, c = sat_p[m], sat_c[m]
            lag_p = lag_phi[:k_cyc - m + 1] @ p  # (K−m+1, n, N)
            lag_p[:, :, k] += lag_gam[:k_cyc - m + 1, :, 0] * vmax
            lag_c = lag_phi[:k_cyc - m + 1] @ c + lag_gam[:k_cyc - m + 1, :, 1] * f
            a_out[:, k, m:] = np.einsum("on,jnm->ojm", rows, lag_p[:k_cyc - m])
            b_out[:, k, m:] = (lag_c[:k_cyc - m] @ rows.T).T
            p, c = lag_p[-1], lag_c[-1]
        return p, c, a_out[0], b_out[0], a_out[1], b_out[1], start_p, start_c

    def _solve(self, distance_mm: float, pattern: np.ndarray, objective: bool,
               room_mm: float | None = None) -> np.ndarray | None:
        """Scaled commands for a positive distance under a regime pattern, or None.

        :param room_mm: distance from the start to the soft limit ahead; when given, the
            commands stay inside the safety envelope so that it never clamps them.
        """
        n_steps = len(pattern)
        p_end, c_end, av, bv, ay, by, start_p, start_c = self._affine(pattern)
        n = p_end.shape[0]
        band = self.accel_band_mm_s
        vmax = self.velocity_mm_s
        steps = np.arange(n_steps)
        m = np.abs(pattern).astype(int)
        sign = np.sign(pattern)
        # v at a cycle start minus the command, as rows over x: (v_j − u_k).
        rows_a, rows_b = [], []

        def v_minus_u(k: int, j: int) -> tuple[np.ndarray, float]:
            row = av[k, j].copy()
            row[k] -= vmax
            return row, bv[k, j]

        second_order = self.params.second_order
        # Rows only a second-order loop needs; they join the LP once a solution breaks them.
        lazy_a: list[np.ndarray] = []
        lazy_b: list[float] = []
        for k in steps:
            # Lag cycles: |u − v| only decays within the lag part of a step of a first-order
            # loop (up to the friction offset (c·v + f)·τ < 1 mm/s ≪ a_max·τ), so its first
            # and last cycle bound all; saturated cycles: the error shrinks towards the
            # switch, so the last saturated cycle is the binding one. A second-order loop's
            # error need not be monotone (its acceleration is a state), so every other cycle
            # is bound too, lazily. _predict replays every cycle.
            binding = {int(m[k]), self.cycles - 1}
            lag_cycles = range(int(m[k]), self.cycles) if second_order else sorted(binding)
            for j in lag_cycles:
                # A step saturated in all its cycles has no lag cycle to bound.
                if j < m[k] or j >= self.cycles:
                    continue
                row, b0 = v_minus_u(k, j)
                hi = band * (1.0 - SATURATION_MARGIN)
                lazy = self.lazy_regime_rows and j not in binding
                into_a, into_b = (lazy_a, lazy_b) if lazy else (rows_a, rows_b)
                into_a += [row, -row]
                into_b += [hi - b0, hi + b0]
            for j in (range(int(m[k])) if second_order else [int(m[k]) - 1] if m[k] else []):
                row, b0 = v_minus_u(k, j)
                # sign·(u − v) > a_max·τ  ⇔  sign·(v − u) ≤ −a_max·τ(1 + margin)
                lazy = self.lazy_regime_rows and j != m[k] - 1
                into_a, into_b = (lazy_a, lazy_b) if lazy else (rows_a, rows_b)
                into_a.append(sign[k] * row)
                into_b.append(-band * (1.0 + SATURATION_MARGIN) - sign[k] * b0)
        if room_mm is not None and self._envelope.may_bind(distance_mm, room_mm):
            catch_up = self._envelope.catch_up_mm(pattern, self.cycles,
                                                  self.config.timing.plc_cycle_s)
            rows_a_env, rows_b_env = self._envelope.rows(start_p, start_c, room_mm, catch_up)
            rows_a += rows_a_env
            rows_b += rows_b_env
        a_ub = np.array(rows_a)
        b_ub = np.array(rows_b)
        a_eq = p_end
        target = np.zeros(n)
        target[0] = distance_mm
        b_eq = target - c_end
        # Row scaling: velocities and mode rates to about the size of positions.
        scale = np.ones(n)
        scale[1] = self.step_s
        omega = 2 * np.pi * self.params.freq_hz[0]
        scale[3::2] = 1.0 / omega
        a_eq, b_eq = a_eq * scale[:, None], b_eq * scale
        if self.params.second_order:
            # Exact rest of velocity and acceleration together is a knife-edge for a stiff
            # second-order loop (its end state hardly depends on any but the last command):
            # both end within bands of rest (REST_VELOCITY_MM_S).
            loose = np.array([1, n - 1])
            band_end = np.array([REST_VELOCITY_MM_S, self._rest_accel_mm_s2]) * scale[loose]
            a_ub = np.vstack([a_ub, a_eq[loose], -a_eq[loose]])
            b_ub = np.concatenate([b_ub, band_end + b_eq[loose], band_end - b_eq[loose]])
            keep = np.setdiff1d(np.arange(n), loose)
            a_eq, b_eq = a_eq[keep], b_eq[keep]
        extra = self._extra_rows(pattern)
        if extra is not None:
            a_ub, b_ub = np.vstack([a_ub, extra[0]]), np.concatenate([b_ub, extra[1]])
        # Commands stay beyond the stiction band so that the friction is ±coulomb exactly.
        low = max(self.coulomb_mm_s2 * float(self.params.tau_v_s[0]) * (1.0 + 1e-3),
                  MIN_COMMAND_FRACTION * vmax) / vmax
        bounds = [(low, 1.0) if sg > 0 else (-1.0, -low) for sg in self._direction(n_steps)]
        cost = np.zeros(n_steps)
        if objective:
            # Extra variable t ≥ |y| at sampled cycles: minimise the peak deflection.
            # Sampled every DEFLECTION_SAMPLE_CYCLES cycles (the peak of a ≤ 30 Hz mode is
            # then within 1 − cos(π·30·0.005) ≈ 1 % of the sampled one).
            every = slice(0, None, DEFLECTION_SAMPLE_CYCLES)
            y = ay[:, every].reshape(-1, n_steps)
            yb = by[:, every].reshape(-1)
            col = -np.ones((y.shape[0], 1))
            a_ub = np.vstack([np.hstack([a_ub, np.zeros((a_ub.shape[0], 1))]),
                              np.hstack([y, col]), np.hstack([-y, col])])
            b_ub = np.concatenate([b_ub, -yb, yb])
            a_eq = np.hstack([a_eq, np.zeros((a_eq.shape[0], 1))])
            bounds.append((0.0, None))
            cost = np.concatenate([cost, [1.0]])
        a_lazy = np.zeros((0, a_ub.shape[1]))
        b_lazy = np.zeros(0)
        if lazy_a:
            a_lazy = np.array(lazy_a)
            if objective:
                a_lazy = np.hstack([a_lazy, np.zeros((a_lazy.shape[0], 1))])
            b_lazy = np.array(lazy_b)
        while True:
            self.lp_solves += 1
            result = solve_lp(cost, a_ub, b_ub, a_eq, b_eq, bounds)
            if result.status != 0:
                return None
            # Constraint generation: a solution that keeps every lazy row solves the whole
            # LP; otherwise the rows it breaks join and the LP is solved again.
            broken = a_lazy @ result.x - b_lazy > LAZY_ROW_TOLERANCE_MM_S
            if not broken.any():
                return np.asarray(result.x[:n_steps])
            a_ub = np.vstack([a_ub, a_lazy[broken]])
            b_ub = np.concatenate([b_ub, b_lazy[broken]])
            a_lazy, b_lazy = a_lazy[~broken], b_lazy[~broken]

    def _extra_rows(self, pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """More rows ``A x ≤ b`` the move must meet (none here; see
        :class:`~feedvib.control.robust_optimal.RobustOptimalPlanner`)."""
        return None

    @staticmethod
    def _direction(n_steps: int) -> np.ndarray:
        """Sign of every step's command: forward, except a final braking step.

        The plant's friction ``sign(u)·min(coulomb, |u|/τ)`` can not stop the axis in
        finite time under a forward (or zero) command, so the last step commands a small
        reverse velocity that brings it exactly to rest at the step's end.
        """
        direction = np.ones(n_steps)
        if n_steps > 1:
            direction[-1] = -1.0
        return direction

    def regime_pattern(self, commands_mm_s: np.ndarray) -> np.ndarray:
        """The signed saturated-cycle count of every step when the model plays ``commands``.

        Uses the simulator's velocity at every cycle start and its regime test
        (``|u − v| > a_max·τ``; the saturated cycles are the leading ones of a step).
        """
        commands = np.asarray(commands_mm_s, dtype=np.float64)
        plant = model_plant(self.config, self.params)
        plant.reset(0.0)
        cycle_starts = np.arange(self.cycles)
        pattern = np.zeros(len(commands), dtype=int)
        for k, cmd in enumerate(commands):
            velocity = plant.step(np.array([cmd]), cycle_starts)[0, :, OUT_VELOCITY]
            error = cmd - velocity
            leading = np.cumprod(np.abs(error) > self.accel_band_mm_s).sum()
            pattern[k] = int(leading * np.sign(error[0])) if leading else 0
        return pattern

    # --- the search ---------------------------------------------------------------------

    def solve(self, distance_mm: float, start_mm: float | None = None,
              room_mm: float | None = None) -> OptimalMove:
        """The time-optimal rest-to-rest move over ``distance_mm`` (signed) on the model.

        :param distance_mm: signed distance, mm.
        :param start_mm: absolute start position; when given the move also stays inside the
            safety envelope (:mod:`feedvib.safety`), which otherwise clamps fast arrivals
            near a soft limit. A policy that only sees the observation does not know it.
        :param room_mm: instead of ``start_mm``: the distance from the start to the soft
            limit ahead (≥ ``|distance_mm|``), e.g. ``|d| + 1`` to plan for the worst case of
            a target 1 mm inside a limit.

        :raises ConfigError: the distance is not finite, or no move within 4× the unshaped
            duration exists (which would mean a broken model).
        """
        if not math.isfinite(distance_mm):
            raise ConfigError(f"move distance must be finite, got {distance_mm}")
        room = room_mm
        if room is not None and not room >= abs(distance_mm):
            raise ConfigError(f"room_mm ({room}) must be at least the distance {distance_mm}")
        if start_mm is not None:
            lim = self.config.limits
            room = room_to_limit_mm(lim, start_mm, distance_mm)
            if not room >= abs(distance_mm):
                raise ConfigError(f"a move of {distance_mm} mm from {start_mm} mm leaves the "
                                  f"soft limits {lim.soft_min_mm}–{lim.soft_max_mm} mm")
        key = (round(float(distance_mm), 9), None if room is None else round(room, 6))
        if key in self._cache:
            return self._cache[key]
        started = time.perf_counter()
        d = abs(distance_mm)
        x = np.zeros(0) if d == 0 else self._search(d, room)
        sign = 1.0 if distance_mm >= 0 else -1.0
        commands = sign * x * self.velocity_mm_s
        move = self._predict(commands, float(distance_mm), time.perf_counter() - started)
        self._cache[key] = move
        return move

    NO_MOVE_ADVICE = "check the rig's model"
    """What the error says to do when no all-lag move exists within the search's limit."""

    def _search_linear(self, d: float, room: float | None) -> int:
        """Fewest steps of a move that never saturates (all-lag pattern).

        Gallops and bisects (feasibility is monotone in N) from the at-speed estimate, kept
        within the lengths found for the nearest shorter and longer distances: the robust
        move is 10–30 steps longer than the estimate, which alone took 6–9 LPs per move of
        a training grid on a slow axis, where neighbours differ by 0–2 steps."""
        at_speed = d / (self.velocity_mm_s * self.step_s)
        ramp = 2.0 * self.velocity_mm_s / (0.9 * self.accel_band_mm_s) / 2.0
        estimate = max(1, math.ceil(at_speed + min(ramp, at_speed)))
        limit = 4 * estimate + 80
        known = self._linear_lengths if self.reuse_lengths else {}
        n = fewest_feasible(
            lambda steps: self._solve(d, np.zeros(steps, dtype=int), False, room) is not None,
            bracketed_guess(estimate, known, d), limit)
        if n is None:
            raise ConfigError(f"no vibration-free move of {d} mm found within {limit} "
                              f"control steps; {self.NO_MOVE_ADVICE}")
        self._linear_lengths[d] = n
        return n

    def _search(self, d: float, room: float | None) -> np.ndarray:
        best = np.zeros(self._search_linear(d, room), dtype=int)
        if self.use_saturation:
            # Seeds: the regime patterns of shaped moves, which use the acceleration limit
            # fully; the LP keeps a seed's pattern and re-plans every command. A seed only
            # matters if it beats the best so far, so it is cut to one step shorter at once
            # and, while feasible, shortened further.
            for kind in SATURATION_SEEDS:
                shaper = design_shaper(kind, float(self.params.freq_hz[0, 0]),
                                       float(self.params.damping[0, 0]))
                seed = self.regime_pattern(shaped_move(self.config, d, shaper,
                                                       plant=self._plant))
                # A shaped move is only nearly at rest when its commands end: lag steps
                # appended give the LP room to stop exactly.
                for extra in range(3):
                    padded = np.concatenate([seed, np.zeros(extra, dtype=int)])
                    candidate = drop_cruise(padded, len(best) - 1)
                    improved = False
                    while (candidate is not None
                           and self._solve(d, candidate, False, room) is not None):
                        best, improved = candidate, True
                        candidate = drop_cruise(best, len(best) - 1)
                    if improved:
                        break
        x = self._solve(d, best, True, room)
        if x is None:  # the same polytope as the feasibility LP; HiGHS tolerances only
            x = self._solve(d, best, False, room)
        assert x is not None
        return x

    def _predict(self, commands: np.ndarray, distance_mm: float, solve_time_s: float
                 ) -> OptimalMove:
        plant = model_plant(self.config, self.params)
        states = simulate_commands(plant, commands, tail_steps=0)[0]
        target = np.zeros(states.shape[1])
        target[0] = distance_mm
        error = np.abs(states[-1] - target)
        if self.params.second_order:  # what lies within the bands of rest counts as rest
            error[1] = max(error[1] - REST_VELOCITY_MM_S, 0.0)
            error[-1] = max(error[-1] - self._rest_accel_mm_s2, 0.0)
        verify = float(np.max(error)) if len(commands) else 0.0
        # Deflection at every PLC cycle, for the peak and for plots.
        deflection_mm = cycle_deflections_mm(plant, commands)[0]
        return OptimalMove(
            commands_mm_s=commands, states=states, deflection_mm=deflection_mm,
            distance_mm=distance_mm, step_s=self.step_s,
            peak_deflection_mm=float(np.max(np.abs(deflection_mm))),
            verify_error=verify, solve_time_s=solve_time_s)


def optimal_move(config: RigConfig, distance_mm: float, start_mm: float | None = None,
                 params: PlantBatchParams | None = None) -> OptimalMove:
    """Solve one time-optimal move (see :meth:`OptimalPlanner.solve`; no caching across
    calls, keep an :class:`OptimalPlanner` for many moves)."""
    return OptimalPlanner(config, params).solve(distance_mm, start_mm)
