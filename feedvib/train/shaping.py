"""Potential-based reward shaping for training on the sparse feed-drive reward.

The task's reward is −1 per step outside the goal and 0 inside (docs/design.md §4). A fresh policy
commands about zero velocity and never reaches the goal by chance, so every return is
−horizon and PPO sees no gradient. Shaping with a potential Φ (Ng, Harada & Russell 1999)

    r' = r + γ·Φ(s') − Φ(s)

changes no optimal policy of the discounted task but rewards progress at every step. The
best potential is the optimal value itself, −(steps still to spend outside the goal); Φ is a
cheap estimate of it from the observation:

    Φ(s) = −w_p·|e|/(v_max·Δt) − w_e·ln(1 + |e|/e_tol) − w_y·ln(1 + max|y|/y_tol)

The first term counts the control steps the axis needs at full speed to cover the position
error ``e``: a lower bound on the steps to go, like an admissible A* heuristic. It barely
tells 1 mm from 0.1 mm, so the second term, logarithmic in the error over the smallest
position tolerance ``e_tol``, rewards the last millimetre (each halving of the error is worth
the same). The third prices the vibration: a mode left alone decays exponentially, so the
time it needs to fall from ``max|y|`` (the last deflection samples) to the tolerance
``y_tol`` grows with the logarithm of their ratio.

Shaping is policy-invariant, which cuts both ways: while the exploration noise keeps the
training episodes out of the goal (the task's reward is then −1 everywhere), the shaped
return telescopes to −Φ(s₀) and prefers no policy at all; the deterministic policy drifts
away from the target again after reaching it. Two remedies: anneal the noise until the
training episodes reach the goal (:class:`~feedvib.train.callbacks.ExplorationSchedule`),
and/or shape with γ_shape = 1 (``TrainConfig.shaping_gamma``), which under the learner's
γ < 1 amounts to a dense cost of about (1 − γ)·|Φ| per step, no longer invariant but
minimal at the settled goal.

The time-like form (``form="max"``, ``TrainConfig.shaping_form``) estimates the steps to
settle as the longer of travelling and calming down, plus the last tolerances:

    Φ(s) = −max(w_p·|e|/(v_max·Δt), w_y·ln⁺(max|y|/y_tol)) − w_e·ln⁺(|e|/tol)

with ln⁺ x = ln max(1, x) and ``tol`` the move's own position tolerance (the observation's
fine channel): inside the goal Φ is the fraction of a step it takes to travel the rest. Under γ_shape = 1 the sum form's
dense cost also prices the deflection while the axis is still travelling — the ringing of a
brisk start, which a good stop cancels anyway — and the error below the move's tolerance;
the max form prices neither. This matters because the training episodes practically never
reach the goal (−148…−150 per 150 steps): exploration noise of σ ≥ e⁻⁴ of full speed
(7 mm/s) alone rings the attachment past the 0.05 mm tolerance, so the task's reward is −1
throughout and the learner optimises the shaped part only: Σγᵗ|Φ(sₜ)|.

Neither remedy makes the final policy fast. The dense cost of γ_shape = 1 prices the
vibration and the error at every step, so it rewards braking gently and creeping into the
tolerance — on the demo's rig 1.8× the optimal move's settling time. The shaping is a
crutch for finding the goal at all; once the training episodes reach it, fading Φ out
(:attr:`PotentialShaping.weight` falling to 0, ``TrainConfig.shaping_fade_start_steps``,
:class:`~feedvib.train.callbacks.ShapingSchedule`) leaves the task's own objective, the
number of steps outside the goal.

One term is not a potential: the arrival cost (``TrainConfig.arrival_vibration_weight``,
:class:`PotentialShaping`) charges each episode w_a × its residual vibration, docs/design.md §7's
peak deflection once the position is inside its tolerance. The task's reward does not see
how hard the axis brakes inside the tolerance, and a fast stop brakes hardest right there;
with the cost the policy calms the mode before it arrives (on the demo's surrogate: residual
95–98 % below the unshaped move's instead of 70 %, for 5–10 % more settling time).

The shaped reward may be multiplied by a constant ``scale`` (no optimal policy changes
either). It is 1 by default: in the tuning runs behind the defaults a scale of 0.1 (with a
higher learning rate) had learned nothing after 100,000 steps while 1 reached 90 % success. The episode statistics
the env reports (``info["episode"]``, ``is_success``, ``settling_time_s``) stay those of the
unshaped task: success and settling time are always judged on the real reward.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from feedvib.config import RigConfig
from feedvib.task import DEFLECTION_SCALE_MM, FINE_ERROR_INDEX, POSITION_SCALE_MM

FORMS = ("sum", "max")
"""How :func:`potential` combines its terms (see the module docstring)."""


def potential(obs: np.ndarray, config: RigConfig, position_weight: float,
              vibration_weight: float, precision_weight: float = 0.0,
              form: str = "sum", precision_fraction: float = 1.0) -> np.ndarray:
    """Φ of feed-drive observations (…, 4 + history), see the module docstring.

    :param obs: observations as :func:`feedvib.task.make_observation` builds them (scaled
        position error at index 0, deflection samples at 2 … 2 + history, the error over the
        move's tolerance at :data:`~feedvib.task.FINE_ERROR_INDEX`).
    :param config: the rig (velocity limit, control step, task tolerances).
    :param position_weight: w_p.
    :param vibration_weight: w_y.
    :param precision_weight: w_e.
    :param form: ``"sum"`` or ``"max"`` (the time-like form).
    :param precision_fraction: ``max`` form only: the precision term counts the error above
        this fraction of the move's tolerance (1: the tolerance itself, so that anywhere inside
        it is as good as the centre; below 1 the policy is pulled further in, which leaves a
        margin against drifting out).
    """
    task = config.task
    obs = np.asarray(obs, dtype=np.float64)
    error_mm = np.abs(obs[..., 0]) * POSITION_SCALE_MM
    vibration_mm = window_peak_mm(obs, config)
    steps_to_go = error_mm / (config.limits.velocity_mm_s * config.timing.control_step_s)
    if form == "max":
        # Steps to settle ≈ the longer of travelling and calming down, plus the last
        # tolerances; inside the goal only the travel's fraction of a step is left
        # (ln⁺ x = ln max(1, x)).
        travel = position_weight * steps_to_go
        calming = vibration_weight * np.log(np.maximum(vibration_mm / task.vibration_tol_mm,
                                                       1.0))
        within = np.abs(obs[..., FINE_ERROR_INDEX])  # |e| / the move's tolerance, ≤ OBS_CLIP
        return -(np.maximum(travel, calming)
                 + precision_weight * np.log(np.maximum(within / precision_fraction, 1.0)))
    return -(position_weight * steps_to_go
             + precision_weight * np.log1p(error_mm / task.position_tol_min_mm)
             + vibration_weight * np.log1p(vibration_mm / task.vibration_tol_mm))


def window_peak_mm(obs: np.ndarray, config: RigConfig) -> np.ndarray:
    """max |deflection| over the observation's deflection samples, mm."""
    history = config.task.deflection_history
    return np.max(np.abs(np.asarray(obs)[..., 2:2 + history]), axis=-1) * DEFLECTION_SCALE_MM


