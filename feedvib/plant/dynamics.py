"""The simulator of a batch of rigs: :class:`BatchPlant` steps the linear model of
:mod:`feedvib.plant.model` (docs/design.md §3), vectorised over the batch.

The command is held for a control step of ``K`` PLC cycles. Both regimes are discretised
exactly (zero-order hold via the matrix exponential) and their powers are tabulated for 0…K
cycles. With a first-order loop the saturated cycles of a step all come first (the velocity
error only shrinks), so one control step costs a handful of batched matrix-vector products:
``k_s`` saturated cycles followed by ``K − k_s`` lag cycles, and ``k_s`` follows from the
tabulated saturated velocity trace. A second-order loop takes the same two products when its
lag part stays in the band, and is stepped cycle by cycle where its velocity overshoots back
into saturation within the step. Both are identical to stepping cycle by cycle (tested).

The parameters of a batch of rigs are :class:`~feedvib.plant.params.PlantBatchParams`.
"""

from __future__ import annotations

import numpy as np

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.plant.blas import limit_blas_threads
from feedvib.plant.model import (
    OUT_VELOCITY,
    continuous_model,
    coulomb_deceleration,
    discretize,
    mode_deflection,
    output_matrix,
    power_tables,
    state_size,
)
from feedvib.plant.params import PlantBatchParams, nominal_params

_HIT, _NO_HIT = np.array([True]), np.array([False])


