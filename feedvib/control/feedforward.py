"""The planned move as a feed-forward: what a residual policy adds its correction to.

A residual policy does not command the axis from scratch. At a move's start it plans the
time-optimal move on its MODEL (:class:`~feedvib.control.optimal.OptimalPlanner`, the rig or
surrogate it was trained for; with ``feedforward=robust`` the
:class:`~feedvib.control.robust_optimal.RobustOptimalPlanner`'s move, calm over ±``detune`` of
the model's frequencies) and, every control step, commands that plan's command plus a
learned correction::

    action = clip(planned_command / v_max + correction, −1, 1)

On the model the optimal plan alone is the physical limit (rest at the target, no residual
vibration); the robust one also rests there, a little later, and stays calm with the
frequencies off by ± the detune. The correction is there for what the model gets wrong:
another frequency or damping, a mode it lacks, commands that land a PLC cycle late. A
correction of 0 plays the plan, so a freshly initialised policy (whose mean action is ≈ 0)
starts at the planned move instead of at a random walk, and learning only has to keep the
moves that the plan already gets right.

With settle gains (``MovePlanner(settle=...)``, chosen by ``feedforward=auto``), the
:class:`~feedvib.control.settle.SettleRegulator` adds its command once the plan has ended:
active damping of the deflection the plan did not predict, for the ringing a plan for the
model leaves on a plant whose frequencies are off. The policy's correction comes on top.

The policy sees the task's observation (:mod:`feedvib.task`) followed by
:data:`FEATURE_NAMES`, the plan's view of the same step:

=====  ========================================  ==============================
index  quantity                                  scale
=====  ========================================  ==============================
F+0    planned command of this step              ÷ velocity limit
F+1    planned command of the next step          ÷ velocity limit
F+2    model's deflection as the sensor shows it ÷ :data:`~feedvib.task.DEFLECTION_SCALE_MM`
F+3    (position error − planned error)          ÷ the move's position tolerance
F+4    plan time left                            s
=====  ========================================  ==============================

(F = the task's observation size; all clipped to ±:data:`~feedvib.task.OBS_CLIP`.) The
deflection channel lags the plan by the sensor's latency and half a frame, as the measured one
does, so "measured − planned" is what the model did not predict.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.frequency_match import scaled_deflections_mm
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.plan_tracker import PlanTracker
from feedvib.control.robust_optimal import RobustOptimalPlanner
from feedvib.control.settle import SettleGains
from feedvib.control.shaped_plan import SHAPED_PLAN_KINDS, ShapedPlanner
from feedvib.errors import ConfigError
from feedvib.safety import LIMIT_MARGIN_MM
from feedvib.task import observation_size

FEATURE_NAMES = ("planned_command", "planned_next_command", "planned_deflection",
                 "deviation_from_plan", "plan_time_left_s")
"""The channels appended to the task's observation, in order."""
N_FEATURES = len(FEATURE_NAMES)
PLAN_KINDS = ("optimal", "robust", *SHAPED_PLAN_KINDS)
"""What a plan is: the time-optimal move on the model, the robust optimal move (at rest
on the model, calm on plants with the frequencies off by up to ± the detune), or a shaper's
trapezoid (:mod:`feedvib.control.shaped_plan`)."""
DEFAULT_DETUNE = 0.2
"""The robust plan's relative frequency half-band unless a policy's settings say otherwise
(``TrainConfig.feedforward_detune``)."""


def feedforward_observation_size(config: RigConfig) -> int:
    """Length of a residual policy's observation: the task's plus :data:`N_FEATURES`."""
    return observation_size(config.task) + N_FEATURES


@dataclass(frozen=True)
class PlannedMove:
    """One plan, tabulated per control step for the features (positive distance)."""

    commands_mm_s: np.ndarray
    """(N,) planned commands."""
    sensed_deflection_mm: np.ndarray
    """(≥ N+1,) the model's deflection as the sensor reports it after each step (step 0: the
    start), on until the sensor shows the plan's end (a lag of more than a step)."""
    position_error_mm: np.ndarray
    """(N+1,) planned position − target after each step."""
    scaled_deflection_mm: np.ndarray | None = None
    """(S, like ``sensed_deflection_mm``) the same with the model's frequencies multiplied by
    each of the settle gains' ``frequency_scales`` (None without them)."""

    @property
    def n_steps(self) -> int:
        return int(self.commands_mm_s.shape[0])


def _checked_lead(lead_cycles: int, cycles_per_step: int) -> int:
    """``lead_cycles`` as an int, or :class:`ConfigError` if it is not within one step."""
    if not 0 <= lead_cycles < cycles_per_step:
        raise ConfigError(f"a command lead of {lead_cycles} PLC cycles is not within one "
                          f"control step ({cycles_per_step} cycles)")
    return int(lead_cycles)