class PotentialShaping(VecEnvWrapper):
    """Rewards ``scale·(r + weight·(γ·Φ(s') − Φ(s)) − w_a·Δpeak)`` for a feed-drive VecEnv.

    ``Δpeak`` is the growth, at this step, of the peak |deflection| since the position first
    entered its tolerance, so each episode pays ``w_a·residual vibration`` of docs/design.md §7
    once, spread over the steps that set it. (The peak is over each observation's deflection
    samples, :func:`window_peak_mm`, so the last samples before the arrival count too.)
    Unlike Φ it is a cost, not a potential: it changes the optimal policy, on purpose. The
    task's reward does not mind how hard the axis brakes inside the tolerance, §7's residual
    does, and a time-optimal stop brakes hardest at the very end (the optimal move's residual
    is only ~70 % below an unshaped stop's). A cost per step inside the tolerance would be
    the obvious alternative; it teaches the policy to stay just outside (15 % success in a
    600k-step run with 1 per step and mm), because the training episodes, rung by the
    exploration noise, never reach the goal's 0 reward that would outweigh it.

    At an episode's end ``s'`` is the terminal observation, not the next episode's first.
    :attr:`weight` (1 at the start) may be changed between steps, e.g. faded to 0 by
    :class:`~feedvib.train.callbacks.ShapingSchedule`; both potentials of a step are then
    weighted alike, so the term stays a difference of one potential. It does not scale the
    arrival cost.

    :param venv: a VecEnv with feed-drive observations (not frame-stacked).
    :param gamma: the learner's discount factor.
    :param position_weight: w_p of :func:`potential`.
    :param vibration_weight: w_y of :func:`potential`.
    :param config: the rig (velocity limit, control step, task tolerances).
    :param scale: factor applied to the shaped reward.
    :param precision_weight: w_e of :func:`potential`.
    :param form: how :func:`potential` combines its terms (:data:`FORMS`).
    :param precision_fraction: see :func:`potential`.
    :param arrival_weight: w_a, cost per mm of residual vibration (0: none).
    """

    def __init__(self, venv: VecEnv, config: RigConfig, gamma: float, position_weight: float,
                 vibration_weight: float, scale: float = 1.0,
                 precision_weight: float = 0.0, form: str = "sum",
                 precision_fraction: float = 1.0, arrival_weight: float = 0.0) -> None:
        super().__init__(venv)
        self.precision_fraction = precision_fraction
        self.arrival_weight = arrival_weight
        self.form = form
        self.precision_weight = precision_weight
        self.scale = scale
        self.config = config
        self.gamma = gamma
        self.position_weight = position_weight
        self.vibration_weight = vibration_weight
        self.weight = 1.0
        """Factor on the shaping term (0: the task's own reward, times ``scale``)."""
        self._last_potential = np.zeros(venv.num_envs)
        self._arrived = np.zeros(venv.num_envs, dtype=bool)
        self._residual_mm = np.zeros(venv.num_envs)

    def _phi(self, obs: np.ndarray) -> np.ndarray:
        return potential(obs, self.config, self.position_weight, self.vibration_weight,
                         self.precision_weight, self.form, self.precision_fraction)

    def _residual_growth(self, next_obs: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """How much this step raised each episode's residual vibration, mm; resets the
        bookkeeping of the episodes that ended."""
        self._arrived |= np.abs(next_obs[:, FINE_ERROR_INDEX]) <= 1.0
        residual = np.where(self._arrived, np.maximum(self._residual_mm,
                                                      window_peak_mm(next_obs, self.config)),
                            0.0)
        growth = residual - self._residual_mm
        self._residual_mm = np.where(dones, 0.0, residual)
        self._arrived &= ~dones
        return growth

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._last_potential = self._phi(obs)
        self._arrived[:] = False
        self._residual_mm[:] = 0.0
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        next_obs = obs.copy()
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                next_obs[i] = terminal
        next_potential = self._phi(next_obs)
        shaped = self.scale * (rewards + self.weight * (self.gamma * next_potential
                                                         - self._last_potential))
        if self.arrival_weight > 0:
            shaped -= self.scale * self.arrival_weight * self._residual_growth(next_obs, dones)
        # After a reset the next step starts from the new episode's first observation.
        self._last_potential = np.where(dones, self._phi(obs), next_potential)
        return obs, shaped.astype(np.float32), dones, infos