class BatchPlant:
    """A batch of simulated rigs stepped together, one control step at a time.

    :param params: per-rig parameters.
    :param dt_s: PLC cycle, s.
    :param cycles_per_step: PLC cycles per control step (the command is held over them).
    :param stroke_mm: hard travel limits ``(min, max)``; the axis stops dead there.
    """

    def __init__(self, params: PlantBatchParams, dt_s: float, cycles_per_step: int,
                 stroke_mm: tuple[float, float] = (0.0, 500.0)) -> None:
        if cycles_per_step < 1:
            raise ConfigError(f"cycles_per_step must be ≥ 1, got {cycles_per_step}")
        limit_blas_threads()
        self.dt_s = float(dt_s)
        self.cycles_per_step = int(cycles_per_step)
        self.stroke_mm = (float(stroke_mm[0]), float(stroke_mm[1]))
        self.n_modes = params.n_modes
        self.second_order = params.second_order
        self.n_states = state_size(self.n_modes, self.second_order)
        self._c = output_matrix(self.n_modes, self.second_order)
        self.state = np.zeros((params.batch_size, self.n_states))
        self.set_params(params)

    @classmethod
    def from_config(cls, config: RigConfig, params: PlantBatchParams | None = None,
                    cycles_per_step: int | None = None) -> BatchPlant:
        """A plant with the rig's timing and stroke; nominal parameters unless given."""
        params = params if params is not None else nominal_params(config)
        return cls(params, config.timing.plc_cycle_s,
                   cycles_per_step or config.timing.cycles_per_step,
                   (config.axis.stroke_min_mm, config.axis.stroke_max_mm))

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    def set_params(self, params: PlantBatchParams, index: np.ndarray | None = None) -> None:
        """Replace the parameters of all rigs, or of rigs ``index`` (their state is kept)."""
        if params.n_modes != self.n_modes:
            raise ConfigError(f"plant has {self.n_modes} mode slots, params have {params.n_modes}")
        if params.second_order != self.second_order:
            order = "second" if self.second_order else "first"
            raise ConfigError(f"plant has a {order}-order velocity loop, the params do not")
        if index is None:
            if params.batch_size != self.batch_size:
                self.state = np.zeros((params.batch_size, self.n_states))
            self.params = params
            self._rows = np.arange(params.batch_size)
            self._tables = self._build_tables(params)
            self._cache_scalars()
            return
        self.params.assign(index, params)
        new = self._build_tables(params)
        for old_table, new_table in zip(self._tables, new, strict=True):
            old_table[index] = new_table
        self._cache_scalars()

    def _cache_scalars(self) -> None:
        # Rig 0's parameters as floats, for step_one (no numpy scalar conversions per step).
        p = self.params
        self._state_one: np.ndarray | None = None
        self._x_one = np.zeros(self.n_states + 2)
        self._tables_one: tuple[np.ndarray, np.ndarray] | None = None  # built when used
        self._scalars = (p.coulomb_mm_s2[0].item(), p.tau_v_s[0].item(),
                         p.accel_limit_mm_s2[0].item(), self._tables[-1][0].item())

    def _build_tables_one(self) -> tuple[np.ndarray, np.ndarray]:
        """Rig 0's tables for :meth:`advance_one`, each one product per regime.

        Transitions get two zero rows, so that their product is a ``[state; input; friction]``
        vector with the input slots still to fill in. Output rows are flat and output-major
        (row o·(K+1) + j is output o at cycle j), so one product gives every sample.

        :returns: the saturated stack ``[E_0; 0; 0; E_1; 0; 0; …; E_K; 0; 0; outputs]``
            ((K+1)(n+2) + 3(K+1), n+2) and the lag stacks ``[E_m; 0; 0; outputs]`` for
            m = 0…K ((K+1), n+2 + 3(K+1), n+2).
        """
        k, n = self.cycles_per_step, self.n_states
        trans_sat, out_sat, trans_lag, out_lag = (t[0] for t in self._tables[:4])
        pad = np.zeros((k + 1, 2, n + 2))
        sat_trans = np.concatenate([trans_sat, pad], axis=1).reshape(-1, n + 2)
        flat = lambda out: out.transpose(1, 0, 2).reshape(-1, n + 2)  # noqa: E731
        lag_stacks = np.concatenate(
            [trans_lag, pad, np.broadcast_to(flat(out_lag), (k + 1, 3 * (k + 1), n + 2))],
            axis=1)
        self._tables_one = np.concatenate([sat_trans, flat(out_sat)]), lag_stacks
        return self._tables_one

    def _build_tables(self, params: PlantBatchParams) -> tuple[np.ndarray, ...]:
        # Augmented transitions E_j = [Φʲ | Γⱼ] (B, K+1, n, n+2) act on [state; input], and
        # their output rows C·E_j (B, K+1, 3, n+2) give samples inside a step.
        k = self.cycles_per_step
        tables = []
        for saturated in (True, False):
            phi, gamma = discretize(*continuous_model(params, saturated), self.dt_s)
            phis, gammas = power_tables(phi, gamma, k)
            aug = np.concatenate([phis, gammas], axis=3)
            tables += [aug, self._c @ aug]
        # Velocity rows of the saturated transitions, to find how many cycles saturate.
        tables.append(np.ascontiguousarray(tables[0][:, :k, 1, :]))
        tables.append(params.accel_limit_mm_s2 * params.tau_v_s)
        return tuple(tables)

    def reset(self, position_mm: np.ndarray | float, index: np.ndarray | None = None) -> None:
        """Put rigs at rest at ``position_mm`` (all rigs, or rigs ``index``)."""
        if index is None:
            self.state[:] = 0.0
            self.state[:, 0] = position_mm
        else:
            self.state[index] = 0.0
            self.state[index, 0] = position_mm

    @property
    def position_mm(self) -> np.ndarray:
        return self.state[:, 0]

    @property
    def velocity_mm_s(self) -> np.ndarray:
        return self.state[:, 1]

    @property
    def deflection_mm(self) -> np.ndarray:
        return mode_deflection(self.state, self.n_modes)

    @property
    def loop_acceleration_mm_s2(self) -> np.ndarray:
        """A second-order loop's acceleration state (what the safety envelope reads); zeros
        for a first-order loop, which has none."""
        if self.second_order:
            return self.state[:, -1]
        return np.zeros(self.state.shape[0])

    def step(self, velocity_cmd_mm_s: np.ndarray, sample_cycles: np.ndarray | None = None
             ) -> np.ndarray | None:
        """Advance every rig by one control step with the command held.

        :param velocity_cmd_mm_s: (B,) velocity command (already clamped by the caller).
        :param sample_cycles: optional (S,) cycle indices in 0…K within this step at which to
            return position, velocity and deflection (0 = the step's start).
        :returns: None, or (B, S, 3) outputs at the requested cycles.
        """
        if self.second_order:
            return self._step_cycles(velocity_cmd_mm_s, sample_cycles)
        trans_sat, _, trans_lag, out_lag, vrow_sat, sat_band = self._tables
        k = self.cycles_per_step
        rows = self._rows
        cmd = np.asarray(velocity_cmd_mm_s, dtype=np.float64).reshape(-1)
        s0 = self.state
        p = self.params
        friction = coulomb_deceleration(cmd, p.coulomb_mm_s2, p.tau_v_s)
        error = cmd - s0[:, 1]
        x_lag = np.concatenate([s0, cmd[:, None], friction[:, None]], axis=1)[:, :, None]

        if not (np.abs(error) > sat_band).any():
            # Fast path: no rig saturates (the velocity error only shrinks within a step).
            k_sat = None
            x_mid = x_lag
        else:
            x_sat = np.concatenate(
                [s0, (np.sign(error) * p.accel_limit_mm_s2)[:, None], friction[:, None]],
                axis=1)
            v_sat = (vrow_sat @ x_sat[:, :, None])[:, :, 0]
            k_sat = np.cumprod(np.abs(cmd[:, None] - v_sat) > sat_band[:, None], axis=1).sum(1)
            s_mid = trans_sat[rows, k_sat] @ x_sat[:, :, None]
            x_mid = np.concatenate([s_mid, x_lag[:, -2:]], axis=1)
            k_lag = k - k_sat
        if k_sat is None:
            s_end = (trans_lag[:, k] @ x_mid)[:, :, 0]
        else:
            s_end = (trans_lag[rows, k_lag] @ x_mid)[:, :, 0]

        samples = None
        if sample_cycles is not None:
            j = np.asarray(sample_cycles, dtype=np.intp)
            if k_sat is None:
                samples = np.einsum("bsoj,bj->bso", out_lag[:, j], x_mid[:, :, 0])
            else:
                samples = self._samples_after_switch(j, k_sat, x_sat, x_mid[:, :, 0])

        self._stop_at_ends(s_end)
        return samples

    def _stop_at_ends(self, s_end: np.ndarray) -> None:
        """Hard end stops: the carriage stops dead at the end of travel. Sets the state."""
        lo, hi = self.stroke_mm
        hit = (s_end[:, 0] < lo) | (s_end[:, 0] > hi)
        if hit.any():
            s_end[hit, 0] = np.clip(s_end[hit, 0], lo, hi)
            s_end[hit, 1] = 0.0
            if self.second_order:
                s_end[hit, -1] = 0.0
        self.end_stop_hit = hit
        self.state = s_end

    def _step_cycles(self, velocity_cmd_mm_s: np.ndarray, sample_cycles: np.ndarray | None
                     ) -> np.ndarray | None:
        """:meth:`step` for a second-order loop, whose velocity can overshoot out of the lag
        band and saturate again within a step.

        Most steps still have the first-order shape (some leading cycles saturated, then
        lag to the end), which tabulated powers give in two products. A rig whose lag part
        leaves the band is stepped again one PLC cycle at a time
        (:meth:`_step_each_cycle`), each cycle in the regime its start calls for; both give
        the same regimes, so they agree to round-off.
        """
        trans_sat, _, trans_lag, out_lag, vrow_sat, sat_band = self._tables
        k = self.cycles_per_step
        rows = self._rows
        p = self.params
        cmd = np.asarray(velocity_cmd_mm_s, dtype=np.float64).reshape(-1)
        friction = coulomb_deceleration(cmd, p.coulomb_mm_s2, p.tau_v_s)
        s0 = self.state
        direction = np.sign(cmd - s0[:, 1])
        x_sat = np.concatenate([s0, (direction * p.accel_limit_mm_s2)[:, None],
                                friction[:, None]], axis=1)
        # Leading saturated cycles: those whose start is still beyond the band, in the same
        # direction, on the all-saturated trajectory.
        error_sat = cmd[:, None] - np.einsum("bjn,bn->bj", vrow_sat, x_sat)
        beyond = (np.abs(error_sat) > sat_band[:, None]) & (np.sign(error_sat) == direction[:, None])
        k_sat = np.cumprod(beyond, axis=1).sum(1)
        s_mid = np.einsum("bmn,bn->bm", trans_sat[rows, k_sat], x_sat)
        x_mid = np.concatenate([s_mid, cmd[:, None], friction[:, None]], axis=1)
        # The lag part must stay inside the band at every later cycle start.
        cycle = np.arange(k)
        after = np.maximum(cycle[None, :] - k_sat[:, None], 0)
        v_lag = np.einsum("bjn,bn->bj", out_lag[rows[:, None], after, OUT_VELOCITY], x_mid)
        leaves = ((cycle[None, :] >= k_sat[:, None])
                  & (np.abs(cmd[:, None] - v_lag) > sat_band[:, None])).any(axis=1)
        s_end = np.einsum("bmn,bn->bm", trans_lag[rows, k - k_sat], x_mid)
        samples = None
        if sample_cycles is not None:
            samples = self._samples_after_switch(np.asarray(sample_cycles, dtype=np.intp),
                                                 k_sat, x_sat, x_mid)
        if leaves.any():
            slow = np.flatnonzero(leaves)
            s_end[slow], slow_samples = self._step_each_cycle(slow, cmd[slow], friction[slow],
                                                              sample_cycles)
            if samples is not None:
                samples[slow] = slow_samples
        self._stop_at_ends(s_end)
        return samples

    def _samples_after_switch(self, cycles: np.ndarray, k_sat: np.ndarray, x_sat: np.ndarray,
                              x_mid: np.ndarray) -> np.ndarray:
        """(B, S, 3) outputs at ``cycles`` of a step whose first ``k_sat`` cycles saturate
        (from ``[state; ±a_max; friction]`` ``x_sat``) and the rest lag (from ``x_mid``, the
        augmented state at the switch)."""
        _, out_sat, _, out_lag, _, _ = self._tables
        jj = cycles[None, :]
        r = self._rows[:, None]
        samples_sat = np.einsum("bsoj,bj->bso", out_sat[r, np.minimum(jj, k_sat[:, None])],
                                x_sat)
        samples_lag = np.einsum("bsoj,bj->bso", out_lag[r, np.maximum(jj - k_sat[:, None], 0)],
                                x_mid)
        return np.where((jj <= k_sat[:, None])[:, :, None], samples_sat, samples_lag)

    def _step_each_cycle(self, index: np.ndarray, cmd: np.ndarray, friction: np.ndarray,
                         sample_cycles: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """One control step of rigs ``index`` taken one PLC cycle at a time, each cycle in
        the regime its start calls for. Does not change the plant's state.

        :returns: the rigs' states after the step, and their samples (as :meth:`step`).
        """
        trans_sat, _, trans_lag, _, _, sat_band = self._tables
        sat_one, lag_one = trans_sat[index, 1], trans_lag[index, 1]  # (b, n, n+2)
        accel_limit, band = self.params.accel_limit_mm_s2[index], sat_band[index]
        state = self.state[index]
        trace = [state]
        for _ in range(self.cycles_per_step):
            error = cmd - state[:, 1]
            saturated = np.abs(error) > band
            u0 = np.where(saturated, np.sign(error) * accel_limit, cmd)
            x = np.concatenate([state, u0[:, None], friction[:, None]], axis=1)[:, :, None]
            step = np.where(saturated[:, None, None], sat_one, lag_one)
            state = (step @ x)[:, :, 0]
            trace.append(state)
        samples = None
        if sample_cycles is not None:
            states = np.stack(trace, axis=1)[:, np.asarray(sample_cycles, dtype=np.intp)]
            samples = states @ self._c.T
        return state, samples

    def step_one(self, velocity_cmd_mm_s: float, sample_cycles: np.ndarray | None = None
                 ) -> np.ndarray | None:
        """:meth:`step` for a batch of one rig, with scalar bookkeeping.

        Gives the same result as ``step(np.array([cmd]), sample_cycles)`` (tested); it exists
        because a single Gymnasium env pays numpy's per-call overhead on every tiny array.

        :returns: None, or (S, 3) outputs at the requested cycles.
        """
        _, samples = self.advance_one(velocity_cmd_mm_s, sample_cycles)
        return None if sample_cycles is None else np.array(samples).reshape(-1, 3)

    def advance_one(self, velocity_cmd_mm_s: float, sample_cycles: np.ndarray | None = None,
                    output: int | None = None) -> tuple[list[float], list[float]]:
        """:meth:`step_one` returning plain floats: the end state and the samples.

        :param velocity_cmd_mm_s: the command of rig 0 (already clamped).
        :param sample_cycles: optional (S,) cycle indices as for :meth:`step`.
        :param output: one of ``OUT_POSITION``, ``OUT_VELOCITY``, ``OUT_DEFLECTION`` to sample
            only that output; None samples all three.
        :returns: the state after the step (n floats) and the samples: S floats of ``output``,
            or (without it) position, velocity and deflection of each cycle in turn (3·S).
        """
        if self.second_order:
            samples = self.step(np.array([float(velocity_cmd_mm_s)]), sample_cycles)
            state = self.state[0].tolist()
            if samples is None:
                return state, []
            picked = samples[0] if output is None else samples[0][:, output]
            return state, picked.reshape(-1).tolist()
        n, k = self.n_states, self.cycles_per_step
        coulomb, tau, accel_limit, band = self._scalars
        sat_stack, lag_stacks = self._tables_one or self._build_tables_one()
        cmd = float(velocity_cmd_mm_s)
        # x = [state; input; friction] lives in the array self.state views, so the next step
        # reuses the last product instead of concatenating (in-place writes such as reset()
        # go through the view; a replaced state array is detected by identity).
        x = self._x_one
        if self.state is not self._state_one:
            x = np.concatenate((self.state[0], (0.0, 0.0)))
        error = cmd - x.item(1)
        friction = min(coulomb, abs(cmd) / tau) * ((cmd > 0) - (cmd < 0))
        cycles = [] if sample_cycles is None else np.asarray(sample_cycles).tolist()
        # Flat output rows are output-major: output o at cycle j is row o·(K+1) + j.
        span = k + 1
        offsets = (0, span, 2 * span) if output is None else (output * span,)
        if abs(error) <= band:
            x[n] = cmd
            x[n + 1] = friction
            r = lag_stacks[k] @ x
            out = r.tolist()
            base = n + 2
            samples = [out[base + o + j] for j in cycles for o in offsets]
        else:
            # Saturated cycles first, then lag cycles. One product gives every saturated
            # state (n + 2 rows each) and output; the outputs include the velocity trace
            # that counts the saturated cycles (the same numbers as the batch path's
            # velocity rows: C selects them exactly).
            x[n] = accel_limit * ((error > 0) - (error < 0))
            x[n + 1] = friction
            all_sat = sat_stack @ x
            at_sat = all_sat[span * (n + 2):].tolist()
            k_sat = 0
            while k_sat < k and abs(cmd - at_sat[span + k_sat]) > band:
                k_sat += 1
            x_mid = all_sat[k_sat * (n + 2):(k_sat + 1) * (n + 2)]
            x_mid[n] = cmd
            x_mid[n + 1] = friction
            # Lag-regime state and samples (output rows j − k_sat) in one product.
            r = lag_stacks[k - k_sat] @ x_mid
            out = r.tolist()
            base = n + 2 - k_sat
            samples = [at_sat[o + j] if j <= k_sat else out[base + o + j]
                       for j in cycles for o in offsets]
        state = out[:n]
        lo, hi = self.stroke_mm
        x_end = state[0]
        hit = x_end < lo or x_end > hi
        if hit:
            r[0] = state[0] = min(max(x_end, lo), hi)
            r[1] = state[1] = 0.0
        self.end_stop_hit = _HIT if hit else _NO_HIT
        self._x_one = r[:n + 2]
        self.state = self._state_one = r[None, :n]
        return state, samples
