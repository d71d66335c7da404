"""Run seeded point-to-point moves with each method on an axis, and keep everything.

The runner is the evaluation's only contact with an axis. For every method it plays the same
sequence of moves (:func:`~feedvib.evaluate.records.plan_moves`, seeded) through the safety
envelope (:class:`~feedvib.ads.safety.SafeAxis`) and the fixed-rate control loop
(:class:`~feedvib.ads.loop.ControlLoop`): in real time on a PLC, as fast as the CPU allows on
a manual-clock :class:`~feedvib.ads.sim_axis.SimAxis`. The moves and what is kept of them are
in :mod:`feedvib.evaluate.records`, the deflection sources in :mod:`feedvib.evaluate.deflection`.

One move, as the env defines an episode (docs/design.md §4):

1. **positioning** — a slow proportional approach to the move's start, then a dwell until the
   axis is at rest and calm (the previous move usually ended there already);
2. **the move** — ``task.horizon_steps`` control steps. Every step reads the state (one
   sum-read), takes the deflection from the
   :class:`~feedvib.evaluate.deflection.DeflectionSource`, builds the observation exactly
   like :class:`~feedvib.envs.core.FeedDriveBatch` (position from the encoder, the drive
   velocity, the last deflection samples — zeros before the first step, like the env's
   reset), asks the policy, and commands ``action × velocity limit``. The LSTM state is
   carried from step to step and reset at the move's start (``episode_start``);
3. one more read closes the trajectory (T+1 samples), and the move is judged by
   :func:`feedvib.metrics.move_metrics` on what the sensors reported.

Faults end the move, never the process: the axis is stopped (zero command, disabled), the
move is kept with ``fault`` set and counts as failed, a ``fault`` event goes to the log, and
the run goes on with the next move (``on_fault="continue"``) or ends cleanly
(``on_fault="abort"``). Faults detected here: the policy returns a non-finite action, the
deflection source loses the marker for more than ``max_lost_steps`` steps, the PLC reports a
fault (:class:`~feedvib.errors.SafetyError`), the link to the PLC is lost
(:class:`~feedvib.errors.DeviceError`; the run ends unless the axis can reconnect).

Everything goes to an MCAP recording (:class:`~feedvib.recording.writer.RecordingWriter`)
with the channels of ``feedvib record`` — ``/axis/state`` and ``/deflection`` once per control
step, ``/events`` (``method_start``, ``move_start``, ``target``, ``settled``, ``move_end``,
``fault``) — plus ``/policy`` (observation, action, the critic's value for the RL policy).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from feedvib.ads.axis_io import AxisState
from feedvib.ads.loop import Clock, ControlLoop, LoopStats, WallClock
from feedvib.ads.safety import SafeAxis
from feedvib.config import RigConfig
from feedvib.errors import DeviceError, SafetyError
from feedvib.evaluate.deflection import DeflectionReading, DeflectionSource
from feedvib.evaluate.records import Move, MoveRecord, RunResult
from feedvib.metrics import move_metrics
from feedvib.realtime import realtime_process
from feedvib.safety import room_ahead_mm
from feedvib.task import (
    make_observation,
    position_error_from_observation,
    position_tolerance_mm,
)

log = logging.getLogger(__name__)

OnFault = Literal["continue", "abort"]


# --- the runner ------------------------------------------------------------------------------


class MoveFault(Exception):
    """Raised inside a control step to end the move with a fault."""


@dataclass(frozen=True)
class RunnerSettings:
    """How moves are run (not what is run)."""

    on_fault: OnFault = "continue"
    """After a faulted move: go on with the next move, or end the run cleanly."""
    max_lost_steps: int = 2
    """Consecutive control steps without a deflection measurement tolerated (the last value
    is held meanwhile); one more is a fault."""
    positioning_speed_mm_s: float = 50.0
    """Largest speed of the approach to a move's start, mm/s."""
    positioning_gain_1_s: float = 10.0
    """Proportional gain of that approach, 1/s."""
    positioning_timeout_s: float = 20.0
    """Give up positioning after this long (a fault)."""
    dwell_steps: int = 5
    """Control steps the axis must be at rest and calm before a move starts."""
    late_s: float = 0.002
    """A step starting later than this after its deadline counts as late."""
    rt_priority: int | None = None
    """Run the control loop under SCHED_FIFO at this priority (real-time targets; None on a
    simulated clock)."""


