"""``TrainConfig``: every setting of one training run, in one flat dataclass (cleanrl style).

The run folder keeps it as ``config.json``; :func:`load_train_config` reads it back for
``--resume``. The defaults are the best recipe measured on the family of axes of
``benchmarks/bench_policy_family.py`` (a residual policy on the plan ``feedforward=auto``
chooses per model: the time-optimal move with the settle regulator, or the robust optimal
move, see :mod:`feedvib.control.feedforward`); a run takes about 3 CPU minutes on this 2-core
machine.
``--set feedforward=none`` (with the shaping weights of one's choice) gives the paper's MDP.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from feedvib.errors import ConfigError, InputError

FEEDFORWARD_KINDS = ("none", "optimal", "robust", "zv", "mzv", "zvd", "ei", "auto")
"""Feed-forwards a policy can correct (:mod:`feedvib.control.feedforward`; the shapers'
names are :data:`feedvib.control.shaped_plan.SHAPED_PLAN_KINDS`, spelled out here so that
the settings load without numpy); ``auto`` is resolved to one of the others when a run
starts (:mod:`feedvib.train.settle_choice`)."""
BEST_BY = ("return", "success")
"""How a run's evaluations are ranked for ``best_model.zip`` (``TrainConfig.best_by``)."""
ALGOS = ("ppo-lstm", "ppo", "sac", "ddpg")
"""Algorithms ``train`` knows: the recurrent agent of the paper and three frame-stacked
SB3 baselines for the comparison the paper mentions."""


ON_AXIS_ROUND_STEPS = 150_000
"""Simulated training steps per round of ``train --ads`` (``OnAxisOptions.steps_per_round``);
here, where the CLI's help can name it without importing the on-axis machinery."""