class MovePlanner:
    """Time-optimal (or robust optimal) plans on one model, cached per distance.

    :param config: the MODEL (nominal plant, limits, timing, sensors).
    :param distance_grid_mm: training draws its distances from this grid (see
        :func:`distance_grid_mm`); a distance within ``snap_mm`` of a grid value reuses that
        value's plan, so a training run solves each grid distance once.
    :param snap_mm: how close a distance must be to a grid value to share its plan.
    :param kind: one of :data:`PLAN_KINDS`: ``optimal`` plans with
        :class:`~feedvib.control.optimal.OptimalPlanner`, ``robust`` with
        :class:`~feedvib.control.robust_optimal.RobustOptimalPlanner` at ``detune``, a
        shaper's name (``zv`` …) with :class:`~feedvib.control.shaped_plan.ShapedPlanner`.
    :param detune: the robust plan's relative frequency half-band (``robust`` only).
    :param residual_mm: the vibration the robust plan may leave at the band's sampled plants,
        mm (``robust`` only; None: the planner's default, half the task's tolerance).
    :param settle: the gains of the regulator that damps what a plan leaves ringing once it
        has ended (:mod:`feedvib.control.settle`); None: the policy's correction alone.
    :param command_lead_cycles: PLC cycles from the state a command answers to the cycle
        the drive takes it up (``AxisBase.command_lead_cycles``; 0 in the training env).
        Each step's state is then that much earlier in the plan, so the planned deflection
        and position the features hold are taken that much earlier too.
    :raises ConfigError: an unknown kind, or a detune outside (0, 1) for ``robust``.
    """

    def __init__(self, config: RigConfig, distance_grid_mm: np.ndarray | None = None,
                 snap_mm: float = 1e-3, kind: str = "optimal",
                 detune: float = DEFAULT_DETUNE, settle: SettleGains | None = None,
                 command_lead_cycles: int = 0, residual_mm: float | None = None) -> None:
        if kind not in PLAN_KINDS:
            raise ConfigError(f"plan kind must be one of {', '.join(PLAN_KINDS)}, got {kind!r}")
        self.config = config
        self.kind = kind
        self.detune = float(detune)
        self.residual_mm = residual_mm
        self.settle = settle
        self.planner: OptimalPlanner
        if kind == "robust":
            self.planner = RobustOptimalPlanner(config, detune=self.detune,
                                                residual_mm=residual_mm)
        elif kind in SHAPED_PLAN_KINDS:
            self.planner = ShapedPlanner(config, kind)
        else:
            self.planner = OptimalPlanner(config)
        self.solve_s = 0.0
        """Wall time spent solving plans so far, s (a robust plan takes about a second)."""
        self.grid_mm = None if distance_grid_mm is None else np.sort(np.abs(distance_grid_mm))
        self.snap_mm = snap_mm
        timing = config.timing
        sensors = config.sensors
        # The newest frame at a step's end was exposed latency + (on average) half a frame
        # period before it: that is the plan cycle the measured deflection corresponds to.
        self.sensor_lag_cycles = int(round(
            (sensors.camera_latency_s + 0.5 / sensors.camera_fps) / timing.plc_cycle_s))
        self.cycles_per_step = timing.cycles_per_step
        self.command_lead_cycles = _checked_lead(command_lead_cycles, self.cycles_per_step)
        self._plans: dict[tuple[float, float], PlannedMove] = {}

    def with_settle(self, settle: SettleGains | None) -> MovePlanner:
        """This planner with other settle gains; it shares the plans solved so far."""
        other = copy.copy(self)
        other.settle = settle
        return other

    def with_command_lead(self, lead_cycles: int) -> MovePlanner:
        """This planner for an axis whose commands apply ``lead_cycles`` after the state they
        answer (its plans are tabulated anew from the solutions it shares with this one; a
        settle lead predicts that much further).

        :raises ConfigError: a lead of a control step or more.
        """
        if lead_cycles == self.command_lead_cycles:
            return self
        lead_cycles = _checked_lead(lead_cycles, self.cycles_per_step)
        settle = self.settle
        if settle is not None and settle.lead_s > 0:
            extra_s = (lead_cycles - self.command_lead_cycles) * self.config.timing.plc_cycle_s
            settle = dataclasses.replace(settle, lead_s=settle.lead_s + extra_s)
        other = copy.copy(self)  # the same solver, whose solutions are cached
        other.settle = settle
        other.command_lead_cycles = lead_cycles
        other._plans = {}
        return other

    def key(self, distance_mm: float) -> float:
        """The |distance| whose plan serves ``distance_mm`` (a grid value when close)."""
        d = abs(float(distance_mm))
        if self.grid_mm is not None and len(self.grid_mm):
            i = int(np.argmin(np.abs(self.grid_mm - d)))
            if abs(self.grid_mm[i] - d) <= self.snap_mm:
                return float(self.grid_mm[i])
        return round(d, 6)

    def plan(self, distance_mm: float, room_mm: float | None = None) -> PlannedMove:
        """The plan for ``|distance_mm|`` (positive direction); solved once per key and room.

        :param room_mm: the room from the start to the soft limit ahead
            (:func:`room_ahead_mm`); None: the worst case, the target
            :data:`LIMIT_MARGIN_MM` inside a limit (training's grid plans).
        """
        key = self.key(distance_mm)
        room = key + LIMIT_MARGIN_MM if room_mm is None else max(float(room_mm),
                                                                 key + LIMIT_MARGIN_MM)
        cache_key = (key, round(room, 3))
        scales = () if self.settle is None else self.settle.frequency_scales
        known = self._plans.get(cache_key)
        if known is not None and (not scales or known.scaled_deflection_mm is not None):
            return known
        if key == 0.0:
            move = PlannedMove(np.zeros(0), np.zeros(1), np.zeros(1),
                               np.zeros((len(scales), 1)) if scales else None)
        else:
            started = time.perf_counter()
            solved = self.planner.solve(key, room_mm=room)
            self.solve_s += time.perf_counter() - started
            k = self.cycles_per_step
            lead = self.command_lead_cycles
            boundaries = np.arange(solved.n_steps + 1) * k
            # The sensor shows the plan's last cycle this many steps after its end.
            after = -(-(lead + self.sensor_lag_cycles) // k)
            cycles = np.arange(solved.n_steps + 1 + after) * k - lead - self.sensor_lag_cycles
            sensed = _sensed(solved.deflection_mm, cycles)
            scaled = None
            if scales:
                per_cycle = scaled_deflections_mm(self.config, solved.commands_mm_s,
                                                  np.array(scales), int(cycles[-1]))
                scaled = np.stack([_sensed(row, cycles) for row in per_cycle])
            # The position between step boundaries, linearly (the features only).
            position = np.interp(boundaries - lead, boundaries, solved.states[:, 0])
            move = PlannedMove(solved.commands_mm_s.copy(), sensed, position - key, scaled)
        self._plans[cache_key] = move
        return move

    def plan_all(self, distances_mm: np.ndarray) -> None:
        """Solve every distance's plan now (before a real-time loop or a training run)."""
        for d in np.asarray(distances_mm, dtype=np.float64).reshape(-1):
            self.plan(float(d))


def _sensed(deflection_mm: np.ndarray, cycles: np.ndarray) -> np.ndarray:
    """A per-cycle deflection as the sensor shows it at each of ``cycles`` (0 before the
    start, the last value after the end)."""
    sensed = deflection_mm[np.clip(cycles, 0, len(deflection_mm) - 1)]
    return np.where(cycles < 0, 0.0, sensed)


def planner_for(config: RigConfig, train: Mapping[str, Any] | None,
                distance_grid_mm: np.ndarray | None = None) -> MovePlanner | None:
    """The planner a policy trained with these settings corrects, on ``config`` (its model).

    :param config: the model the policy was trained for.
    :param train: its training settings (a policy file's ``train`` document or
        ``TrainConfig.to_dict()``); files from before the feed-forward have none.
    :param distance_grid_mm: the training grid (None when deployed: every move its own plan).
    :return: None for a policy that commands the axis alone (``feedforward=none``).
    :raises ConfigError: an unknown feed-forward kind (``auto`` must have been resolved by
        :func:`feedvib.train.settle_choice.choose_feedforward`), a bad detune or bad settle
        gains.
    """
    settings = train or {}
    kind = settings.get("feedforward", "none")
    if kind == "none":
        return None
    # Only robust plans read the detune; files from before it was a setting are never robust.
    detune = settings.get("feedforward_detune", DEFAULT_DETUNE)
    # 0 (and files from before the setting): the robust planner's own default.
    residual = float(settings.get("feedforward_residual_mm", 0.0)) or None
    # Files from before the settle regulator have no gains: it stays off for them.
    damping = float(settings.get("settle_damping", 0.0))
    settle = (SettleGains.for_model(config, damping,
                                    float(settings.get("settle_bandwidth_per_s", 0.0)),
                                    bool(settings.get("settle_lead", False)),
                                    float(settings.get("settle_lead_fraction", 1.0)),
                                    # Files from before it act at the model's frequency.
                                    bool(settings.get("settle_adapt", False)))
              if damping > 0 else None)
    return MovePlanner(config, distance_grid_mm, kind=kind, detune=float(detune),
                       settle=settle, residual_mm=residual)


def distance_grid_mm(config: RigConfig, n: int) -> np.ndarray:
    """``n`` move distances spaced evenly in log between the task's shortest and longest
    move (the longest cut to the soft-limit span, as the env draws them)."""
    task, lim = config.task, config.limits
    longest = min(task.max_move_mm, lim.soft_max_mm - lim.soft_min_mm - 2.0)
    shortest = min(task.min_move_mm, longest)
    if n <= 1 or shortest == longest:
        return np.array([longest])
    return np.geomspace(shortest, longest, n)


class FeedforwardPolicy:
    """A residual policy behind SB3's ``predict`` contract: plan + the inner policy's
    correction.

    :param inner: the correction policy (an SB3 model, or a deployed
        :class:`~feedvib.evaluate.inference.LstmPolicy`) on the extended observation.
    :param planner: the plans (on the model the policy was trained for).
    :param batch_size: envs per ``predict`` call (another size is taken at a batch start).
    """

    name = "rl"

    def __init__(self, inner: Any, planner: MovePlanner, batch_size: int = 1) -> None:
        self.inner = inner
        self.planner = planner
        self.tracker = PlanTracker(planner, batch_size)
        self.last_input: np.ndarray | None = None
        """The inner policy's input of the last call: the observations with the plan's view."""
        self.move_rooms_mm: np.ndarray | None = None
        """(B,) the room to the soft limit ahead of every env's next move (None: unknown)."""

    @property
    def obs_dim(self) -> int:
        """Length of the task observation this policy takes (the inner one's, less the
        plan's channels)."""
        return int(self.inner.obs_dim) - N_FEATURES

    @property
    def last_value(self) -> float:
        return getattr(self.inner, "last_value", math.nan)

    def set_command_lead(self, lead_cycles: int) -> None:
        """Track the plan on an axis whose commands apply ``lead_cycles`` PLC cycles after
        the state they answer (:attr:`AxisBase.command_lead_cycles`; before planning ahead).

        :raises ConfigError: a lead of a control step or more.
        """
        planner = self.planner.with_command_lead(int(lead_cycles))
        if planner is not self.planner:
            self.planner = planner
            self.tracker = PlanTracker(planner, self.tracker.batch_size)

    def set_move_rooms(self, room_mm: np.ndarray | None) -> None:
        """Plan the next moves for this room to the soft limit ahead, one per env
        (:func:`room_ahead_mm`; the runner knows where a move starts, the observation does
        not); None: the worst case again."""
        self.move_rooms_mm = None if room_mm is None else np.asarray(room_mm, float).reshape(-1)

    def plan(self, distance_mm: float) -> np.ndarray:
        """Solve a move's plan ahead of a real-time loop (:meth:`Runner.plan_ahead`), for
        the first env's room (:meth:`set_move_rooms`)."""
        room = None if self.move_rooms_mm is None else float(self.move_rooms_mm[0])
        return self.planner.plan(distance_mm, room).commands_mm_s

    def reset(self) -> None:
        reset = getattr(self.inner, "reset", None)
        if callable(reset):
            reset()

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        obs = np.asarray(observation, dtype=np.float32)
        obs = obs.reshape(1, -1) if obs.ndim == 1 else obs
        starts = (np.ones(len(obs), dtype=bool) if episode_start is None
                  else np.asarray(episode_start, dtype=bool).reshape(-1))
        if len(obs) != self.tracker.batch_size:
            if not starts.all():
                raise ValueError(f"a batch of {len(obs)} moves in the middle of "
                                 f"{self.tracker.batch_size}: start them all together")
            self.tracker = PlanTracker(self.planner, len(obs))
        if starts.any():
            rooms = self.move_rooms_mm
            if rooms is not None and len(rooms) != len(obs):
                raise ValueError(f"{len(rooms)} move rooms for a batch of {len(obs)}")
            self.tracker.start(obs, np.flatnonzero(starts), rooms)
        extended = self.last_input = self.tracker.features(obs)
        correction, state = self.inner.predict(extended, state=state, episode_start=starts,
                                               deterministic=deterministic)
        action = self.tracker.action(np.asarray(correction, dtype=np.float64).reshape(-1))
        return action.astype(np.float32).reshape(-1, 1), state