class Runner:
    """Runs moves with policies on one axis, logging to a recording.

    :param axis: the axis inside its safety envelope (entered as a context manager by the
        caller, who therefore always stops it at the end).
    :param config: the rig the axis is (limits, timing, task).
    :param deflection: where the deflection comes from.
    :param clock: the control loop's clock (``SimAxis.clock`` for simulated time; None =
        the wall clock, real time).
    :param writer: a :class:`~feedvib.recording.writer.RecordingWriter`, or None.
    :param settings: fault handling and positioning.
    """

    def __init__(self, axis: SafeAxis, config: RigConfig, deflection: DeflectionSource,
                 clock: Clock | None = None, writer: Any = None,
                 settings: RunnerSettings | None = None) -> None:
        self.axis = axis
        self.config = config
        self.deflection = deflection
        self.clock: Clock = clock or WallClock()
        self.writer = writer
        self.settings = settings or RunnerSettings()
        self.step_s = config.timing.control_step_s
        self.cycle_s = config.timing.plc_cycle_s
        self.velocity_limit = config.limits.velocity_mm_s
        self.task = config.task
        self.context: dict[str, Any] = {}
        """Added to every event (e.g. the table of a robustness run)."""
        self.cycle_offset = 0
        """Added to the PLC cycle in the log, so that several simulated axes run one after
        the other (one per robustness table) share one time line."""
        self._enabled = False
        self._next_step_s: float | None = None

    # -- logging ------------------------------------------------------------------------------

    def _time(self, state: AxisState) -> float:
        return (state.plc_cycle + self.cycle_offset) * self.cycle_s

    def _event(self, state: AxisState | None, kind: str, **data: Any) -> None:
        if self.writer is not None:
            t = self._time(state) if state is not None else math.nan
            self.writer.write_event(t if math.isfinite(t) else 0.0, kind,
                                    {**self.context, **data})

    def _log_step(self, state: AxisState, command: float, reading: DeflectionReading,
                  obs: np.ndarray | None = None, action: float | None = None,
                  value: float | None = None) -> None:
        w = self.writer
        if w is None:
            return
        t = self._time(state)
        w.write_axis(t, state.plc_cycle + self.cycle_offset, state.position_mm, state.velocity_mm_s, command)
        d = reading.deflection_mm
        w.write_deflection(t, d if math.isfinite(d) else None, self.deflection.name,
                           reading.quality, reading.latency_s)
        if obs is not None:
            v = value if value is not None and math.isfinite(value) else None
            w.write_policy(t, [float(x) for x in obs],
                           [float(action) if action is not None else math.nan], v)

    def _run_loop(self, callback: Callable[[AxisState, int], float], steps: int) -> LoopStats:
        """Run the control loop for ``steps`` steps, continuing the previous run's rhythm.

        Each :class:`ControlLoop` run starts its first step at once; waiting one control step
        after the previous run's last step keeps every command in force for a whole step
        across the phases of a move (positioning chunks, the move, the closing sample).
        """
        if self._next_step_s is not None:
            self.clock.sleep_until(self._next_step_s)

        def timed(state: AxisState, k: int) -> float:
            self._next_step_s = self.clock.now() + self.step_s
            return callback(state, k)

        loop = ControlLoop(self.axis, timed, self.step_s, clock=self.clock,
                           late_s=self.settings.late_s, rt_priority=self.settings.rt_priority)
        return loop.run(steps=steps)

    # -- positioning --------------------------------------------------------------------------

    def _ensure_enabled(self) -> None:
        if not self._enabled:
            self.axis.enable()
            self._enabled = True

    def position_to(self, start_mm: float) -> None:
        """Approach ``start_mm`` slowly and wait until the axis is at rest and calm there.

        :raises MoveFault: not there within ``positioning_timeout_s``.
        """
        s = self.settings
        self._ensure_enabled()
        tol_mm = 0.5 * self.task.position_tol_min_mm
        calm_mm = 0.5 * self.task.vibration_tol_mm
        history = self.task.deflection_history
        window: list[float] = []
        ready = [0]

        def callback(state: AxisState, _: int) -> float:
            reading = self.deflection.read(state)
            d = reading.deflection_mm
            window.append(d if math.isfinite(d) else math.inf)
            del window[:-history]
            error = start_mm - state.position_mm
            at_rest = (abs(error) <= tol_mm and abs(state.velocity_mm_s) < 1.0
                       and len(window) == history and max(map(abs, window)) <= calm_mm)
            ready[0] = ready[0] + 1 if at_rest else 0
            command = s.positioning_gain_1_s * error
            command = max(-s.positioning_speed_mm_s, min(s.positioning_speed_mm_s, command))
            self._log_step(state, command, reading)
            return command

        chunk = max(1, s.dwell_steps)
        max_chunks = math.ceil(s.positioning_timeout_s / (chunk * self.step_s))
        for _ in range(max_chunks):
            self._run_loop(callback, chunk)
            if ready[0] >= s.dwell_steps:
                return
        raise MoveFault(f"positioning to {start_mm:.3f} mm did not settle within "
                        f"{s.positioning_timeout_s:g} s")

    # -- one move -----------------------------------------------------------------------------

    def plan_ahead(self, policy: Any, moves: Iterable[Move]) -> None:
        """Let an open-loop policy plan every move before the axis moves.

        The optimal move solves LPs (up to ~0.5 s per distance), far more than a control
        step; planned during the move's first step it would miss deadlines and stall the
        PLC's heartbeat. Baseline policies cache plans by the distance they read from the
        first observation, so that distance is computed here exactly as they will see it.
        """
        plan = getattr(policy, "plan", None)
        if not callable(plan):
            return
        zeros = np.zeros(self.task.deflection_history)
        for move in moves:
            tol = float(position_tolerance_mm(self.task, move.distance_mm))
            obs = make_observation(-move.distance_mm, 0.0, zeros, self.velocity_limit, tol, 0.0)
            self._tell_room(policy, move)
            plan(-position_error_from_observation(obs))

    def _tell_room(self, policy: Any, move: Move) -> None:
        """Tell a policy that plans (``set_move_rooms``) the room to the soft limit ahead of
        ``move``, from its planned start: the same value when planned ahead and when it
        starts, so the plan made ahead is the one played."""
        set_rooms = getattr(policy, "set_move_rooms", None)
        if callable(set_rooms):
            set_rooms(np.array([room_ahead_mm(self.config.limits, move.start_mm,
                                              move.distance_mm)]))

    def run_move(self, method: str, policy: Any, planned: Move) -> MoveRecord:
        """Position, run one move with ``policy`` and judge it; faults end up in the record.

        :param planned: the move; it starts where positioning ends (within a fraction of the
            position tolerance of ``planned.start_mm``) and goes ``planned.distance_mm``.
        """
        horizon = self.task.horizon_steps
        n_hist = self.task.deflection_history
        tol = float(position_tolerance_mm(self.task, planned.distance_mm))
        current = {"move": planned}
        rows: list[tuple[float, float, float, float, int]] = []
        commands: list[float] = []
        actions: list[float] = []
        inference: list[float] = []
        history = np.zeros(n_hist)
        lost = [0]
        recurrent: dict[str, Any] = {"state": None}
        held = [0.0]
        marks = {"target": False}
        first_cycle = [None]
        stats: list[LoopStats] = []
        reset = getattr(policy, "reset", None)

        def callback(state: AxisState, k: int) -> float:
            if first_cycle[0] is None:
                first_cycle[0] = state.plc_cycle
            reading = self.deflection.read(state)
            value = reading.deflection_mm
            if math.isfinite(value):
                lost[0] = 0
                held[0] = value
            else:
                lost[0] += 1
                if lost[0] > self.settings.max_lost_steps:
                    self._log_step(state, 0.0, reading)
                    raise MoveFault(f"deflection source {self.deflection.name!r} lost the "
                                    f"measurement for {lost[0]} control steps")
            if k > 0:  # the env's history is zeros at the reset, then one sample per step
                history[:-1] = history[1:]
                history[-1] = held[0]
            if k == 0:
                # The move goes the planned distance from where the axis is at its first step
                # (positioning left it within a fraction of the tolerance of the planned
                # start), so the distance a policy reads from its first observation is exactly
                # the one it planned ahead for (plan_ahead) on the axis's own clock.
                here = state.position_mm
                current["move"] = Move(planned.index, here, here + planned.distance_mm)
                self._event(state, "move_start", method=method, move=planned.index,
                            start_mm=here, target_mm=here + planned.distance_mm)
            move = current["move"]
            t = (state.plc_cycle - first_cycle[0]) * self.cycle_s
            rows.append((t, state.position_mm, state.velocity_mm_s, held[0], state.plc_cycle))
            error = state.position_mm - move.target_mm
            if not marks["target"] and abs(error) <= tol:
                marks["target"] = True
                self._event(state, "target", method=method, move=move.index, time_s=t)
            if k == horizon:  # the closing sample: the move is over, hold still
                self._log_step(state, 0.0, reading)
                return 0.0
            # The last command is the one applied during the previous step, as in the env.
            obs = make_observation(error, state.velocity_mm_s, history, self.velocity_limit,
                                   tol, commands[-1] if commands else 0.0)
            started = time.perf_counter()
            action, recurrent["state"] = policy.predict(
                obs[None], state=recurrent["state"], episode_start=np.array([k == 0]),
                deterministic=True)
            inference.append(time.perf_counter() - started)
            a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
            value_estimate = getattr(policy, "last_value", None)
            if not math.isfinite(a):
                self._log_step(state, 0.0, reading, obs, a, value_estimate)
                raise MoveFault(f"the {method} policy returned a non-finite action ({a})")
            a = min(max(a, -1.0), 1.0)
            command = self.axis.safe_command(a * self.velocity_limit, state)
            actions.append(a)
            commands.append(command)
            self._log_step(state, command, reading, obs, a, value_estimate)
            return command

        fault: str | None = None
        self._tell_room(policy, planned)
        try:
            self.position_to(planned.start_mm)
            self.deflection.reset()
            if callable(reset):
                reset()
            stats.append(self._run_loop(callback, horizon + 1))
        except MoveFault as err:
            fault = str(err)
        except SafetyError as err:
            fault = str(err)
        except DeviceError as err:
            fault = str(err)
            move = current["move"]
            self._stop_quietly()
            self._record_fault(method, move, fault)
            raise _LinkLost(self._record(method, move, rows, commands, actions, inference,
                                         fault, stats)) from err
        move = current["move"]
        if fault is not None:
            self._stop_quietly()
            self._record_fault(method, move, fault)
        record = self._record(method, move, rows, commands, actions, inference, fault, stats)
        if record.metrics is not None and record.metrics.success:
            self._event(self.axis.last_state, "settled", method=method, move=move.index,
                        settling_time_s=record.metrics.settling_time_s)
        self._event(self.axis.last_state, "move_end", method=method, move=move.index,
                    success=record.success, fault=fault)
        return record

    def _record_fault(self, method: str, move: Move, fault: str) -> None:
        log.warning("%s move %d: %s", method, move.index, fault)
        try:
            self._event(self.axis.last_state, "fault", method=method, move=move.index,
                        message=fault)
        except Exception as err:  # noqa: BLE001 - the log must not hide the fault
            log.warning("could not log the fault: %s", err)

    def _stop_quietly(self) -> None:
        """Command zero and disable; a dead link is left to the PLC's watchdog."""
        self._enabled = False
        try:
            self.axis.stop()
        except Exception as err:  # noqa: BLE001
            log.warning("could not stop the axis: %s", err)

    def _record(self, method: str, move: Move, rows: list, commands: list, actions: list,
                inference: list, fault: str | None, stats: list[LoopStats]) -> MoveRecord:
        arr = np.array(rows, dtype=np.float64).reshape(-1, 5)
        horizon = self.task.horizon_steps
        metrics = None
        # Commands take effect this many steps after they were sent (the residual vibration
        # starts once the last one has ended).
        lag_steps = self.axis.command_lead_cycles / self.config.timing.cycles_per_step
        if len(arr):
            if fault is None and len(arr) == horizon + 1:
                metrics = move_metrics(arr[:, 0], arr[:, 1], arr[:, 3], move.start_mm,
                                       move.target_mm, self.task, np.array(commands),
                                       command_lag_steps=lag_steps)
            else:
                # An aborted move is judged on what happened (and counts as failed).
                full = move_metrics(arr[:, 0], arr[:, 1], arr[:, 3], move.start_mm,
                                    move.target_mm, self.task, np.array(commands),
                                    command_lag_steps=lag_steps)
                metrics = dataclasses.replace(full, settling_time_s=math.inf, success=False)
        return MoveRecord(
            method=method, move=move, time_s=arr[:, 0], position_mm=arr[:, 1],
            velocity_mm_s=arr[:, 2], deflection_mm=arr[:, 3],
            command_mm_s=np.array(commands), action=np.array(actions),
            inference_s=np.array(inference), metrics=metrics, fault=fault,
            loop=stats[0] if stats else None)

    # -- many moves ---------------------------------------------------------------------------

    def run(self, policies: dict[str, Any], moves: Iterable[Move],
            progress: Callable[[str, int, MoveRecord], None] | None = None,
            result: RunResult | None = None) -> RunResult:
        """Every method over the same moves, method by method.

        :param policies: method name → policy (SB3 ``predict`` contract).
        :param moves: the moves (see :func:`plan_moves`).
        :param progress: called after each move with (method, move index, record).
        :param result: add to this result (e.g. several tables on one recording).
        """
        result = result or RunResult()
        try:
            # One real-time block for the whole session, not one per ControlLoop run: between
            # runs (positioning chunks, the move) a normal-priority main thread or a full
            # garbage collection (~200 ms with torch loaded) would stall the enabled axis.
            with realtime_process(self.settings.rt_priority):
                return self._run(policies, list(moves), progress, result)
        finally:
            last = self.axis.last_state
            result.cycles = last.plc_cycle if last is not None else 0

    def _run(self, policies: dict[str, Any], moves: list[Move],
             progress: Callable[[str, int, MoveRecord], None] | None,
             result: RunResult) -> RunResult:
        # Plan every baseline before the axis is enabled: an enabled axis must be commanded
        # every step (the PLC's watchdog), and the optimal move's LPs take seconds in total.
        lead_cycles = self.axis.command_lead_cycles
        for policy in policies.values():
            # A residual policy reads its plan as the axis times the commands (over ADS the
            # state it answers is half a step older than the command's start).
            set_lead = getattr(policy, "set_command_lead", None)
            if callable(set_lead):
                set_lead(lead_cycles)
            self.plan_ahead(policy, moves)
        for method, policy in policies.items():
            records = result.records.setdefault(method, [])
            self._event(self.axis.last_state, "method_start", method=method,
                        n_moves=len(moves))
            for move in moves:
                try:
                    record = self.run_move(method, policy, move)
                except _LinkLost as lost:
                    records.append(lost.record)
                    if progress:
                        progress(method, move.index, lost.record)
                    if not self._reconnect():
                        result.aborted = f"{method} move {move.index}: {lost.record.fault}"
                        return result
                    continue
                records.append(record)
                if progress:
                    progress(method, move.index, record)
                if record.fault is not None and self.settings.on_fault == "abort":
                    result.aborted = f"{method} move {move.index}: {record.fault}"
                    return result
        return result

    def _reconnect(self) -> bool:
        """Try to get the link back (only when continuing after faults)."""
        if self.settings.on_fault != "continue":
            return False
        inner = getattr(self.axis, "axis", None)
        reconnect = getattr(inner, "reconnect", None)
        if not callable(reconnect):
            return False
        try:
            reconnect()
        except Exception as err:  # noqa: BLE001 - DeviceError mostly
            log.warning("reconnect failed: %s", err)
            return False
        self._enabled = False
        return True


class _LinkLost(Exception):
    def __init__(self, record: MoveRecord) -> None:
        super().__init__(record.fault)
        self.record = record