@dataclass
class TrainConfig:
    """Settings of one training run."""

    run_dir: str = "runs/ppo-lstm"
    """Run folder: config.json, model.zip, best_model.zip, checkpoints/, eval.csv, tb/, PNGs."""
    rig_path: str | None = None
    """Rig TOML file (plant, limits, task, ``[randomize]`` ranges); None: the reference rig."""
    surrogate_path: str | None = None
    """Fitted surrogate file; its plant and uncertainty ranges replace the rig's."""
    algo: str = "ppo-lstm"
    """``ppo-lstm`` (fast RecurrentPPO, MlpLstmPolicy) or ``ppo``/``sac``/``ddpg`` on
    frame-stacked observations."""
    total_steps: int = 600_000
    """Environment steps to train for (summed over all envs); about 2.5 CPU minutes here."""
    seed: int = 0
    """Seed of the training envs, the network initialisation and the sampling."""
    n_envs: int = 32
    """Rigs simulated in parallel (one numpy call per step)."""
    feedforward: str = "auto"
    """``auto`` (default): the plan is chosen per model when the run starts
    (:func:`feedvib.train.settle_choice.choose_feedforward`): the robust optimal move, the
    time-optimal move followed by the settle regulator, or a shaper's trapezoid, whichever
    settles every simulated move of the model at frequency shifts up to ± ``feedforward_detune``
    and is faster on the model; the run's ``config.json`` keeps the choice (``feedforward``,
    ``settle_damping``, ``settle_bandwidth_per_s``) and ``feedforward_choice.json`` every
    candidate's numbers. ``robust``: the policy corrects the robust optimal move planned on its
    model (:class:`~feedvib.control.robust_optimal.RobustOptimalPlanner`: at rest on the model
    and calm with the frequencies off by ± ``feedforward_detune``), see
    :mod:`feedvib.control.feedforward`; ``optimal``: the time-optimal move on the model (the rig
    or surrogate); ``zv``, ``mzv``, ``zvd``, ``ei``: that shaper's trapezoid planned on the
    model (:mod:`feedvib.control.shaped_plan`); ``none``: it commands the axis alone, as in the
    paper. ``ppo-lstm`` only: the frame-stacked baselines command alone. On the eight family
    axes (seed 0) ``robust`` settled every move at ±20 % (``optimal``: 52 % and 2 % on two axes)
    at 1.03–1.37× the limit (``optimal``: 1.00–1.29×); ``auto`` chose the regulator on six of
    them and settled every move nominal and at ±20 % at 1.00–1.04× (two seeds)."""
    feedforward_detune: float = 0.2
    """With ``feedforward=robust``: the relative frequency half-band the plan stays calm
    over (0.2: the ±20 % the family benchmark detunes, where the robust optimal move alone
    settled every move on every axis at 1.03–1.37× the limit). Training solves one robust
    plan per grid distance (0.2–0.5 s each on the family's axes: 10–33 s for the 64 of the
    default grid); deployed, one per move before the loop. At 0.1 the policy was slower on the
    slow axes (4.1 Hz: 1.46× against 1.37× the limit) and settled 38–58 % of the moves at
    −20 % on three of four axes, where at 0.2 it settled all of them."""
    feedforward_residual_mm: float = 0.0
    """The vibration the robust plan may leave at the plants it samples over ±
    ``feedforward_detune``, mm; 0: half the task's vibration tolerance (0.025 mm). Smaller
    buys calm with the frequencies off at the price of time with them right: with
    ``feedforward=robust`` and 0.005 the policy left 0.004–0.012 mm at ±20 % on the family's
    axes 16–23 (the default recipe: 0.005–0.19 mm) and took 1.00–1.45× the limit at nominal
    (0.99–1.07×; README, "Calm at ±20 %"). Used wherever the robust plan is
    (``feedforward=robust``, and ``auto``'s robust candidate)."""
    feedforward_choice_moves: int = 64
    """With ``feedforward=auto``: seeded moves per candidate and frequency shift that the
    choice simulates on the model (``eval_seed``)."""
    feedforward_choice_slack: float = 0.10
    """With ``feedforward=auto``: how much slower on the model (a fraction of the fastest
    candidate's median settling, or one control step if that is more) a candidate may be and
    still count as fast; among those, the one fastest over the frequency shifts wins. More
    slack trades speed on the model for speed with the frequencies off."""
    settle_damping: float = 0.0
    """Damping ratio the settle regulator adds to the model's slowest mode once a plan has
    ended (:mod:`feedvib.control.settle`); 0: no regulator. Set by ``feedforward=auto``."""
    settle_bandwidth_per_s: float = 0.0
    """The settle regulator's position gain, 1/s (mm/s of command per mm of error)."""
    settle_lead: bool = False
    """The settle regulator predicts the deflection over the feedback loop's delay (camera
    latency, half a frame and a step, the velocity loop) before it damps it."""
    settle_lead_fraction: float = 1.0
    """With ``settle_lead``: the share of that delay the prediction covers, in (0, 1] (the
    command's own delay on a PLC is always covered). Set by ``feedforward=auto``."""
    settle_adapt: bool = False
    """The settle regulator acts, move by move, for the frequency the plan's ringing showed
    (:mod:`feedvib.control.frequency_match`: the factor on the model's frequencies, 0.75–1.25,
    whose predicted deflection matched the measured one best while the plan played) instead
    of the model's. Set by ``feedforward=auto``, which tries each regulator both ways."""
    zero_init_correction: bool = True
    """With a feed-forward: the action head's weights and bias start at 0, so a fresh policy
    plays the plan exactly instead of the plan plus its random initial output. On the 4.1 Hz
    family rig the first evaluation (step 0) then settles 88 % of the validation moves
    (median 0.74 s) where the randomly initialised head settled 12 %; after 600k steps the
    final model took 1.30× the limit's settling time on the true plant instead of 1.42×."""
    feedforward_grid: int = 64
    """With a feed-forward: training moves go these many distances (log-spaced over the
    task's range), so each plan is solved once; deployed, every distance gets its own plan."""

    # --- PPO / PPO-LSTM ---------------------------------------------------------------------
    learning_rate: float = 3e-4
    """Adam learning rate (at the start, see ``anneal_learning_rate``)."""
    anneal_learning_rate: bool = True
    """Lower the learning rate linearly to 0 over ``total_steps`` (cleanrl's ``anneal_lr``).
    With a constant rate two of the 16 family runs collapsed in their last 100k steps
    (validation success 96 → 0 %, 100 → 59 %)."""
    n_steps: int = 150
    """Steps per env and rollout; the default is one whole episode (the horizon)."""
    batch_size: int = 1200
    """Minibatch size in steps (PPO-LSTM pads it into sequences)."""
    n_epochs: int = 10
    """Passes over each rollout."""
    gamma: float = 0.98
    """Discount factor (0.98 ≈ a 1 s look-ahead at 20 ms steps)."""
    gae_lambda: float = 0.95
    """GAE λ."""
    clip_range: float = 0.2
    """PPO's ratio clipping."""
    ent_coef: float = 0.0
    """Entropy bonus (the paper's entropy regularisation); 0 switches it off."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient-norm clipping."""
    lstm_hidden_size: int = 64
    """Hidden units of the actor's and the critic's LSTM."""
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layers of the MLP heads after the LSTM (or of the frame-stacked policies)."""
    log_std_init: float = -3.0
    """Initial log standard deviation of the Gaussian action (−3: σ ≈ 5 % of full speed,
    20 mm/s at 400 mm/s). A residual policy starts at the optimal move: its exploration
    only has to try corrections, and at −1 (the paper-style policy's setting, σ ≈ 37 %) the
    noise alone rings every training move far past the tolerance."""

    log_std_final: float | None = -4.5
    """Cap on log σ reached after ``log_std_anneal_steps`` (falling linearly from
    ``log_std_init``); None: PPO's own noise. See ``callbacks.ExplorationSchedule``. −3
    (σ ≈ 5 % of full speed) rather than −4: on the 8–16 Hz rig the lower cap left 7 % of the
    moves, all below 11 Hz, in a limit cycle the policy's own feedback drives. 300k steps,
    200 held-out moves: at −4 the final model 92.5 % success (median 1.20 s), the best by
    validation 96 % (1.82 s, from 30k steps); at −3 the best 96.5 % (1.01–1.02 s, two seeds).
    The residual policy (default): −4.5 (σ ≈ 1.1 %, 4.4 mm/s); a cap of −5.5 from −3.5 made
    the 5.6 Hz family rig slower (1.24× vs 1.22× the limit) and the 4.1 Hz one no better."""
    log_std_anneal_steps: int = 200_000
    """Env steps over which the log-σ cap falls to ``log_std_final``."""

    mode_freq_margin: float = 0.2
    """Randomise every mode's frequency over at least ±this fraction of its nominal value
    (on top of the rig's or the surrogate's ranges): a fit's intervals say how well the
    recording pinned the frequency down, not how far the structure drifts (payload, tool,
    temperature), and a policy only copes with frequencies it trained on. 0: the ranges as
    given. 0.2 (default): the ±20 % that the robustness tables detune; on the family rigs
    tried the residual policy then settles 96–100 % of the moves at ±20 %, where every
    classical method but one fails."""

    command_lead: bool = True
    """Train and validate with the rig's command delay (``timing.command_lead_cycles``: on a
    PLC with the command cycle each command takes effect half a step after the state it
    answers), as ``eval`` and the ADS runner play the policy; False: commands act at once
    (the training env before). Why: the plan and its regulator are told the delay when
    deployed, but a network correction learnt without it met it only there. On family axis 43
    the final network of a run settled 100 % of the validation moves and 2 % of the moves on
    the true plant with the delay (100 % without it)."""
    nominal_share: float = 0.9
    """Fraction of the training episodes (drawn per episode) on the model's nominal plant
    instead of a randomised one: the plant the policy will most likely meet. Measured on the
    5.6 Hz family rig (600k steps, 50 moves on the true plant): 0 → 2.0× the limit's settling
    time (300k), 0.5 → 1.54×, 0.8 → 1.25×, 0.9 → 1.22×, all settling 100 % nominal and
    98–100 % at ±20 %."""

    # --- reward shaping (training only; evaluation uses the task's reward) ------------------
    shaping_position_weight: float = 3.0
    """w_p of the potential Φ, per control step the position error takes at full speed (3:
    on the demo's rig the policy then cruises near the velocity limit; at 1 it glided at
    ~250 mm/s, 1.8× the optimal move's settling time)."""
    shaping_precision_weight: float = 3.0
    """w_e of the potential Φ, per e-fold of position error above the smallest tolerance
    (``max`` form: above the move's tolerance)."""
    shaping_vibration_weight: float = 3.0
    """w_y of the potential Φ, per e-fold of deflection above the vibration tolerance."""

    shaping_gamma: float | None = 1.0
    """γ of the shaping term γ·Φ(s') − Φ(s); None: the learner's ``gamma``, which keeps the
    optimal policy but, with the goal out of reach of the exploration noise, gives no
    preference at all; 1.0 (default) turns the shaping into a dense cost ≈ (1 − γ)·|Φ| per
    step, minimal at the settled goal (stable learning in the tuning runs)."""
    shaping_form: str = "max"
    """``max`` (default): the time-like potential, the longer of travelling and calming down;
    ``sum``: session 1's sum of the terms, which also prices the ringing while travelling
    (see :mod:`feedvib.train.shaping`)."""
    shaping_precision_fraction: float = 0.05
    """``max`` form: the precision term counts the error above this fraction of the move's
    tolerance (1: anywhere inside the tolerance is as good as the target itself). 0.05
    (default): the residual policy's mean final error on two family rigs fell from 0.94 and
    0.16 mm (at 1) to 0.01 and 0.10 mm, at no cost in settling time."""
    arrival_vibration_weight: float = 0.0
    """Cost per mm of arrival vibration (docs/design.md §7: peak deflection once the position
    is inside its tolerance), charged as the peak grows; not a potential, it trades settling
    time for a gentle arrival (see ``shaping.PotentialShaping``). Measured at 5 against 0:
    on the demo's surrogate (±25 % frequency, 40 simulated moves, two seeds) the residual
    falls from 70 % to 95–98 % below the unshaped move's, success 95 % → 95–98 %, median
    settling 1.02 → 1.07–1.12 s; on the 8–16 Hz rig (300k steps, 200 held-out moves) success
    96.5 % → 99 %, median settling 1.01 → 1.24 s. At 7–10 training was unstable and slow
    (validation success dropped to 0 % for a while; median 1.4–2.2 s). 0: off, the default
    for the residual policy, which starts at the optimal move and so leaves little to calm
    (two family rigs, 600k steps: 1.25×/1.15× the limit's settling time without it, 1.51×/
    1.22× with 5; residual vibration after the commanded rest 0.02–0.04 mm either way)."""
    shaping_fade_start_steps: int | None = None
    """Env steps after which the shaping fades out (linearly to 0 over
    ``shaping_fade_steps``), leaving the task's own reward; None: shaped throughout."""
    shaping_fade_steps: int = 100_000
    """Env steps over which the shaping's weight falls from 1 to 0."""
    reward_scale: float = 1.0
    """Factor on the (shaped) training reward (1: none; see :mod:`feedvib.train.shaping`)."""

    # --- frame-stacked baselines ------------------------------------------------------------
    frame_stack: int = 8
    """Observations stacked for ``ppo``/``sac``/``ddpg`` (they have no memory)."""
    buffer_size: int = 200_000
    """Replay buffer of ``sac``/``ddpg``, transitions."""
    learning_starts: int = 5_000
    """Steps of random actions before ``sac``/``ddpg`` learn."""

    # --- evaluation, checkpoints, logging ---------------------------------------------------
    eval_every_steps: int = 15_000
    """Evaluate (and maybe save the best model) every this many steps."""
    eval_episodes: int = 100
    """Held-out moves per evaluation, run as one batch."""
    eval_seed: int = 1_000_003
    """Seed of the held-out moves and plants (fixed, so evaluations compare)."""
    best_by: str = "return"
    """Which evaluation ``best_model.zip`` keeps: ``return`` (default), the highest mean
    return of the task's reward, i.e. the shortest mean time to settle with a failed move
    counting the whole horizon, among the evaluations that settle ``best_success_floor`` of
    the moves (below it the success rate ranks first); ``success``, the highest success rate,
    then the shortest settling (the earlier rule). On the 4.1 Hz family rig (600k steps, zero-initialised
    head) ``success`` kept the 390k-step model, 1.37× the limit on the true plant;
    ``return`` keeps the 540k one, 1.27×, both settling 98–100 % nominal and at ±20 %.
    Success first rewards a policy that buys one more validation move with a slower
    approach on all the others."""
    best_success_floor: float = 0.98
    """With ``best_by=return``: success rate from which the return alone ranks. Without a
    floor the plan alone (step 0: 93 % of the validation moves, those on a detuned plant
    failing) outranked every trained model on the 12.9 Hz family rig by half a step of mean
    return."""
    best_final_error_mm: float = 0.05
    """With ``best_by=return``: among the evaluations at ``best_success_floor``, those whose
    moves stop further than this from their targets on average (mm) rank below every one that
    stops closer. Why: the goal's position tolerance is 1 % of the distance, and the return
    rewards entering it early, so a model that brakes short of the target by a few tenths of
    a millimetre outranked the plan alone (0.37 mm mean on the 22.6 Hz family rig, 0.38 mm in
    a ``make demo``); a machine tool expects its target. Half the 0.1 mm a user should get on
    the true plant: with 0.1 the 24.8 Hz axis 72 kept a model at 0.090 mm on the validation
    moves, 0.101 mm on the true plant, for a mean return 0.01 step better than the plan's;
    0.05 keeps one at 0.010 mm and the same return, and changes nothing in 48 other family
    runs."""
    best_gain_z: float = 3.0
    """With ``best_by=return``: where the return alone ranks an evaluation above the kept one,
    it replaces that one only if the mean of its per-move return gains (the same validation
    moves) is this many standard errors above 0 (0: any gain). Why: the plan is a residual
    policy's first evaluation, and most runs end with no network clearly better than it; on
    family axes 43 and 72 networks were kept that beat it by 0.06 and 0.01 steps of mean
    return (1.75 standard errors on axis 43) and stopped 20–80× further from the target on the
    true plant, no faster."""
    checkpoint_every_steps: int = 60_000
    """Save a resumable checkpoint every this many steps."""
    torch_threads: int = 1
    """Torch intra-op threads (1 is fastest for these small networks on a shared machine)."""
    plot_moves: int = 3
    """Moves shown in the evaluation-trace plot."""

    def validate(self) -> TrainConfig:
        """Check value ranges; raise :class:`ConfigError` naming the field."""
        if self.algo not in ALGOS:
            raise ConfigError(f"algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        for name in ("total_steps", "n_envs", "n_steps", "batch_size", "n_epochs",
                     "lstm_hidden_size", "frame_stack", "buffer_size", "eval_every_steps",
                     "eval_episodes", "checkpoint_every_steps", "torch_threads",
                     "log_std_anneal_steps", "shaping_fade_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be ≥ 1, got {getattr(self, name)}")
        if self.learning_starts < 0 or self.plot_moves < 0:
            raise ConfigError("learning_starts and plot_moves must be ≥ 0")
        if not 0.0 < self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ConfigError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got "
                              f"{self.gamma}, {self.gae_lambda}")
        for name in ("learning_rate", "clip_range", "max_grad_norm", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.feedforward not in FEEDFORWARD_KINDS:
            raise ConfigError(f"feedforward must be one of {', '.join(FEEDFORWARD_KINDS)}, "
                              f"got {self.feedforward!r}")
        if not 0.0 < self.feedforward_detune < 1.0:
            raise ConfigError(f"feedforward_detune must be in (0, 1), got "
                              f"{self.feedforward_detune}")
        for name in ("settle_damping", "settle_bandwidth_per_s", "feedforward_residual_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number ≥ 0, got {value}")
        if not 0.0 < self.settle_lead_fraction <= 1.0:
            raise ConfigError(f"settle_lead_fraction must be in (0, 1], got "
                              f"{self.settle_lead_fraction}")
        if self.settle_damping > 0 and self.feedforward not in ("optimal", "robust"):
            raise ConfigError("settle_damping applies to feedforward=optimal or robust "
                              f"(auto chooses it), not {self.feedforward!r}")
        if not (math.isfinite(self.feedforward_choice_slack)
                and self.feedforward_choice_slack >= 0):
            raise ConfigError(f"feedforward_choice_slack must be a finite number ≥ 0, got "
                              f"{self.feedforward_choice_slack}")
        if self.feedforward_choice_moves < 1:
            raise ConfigError(f"feedforward_choice_moves must be ≥ 1, got "
                              f"{self.feedforward_choice_moves}")
        if self.feedforward_grid < 1:
            raise ConfigError(f"feedforward_grid must be ≥ 1, got {self.feedforward_grid}")
        if not 0.0 <= self.best_success_floor <= 1.0:
            raise ConfigError(f"best_success_floor must be in [0, 1], got "
                              f"{self.best_success_floor}")
        if not (math.isfinite(self.best_gain_z) and self.best_gain_z >= 0):
            raise ConfigError(f"best_gain_z must be a finite number ≥ 0, got {self.best_gain_z}")
        if not self.best_final_error_mm > 0:
            raise ConfigError(f"best_final_error_mm must be positive, got "
                              f"{self.best_final_error_mm}")
        if self.best_by not in BEST_BY:
            raise ConfigError(f"best_by must be one of {', '.join(BEST_BY)}, got "
                              f"{self.best_by!r}")
        if self.shaping_form not in ("sum", "max"):
            raise ConfigError(f"shaping_form must be sum or max, got {self.shaping_form!r}")
        if not 0.0 <= self.nominal_share <= 1.0:
            raise ConfigError(f"nominal_share must be in [0, 1], got {self.nominal_share}")
        if not 0.0 <= self.mode_freq_margin < 1.0:
            raise ConfigError(f"mode_freq_margin must be in [0, 1), got {self.mode_freq_margin}")
        if not 0.0 < self.shaping_precision_fraction <= 1.0:
            raise ConfigError(f"shaping_precision_fraction must be in (0, 1], got "
                              f"{self.shaping_precision_fraction}")
        for name in ("ent_coef", "vf_coef", "shaping_position_weight",
                     "shaping_precision_weight", "shaping_vibration_weight",
                     "arrival_vibration_weight"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be ≥ 0, got {getattr(self, name)}")
        if self.shaping_gamma is not None and not 0.0 < self.shaping_gamma <= 1.0:
            raise ConfigError(f"shaping_gamma must be in (0, 1], got {self.shaping_gamma}")
        if self.shaping_fade_start_steps is not None and self.shaping_fade_start_steps < 0:
            raise ConfigError(f"shaping_fade_start_steps must be ≥ 0, got "
                              f"{self.shaping_fade_start_steps}")
        if not self.net_arch or any(n < 1 for n in self.net_arch):
            raise ConfigError(f"net_arch must list positive layer sizes, got {self.net_arch}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-friendly dict."""
        return dataclasses.asdict(self)


def train_config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Build a validated :class:`TrainConfig`; unknown keys raise :class:`ConfigError`."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown training setting {unknown[0]!r}")
    defaults = TrainConfig()
    for key, value in data.items():
        default = getattr(defaults, key)
        number = isinstance(default, (int, float)) and not isinstance(default, bool)
        if number and value is not None and (not isinstance(value, (int, float))
                                             or isinstance(value, bool)):
            raise ConfigError(f"training setting {key} must be a number, got {value!r}")
        if isinstance(default, bool) and not isinstance(value, bool):
            # A bare word is a string, and any string but "" would count as true.
            raise ConfigError(f"training setting {key} must be true or false, got {value!r}")
    try:
        return TrainConfig(**data).validate()
    except TypeError as exc:  # e.g. a string where a number belongs
        raise ConfigError(f"a training setting has the wrong type ({exc})") from None


def parse_settings(pairs: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["KEY=VALUE", …]`` → a dict of settings; VALUE is JSON (a bare word stays a string).

    :raises ConfigError: an item without ``=``.
    """
    settings: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set wants KEY=VALUE, got {pair!r}")
        try:
            settings[key.strip()] = json.loads(text)
        except ValueError:
            settings[key.strip()] = text
    return settings


def load_train_config(path: str | Path) -> TrainConfig:
    """Read a run folder's ``config.json`` (its ``train`` section).

    :raises InputError: the file is missing or not a training config.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return train_config_from_dict(data["train"])
    except FileNotFoundError:
        raise InputError(f"{path} does not exist: not a run folder of feedvib train") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path} is not a feedvib training config ({exc})") from None
