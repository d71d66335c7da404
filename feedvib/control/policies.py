"""Input shapers, the unshaped move and the optimal move as SB3-style policies.

Every class here has Stable-Baselines3's prediction contract::

    actions, state = policy.predict(observation, state=None, episode_start=None,
                                    deterministic=False)

on batched observations ``(n_envs, obs_dim)`` (a single ``(obs_dim,)`` observation works too)
returning actions in [−1, 1] (= command / velocity limit), so that one evaluator scores a
trained agent and these baselines alike. They are open-loop: at an episode's start a policy
reads the distance to go from the observation (``−(position − goal)``, see
:func:`feedvib.task.position_error_from_observation`), plans its command sequence on its
MODEL (a :class:`~feedvib.config.RigConfig`, which may differ from the true plant — that is
what the robustness tests vary), and then plays it, one command per step, 0 after the end.

Methods (:data:`METHODS`):

* ``zv``, ``zvd``, ``mzv``, ``ei``, ``2hump-ei``, … (every shaper of
  :data:`~feedvib.control.shapers.SHAPER_DEFS`): the shaper applied as practitioners apply
  it, to an acceleration-limited trapezoid whose acceleration is chosen on the model
  (:class:`ProfileShaperPolicy`, :mod:`feedvib.control.profiles`);
* ``best-shaper``: the shaper :mod:`feedvib.control.recommend` picks for the model's
  frequency band, applied the same way;
* ``trapezoid``: the unshaped trapezoid at its best acceleration on the model;
* ``zv-step``, ``zvd-step``, ``mzv-step``, ``ei-step``: a shaper applied to the velocity STEP
  at the limit (:class:`ShaperPolicy`; far more timing-sensitive, kept for comparison);
* ``unshaped``: the velocity step; ``optimal``: the model-based time-optimal move;
  ``optimal-robust``: the time-optimal move that leaves the model calm with its mode
  frequencies anywhere in ±δ (δ: :data:`ROBUST_DETUNE`, or the model's band where wider).

The recurrent ``state`` is a :class:`SequenceState` carrying every env's plan and step
counter; pass back what ``predict`` returned, and ``None`` or ``episode_start=True`` to
start over.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from feedvib.config import RigConfig
from feedvib.control.moves import (
    discrete_shaper,
    model_plant,
    shape_commands,
    trim_to_distance,
    unshaped_commands,
)
from feedvib.control.optimal import OptimalPlanner
from feedvib.control.profiles import choose_accel, profile_move
from feedvib.control.robust_optimal import RobustOptimalPlanner
from feedvib.control.shapers import SHAPER_TYPES, Shaper, design_shaper
from feedvib.errors import ConfigError, InputError
from feedvib.plant.params import PlantBatchParams
from feedvib.task import position_error_from_observation

STEP_SHAPERS = ("zv", "zvd", "mzv", "ei")
"""Shapers also offered applied to the velocity step, as ``<name>-step``."""
STEP_SUFFIX = "-step"
BEST_SHAPER = "best-shaper"
TRAPEZOID = "trapezoid"
OPTIMAL_ROBUST = "optimal-robust"
ROBUST_DETUNE = 0.2
"""Default half-width of ``optimal-robust``'s frequency band: the ±20 % a structure drifts by
(payload, tool, temperature) that the policy trains for (``TrainConfig.mode_freq_margin``)
and the robustness tables detune. A fit's own interval (±1 % at most) is far narrower:
planned for it, the move settled 0–38 % of the moves 20 % off on six family axes."""
METHODS = ("unshaped", TRAPEZOID, *SHAPER_TYPES, BEST_SHAPER,
           *(k + STEP_SUFFIX for k in STEP_SHAPERS), "optimal", OPTIMAL_ROBUST)
"""Method names :func:`make_policy` knows."""
COMPARE_METHODS = ("unshaped", "zv", "zvd", "mzv", "ei", "2hump-ei", BEST_SHAPER, "zv-step",
                   "zvd-step", "optimal", OPTIMAL_ROBUST)
"""The default of ``feedvib sim compare``: the main shapers on the trapezoid, the recommended
one, two step-based ones for contrast, and the optimal move, nominal and robust."""


@dataclass
class SequenceState:
    """Per-env plan of an open-loop policy."""

    commands_mm_s: np.ndarray
    """(n_envs, L) planned commands, zero-padded."""
    step: np.ndarray
    """(n_envs,) index of the next command to play."""


class SequencePolicy:
    """Base class: plans a command sequence per distance and plays it.

    :param config: the MODEL the policy plans on (velocity limit, timing, plant).
    """

    name = "sequence"

    def __init__(self, config: RigConfig) -> None:
        self.config = config
        self.velocity_mm_s = config.limits.velocity_mm_s
        self._plans: dict[tuple[float, float | None], np.ndarray] = {}
        self.move_rooms_mm: np.ndarray | None = None
        """(n_envs,) the room to the soft limit ahead of every env's next move, where the
        caller knows it (:meth:`set_move_rooms`); None: unknown."""

    def set_move_rooms(self, room_mm: np.ndarray | None) -> None:
        """Plan the next moves for this room to the soft limit ahead, one per env
        (``feedforward.room_ahead_mm``); None: unknown again. Only plans that respect the
        safety envelope (the optimal moves) read it."""
        self.move_rooms_mm = None if room_mm is None else np.asarray(room_mm, float).reshape(-1)

    def plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        """The command sequence (mm/s per control step) for a signed distance; cached.

        :param room_mm: the room to the soft limit ahead; None: the first env's
            :meth:`set_move_rooms`, or unknown.
        """
        if room_mm is None and self.move_rooms_mm is not None:
            room_mm = float(self.move_rooms_mm[0])
        key = (round(float(distance_mm), 6), None if room_mm is None else round(room_mm, 3))
        if key not in self._plans:
            self._plans[key] = np.asarray(self._plan(key[0], room_mm), dtype=np.float64)
        return self._plans[key]

    def _plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        raise NotImplementedError

    def predict(self, observation: np.ndarray, state: SequenceState | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = False
                ) -> tuple[np.ndarray, SequenceState]:
        """Next actions for a batch of observations (SB3's contract; always deterministic).

        :param observation: (n_envs, obs_dim) or (obs_dim,) observations.
        :param state: what the previous call returned, or None at the first step.
        :param episode_start: (n_envs,) bool, True where an episode starts with this
            observation (envs then re-plan from the distance they see).
        :returns: actions of shape (n_envs, 1) (or (1,) for a single observation) and the
            new state.
        """
        obs = np.asarray(observation)
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        n_envs = obs.shape[0]
        if state is None or state.step.shape[0] != n_envs:
            starting = np.ones(n_envs, dtype=bool)
            state = SequenceState(np.zeros((n_envs, 0)), np.zeros(n_envs, dtype=np.int64))
        else:
            starting = (np.zeros(n_envs, dtype=bool) if episode_start is None
                        else np.asarray(episode_start, dtype=bool).reshape(n_envs))
            state = SequenceState(state.commands_mm_s.copy(), state.step.copy())
        if starting.any():
            distance = -position_error_from_observation(obs[starting])
            if not np.isfinite(distance).all():
                raise InputError("observation holds a non-finite position error")
            rooms = self.move_rooms_mm
            if rooms is not None and len(rooms) != n_envs:
                raise InputError(f"{len(rooms)} move rooms for a batch of {n_envs}")
            plans = [self.plan(d, None if rooms is None else float(rooms[row]))
                     for d, row in zip(distance, np.flatnonzero(starting), strict=True)]
            width = max([state.commands_mm_s.shape[1], *(len(p) for p in plans)])
            commands = np.pad(state.commands_mm_s,
                              ((0, 0), (0, width - state.commands_mm_s.shape[1])))
            for row, plan in zip(np.flatnonzero(starting), plans, strict=True):
                commands[row] = 0.0
                commands[row, :len(plan)] = plan
            state.commands_mm_s = commands
            state.step[starting] = 0
        # Past the end of its plan an env gets 0 (the padding column).
        padded = np.pad(state.commands_mm_s, ((0, 0), (0, 1)))
        command = padded[np.arange(n_envs), np.minimum(state.step, padded.shape[1] - 1)]
        state.step += 1
        actions = np.clip(command / self.velocity_mm_s, -1.0, 1.0).astype(np.float32)[:, None]
        return (actions[0] if single else actions), state


class UnshapedPolicy(SequencePolicy):
    """The velocity step at the limit (ends exactly at the target on the model)."""

    name = "unshaped"

    def __init__(self, config: RigConfig) -> None:
        super().__init__(config)
        self._plant = model_plant(config)

    def _plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        v, dt = self.velocity_mm_s, self.config.timing.control_step_s
        return trim_to_distance(lambda d: unshaped_commands(d, v, dt), distance_mm, self._plant)


def mode_taps(config: RigConfig, shapers: list[Shaper], realisation: str = "matched"
              ) -> np.ndarray:
    """Taps at the control step of shapers (one per mode), realised and convolved."""
    dt = config.timing.control_step_s
    taps = np.ones(1)
    for s in shapers:
        taps = np.convolve(taps, discrete_shaper(s, dt, realisation, config.timing.plc_cycle_s))
    return taps


class ShaperPolicy(SequencePolicy):
    """The velocity STEP at the limit convolved with an input shaper (method ``<kind>-step``).

    :param config: the model; without ``shaper`` one shaper of ``kind`` is designed per mode
        of the model (frequency and damping from the rig file) and they are convolved.
    :param kind: a registered positive shaper, e.g. ``zv`` or ``zvd``.
    :param shaper: a given shaper instead (then only it is used).
    :param realisation: how impulses between control steps are realised
        (:func:`feedvib.control.moves.discrete_shaper`).
    """

    def __init__(self, config: RigConfig, kind: str = "zv", shaper: Shaper | None = None,
                 realisation: str = "matched") -> None:
        super().__init__(config)
        shapers = [shaper] if shaper is not None else [
            design_shaper(kind, m.freq_hz, m.damping) for m in config.modes]
        self.shapers = tuple(shapers)
        self.taps = mode_taps(config, shapers, realisation)
        self.name = shapers[0].kind + STEP_SUFFIX
        self._plant = model_plant(config)

    def _plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        v, dt = self.velocity_mm_s, self.config.timing.control_step_s
        return trim_to_distance(
            lambda d: shape_commands(unshaped_commands(d, v, dt), self.taps), distance_mm,
            self._plant)


class ProfileShaperPolicy(SequencePolicy):
    """A shaper applied to an acceleration-limited trapezoid (:mod:`~feedvib.control.profiles`).

    The acceleration is chosen on the model at the first plan (:func:`~feedvib.control.
    profiles.choose_accel`: the fastest settled moves that keep the drive out of saturation),
    unless given.

    :param config: the model; without ``shapers`` one ``kind`` shaper per mode, convolved.
    :param kind: a key of :data:`~feedvib.control.shapers.SHAPER_DEFS`, or ``trapezoid``
        for no shaper.
    :param shapers: given shapers (one per mode) instead.
    :param accel_mm_s2: the profile's acceleration (default: chosen on the model).
    :param jerk_steps: > 1 for an S-curve whose acceleration ramps over that many steps.
    :param name: the method name (default ``kind``).
    """

    def __init__(self, config: RigConfig, kind: str = "zv",
                 shapers: list[Shaper] | None = None, realisation: str = "matched",
                 accel_mm_s2: float | None = None, jerk_steps: int = 1,
                 name: str | None = None) -> None:
        super().__init__(config)
        if shapers is None:
            shapers = [] if kind == TRAPEZOID else [
                design_shaper(kind, m.freq_hz, m.damping) for m in config.modes]
        self.shapers = tuple(shapers)
        self.taps = mode_taps(config, list(shapers), realisation)
        self.name = name or kind
        self.jerk_steps = jerk_steps
        self._accel = accel_mm_s2
        self._plant = model_plant(config)

    @property
    def accel_mm_s2(self) -> float:
        """The profile's acceleration, mm/s² (chosen on the model when first asked)."""
        if self._accel is None:
            self._accel = choose_accel(self.config, self.taps, self._plant,
                                       jerk_steps=self.jerk_steps)
        return self._accel

    def _plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        return profile_move(self.config, distance_mm, self.accel_mm_s2, self.taps, self._plant,
                            self.jerk_steps)


def best_shaper_policy(config: RigConfig, detune: float | None = None) -> ProfileShaperPolicy:
    """Method ``best-shaper``: the shaper :func:`~feedvib.control.recommend.
    recommend_for_config` picks for the model's band, on the trapezoid."""
    from feedvib.control.recommend import recommend_for_config

    rec = recommend_for_config(config, detune)
    policy = ProfileShaperPolicy(config, rec.best.kind, list(rec.best.shapers), name=BEST_SHAPER)
    policy.recommendation = rec  # type: ignore[attr-defined]
    return policy


class OptimalPolicy(SequencePolicy):
    """The model-based time-optimal move (:mod:`feedvib.control.optimal`).

    The observation does not say where the move is, so the policy can not know how close
    its target lies to a soft limit, where the safety envelope would clamp a fast arrival
    (and the clamped move rings). Unless told the room ahead (:meth:`set_move_rooms`, as the
    runner and ``run_moves`` tell it), it plans every move as if its target were
    ``limit_margin_mm`` inside a soft limit — the env draws targets at least 1 mm inside —
    which on the reference rig costs one extra control step on about a third of the
    distances, and more on an axis that brakes slowly; ``limit_margin_mm=None`` ignores the
    envelope. Told the room, it plans the move solved with its start known
    (``OptimalPlanner.solve(d, start_mm=...)``, less 1 mm), the physical limit of a move on
    its model.

    :param config: the model.
    :param params: one rig's plant parameters to plan on instead of the rig file's (e.g.
        the true plant, for the physical limit of a move).
    :param limit_margin_mm: assumed distance of every target from the soft limit ahead, mm.
    """

    name = "optimal"

    def __init__(self, config: RigConfig, params: PlantBatchParams | None = None,
                 limit_margin_mm: float | None = 1.0) -> None:
        super().__init__(config)
        self.planner = OptimalPlanner(config, params)
        self.limit_margin_mm = limit_margin_mm

    def _plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        if self.limit_margin_mm is None:
            return self.planner.solve(distance_mm).commands_mm_s
        worst = abs(distance_mm) + self.limit_margin_mm
        room = worst if room_mm is None else max(room_mm, worst)
        return self.planner.solve(distance_mm, room_mm=room).commands_mm_s


class RobustOptimalPolicy(OptimalPolicy):
    """Method ``optimal-robust``:
    :class:`~feedvib.control.robust_optimal.RobustOptimalPlanner` over ±:data:`ROBUST_DETUNE`
    of the model's frequencies, or over the model's band where that is wider.

    :param detune: relative half-width of the band instead.
    """

    name = OPTIMAL_ROBUST

    def __init__(self, config: RigConfig, detune: float | None = None,
                 limit_margin_mm: float | None = 1.0) -> None:
        super().__init__(config, limit_margin_mm=limit_margin_mm)
        if detune is None:
            from feedvib.control.recommend import bands_from_config

            detune = max([ROBUST_DETUNE] + [max(b.high_hz / b.freq_hz - 1, 1 - b.low_hz / b.freq_hz)
                                            for b in bands_from_config(config)])
        self.planner = RobustOptimalPlanner(config, detune)


class ReplayPolicy(SequencePolicy):
    """Plays one fixed command sequence in every episode, whatever the distance it sees.

    For plans made with knowledge the observation does not carry, such as the absolute start
    that the envelope-aware optimal move needs (``OptimalPlanner.solve(d, start_mm=...)``).

    :param config: the rig (for the velocity limit that scales the actions).
    :param commands_mm_s: the sequence, one command per control step.
    """

    name = "replay"

    def __init__(self, config: RigConfig, commands_mm_s: np.ndarray) -> None:
        super().__init__(config)
        self.commands_mm_s = np.asarray(commands_mm_s, dtype=np.float64)

    def plan(self, distance_mm: float, room_mm: float | None = None) -> np.ndarray:
        return self.commands_mm_s


def make_policy(method: str, config: RigConfig) -> SequencePolicy:
    """A baseline policy by name (see :data:`METHODS` and the module docstring).

    :param method: the method name (case-insensitive).
    :param config: the model the policy plans on.
    :raises ConfigError: unknown method.
    """
    key = method.lower()
    if key == "unshaped":
        return UnshapedPolicy(config)
    if key in SHAPER_TYPES or key == TRAPEZOID:
        return ProfileShaperPolicy(config, kind=key)
    if key == BEST_SHAPER:
        return best_shaper_policy(config)
    if key.endswith(STEP_SUFFIX) and key[:-len(STEP_SUFFIX)] in STEP_SHAPERS:
        return ShaperPolicy(config, kind=key[:-len(STEP_SUFFIX)])
    if key == "optimal":
        return OptimalPolicy(config)
    if key == OPTIMAL_ROBUST:
        return RobustOptimalPolicy(config)
    raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
