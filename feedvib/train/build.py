"""The parts a training run is built from: the planner of a residual policy, the training env,
the model, the weights-only saver (used by :func:`feedvib.train.ppo_lstm.train`, by
``feedvib tune`` and by the benchmarks)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from feedvib.config import RigConfig
from feedvib.errors import ConfigError
from feedvib.train.config import TrainConfig


def policy_saver(config: TrainConfig, rig: RigConfig) -> Any:
    """``save(model, model_path) -> policy.json``: the weights-only file next to a saved zip,
    recording the rig, the surrogate and the settings of this run."""
    from feedvib.train.weights import save_policy_file, surrogate_document

    settings = config.to_dict()
    surrogate = surrogate_document(settings)

    def save(model: Any, model_path: Path) -> Path:
        return save_policy_file(model, model_path, rig, settings, surrogate)

    return save


def command_lead_cycles(config: TrainConfig, rig: RigConfig) -> int:
    """PLC cycles from a state to its command taking effect in training and validation: the
    rig's ``timing.command_lead_cycles`` with ``config.command_lead``, else 0 (at once)."""
    return rig.timing.command_lead_cycles if config.command_lead else 0


def make_planner(config: TrainConfig, rig: RigConfig) -> Any:
    """The feed-forward's planner on the rig's nominal model (optimal or robust, as
    ``config.feedforward`` says, with its settle gains), every grid distance solved; its
    ``solve_s`` says how long that took (None without a feed-forward, and for the
    frame-stacked baselines). It times its plan for :func:`command_lead_cycles`.

    :raises ConfigError: ``feedforward=auto``, which :func:`resolve_feedforward` resolves
        first (the choice belongs in the settings a run or trial saves).
    """
    if config.feedforward == "none" or config.algo != "ppo-lstm":
        return None
    if config.feedforward == "auto":
        raise ConfigError("feedforward=auto must be resolved (build.resolve_feedforward) "
                          "before its planner is made")
    from feedvib.control.feedforward import distance_grid_mm, planner_for

    planner = planner_for(rig, config.to_dict(), distance_grid_mm(rig, config.feedforward_grid))
    planner.plan_all(planner.grid_mm)
    return planner.with_command_lead(command_lead_cycles(config, rig))


#: The choices made in this process, by everything a choice depends on (the model and the
#: choice's settings, not the training seed): a benchmark's second training seed and a tuning
#: worker's later trials take the first one's instead of spending its 10–60 s again.
_CHOICES: dict[tuple[Any, ...], Any] = {}
_CHOICES_KEPT = 8


def resolve_feedforward(config: TrainConfig, rig: RigConfig) -> tuple[TrainConfig, Any, Any]:
    """The settings with ``feedforward=auto`` resolved on ``rig`` (the model), their planner
    (every grid distance solved; None without a feed-forward) and the
    :class:`~feedvib.train.settle_choice.FeedforwardChoice` (None unless ``auto``; ``reused``
    when this process made the same choice before). The planner times its plan for
    :func:`command_lead_cycles`."""
    if config.feedforward != "auto" or config.algo != "ppo-lstm":
        return config, make_planner(config, rig), None
    from feedvib.control.feedforward import distance_grid_mm
    from feedvib.train.settle_choice import choose_feedforward

    key = (rig, config.feedforward_detune, config.feedforward_residual_mm,
           config.feedforward_grid, config.feedforward_choice_moves,
           config.feedforward_choice_slack, config.eval_seed, command_lead_cycles(config, rig))
    if key in _CHOICES:
        choice = dataclasses.replace(_CHOICES[key], planning_s=0.0, choosing_s=0.0,
                                     reused=True)
    else:
        choice = choose_feedforward(rig, config.feedforward_detune,
                                    distance_grid_mm(rig, config.feedforward_grid),
                                    n_moves=config.feedforward_choice_moves,
                                    seed=config.eval_seed,
                                    slack=config.feedforward_choice_slack,
                                    residual_mm=config.feedforward_residual_mm or None)
        choice = dataclasses.replace(choice, planner=choice.planner.with_command_lead(
            command_lead_cycles(config, rig)))
        if len(_CHOICES) >= _CHOICES_KEPT:
            _CHOICES.pop(next(iter(_CHOICES)))
        _CHOICES[key] = choice
    chosen = choice.chosen
    resolved = dataclasses.replace(config, feedforward=chosen.kind,
                                   settle_damping=chosen.settle_damping,
                                   settle_bandwidth_per_s=chosen.settle_bandwidth_per_s,
                                   settle_lead=chosen.settle_lead,
                                   settle_lead_fraction=chosen.settle_lead_fraction,
                                   settle_adapt=chosen.settle_adapt)
    return resolved, choice.planner, choice


def deployable_policy(model: Any, batch_size: int, planner: Any) -> Any:
    """What runs a move: the model, or the plan plus the model's correction."""
    if planner is None:
        return model
    from feedvib.control.feedforward import FeedforwardPolicy

    return FeedforwardPolicy(model, planner, batch_size)


def make_train_env(config: TrainConfig, rig: RigConfig, planner: Any = None) -> Any:
    """The vectorised, shaped (and for the baselines frame-stacked) training env; around it
    the feed-forward when ``planner`` is given (the shaping sees the task's observations).
    Commands take effect :func:`command_lead_cycles` after the state they answer."""
    from stable_baselines3.common.vec_env import VecFrameStack

    from feedvib.envs import FeedDriveVecEnv
    from feedvib.train.shaping import PotentialShaping

    lead = command_lead_cycles(config, rig)
    env: Any = FeedDriveVecEnv(rig, n_envs=config.n_envs, seed=config.seed,
                               distance_grid_mm=None if planner is None else planner.grid_mm,
                               nominal_share=config.nominal_share, command_lead_cycles=lead)
    if (config.shaping_position_weight > 0 or config.shaping_precision_weight > 0
            or config.shaping_vibration_weight > 0 or config.reward_scale != 1.0
            or config.arrival_vibration_weight > 0):
        shaping_gamma = config.gamma if config.shaping_gamma is None else config.shaping_gamma
        env = PotentialShaping(env, rig, shaping_gamma, config.shaping_position_weight,
                               config.shaping_vibration_weight, config.reward_scale,
                               config.shaping_precision_weight, config.shaping_form,
                               config.shaping_precision_fraction,
                               config.arrival_vibration_weight)
    if config.algo != "ppo-lstm":
        env = VecFrameStack(env, config.frame_stack)
    if planner is not None:
        from feedvib.envs.feedforward import FeedforwardVecEnv

        env = FeedforwardVecEnv(env, planner.with_command_lead(lead))
    return env


def algo_class(algo: str) -> type:
    """The SB3 class of an algorithm name."""
    if algo == "ppo-lstm":
        from feedvib.train.fast_recurrent import FastRecurrentPPO

        return FastRecurrentPPO
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "sac": sb3.SAC, "ddpg": sb3.DDPG}[algo]


def learning_rate_schedule(config: TrainConfig) -> Any:
    """The learning rate, or with ``anneal_learning_rate`` SB3's schedule of the remaining
    progress (1 → 0) falling linearly from ``learning_rate`` to 0."""
    if not config.anneal_learning_rate:
        return config.learning_rate
    from stable_baselines3.common.utils import LinearSchedule

    return LinearSchedule(config.learning_rate, 0.0, 1.0)


def zero_action_head(policy: Any) -> None:
    """Set the action head's weights and bias to 0 in place (the flat optimiser's buffer
    holds views of them): a residual policy then starts at its plan exactly."""
    import torch

    with torch.no_grad():
        policy.action_net.weight.zero_()
        policy.action_net.bias.zero_()


def make_model(config: TrainConfig, env: Any, tensorboard_log: str | None = None,
               cls: type | None = None) -> Any:
    """A fresh model of ``config.algo`` on ``env`` with the run's hyperparameters.

    :param cls: the algorithm class to use instead of ``config.algo``'s (e.g. stock
        ``RecurrentPPO`` to compare against; it must take the same arguments).
    """
    cls = cls if cls is not None else algo_class(config.algo)
    common = dict(learning_rate=learning_rate_schedule(config), gamma=config.gamma, seed=config.seed,
                  tensorboard_log=tensorboard_log, device="cpu", verbose=0)
    if config.algo == "ppo-lstm":
        model = cls("MlpLstmPolicy", env, n_steps=config.n_steps, batch_size=config.batch_size,
                   n_epochs=config.n_epochs, gae_lambda=config.gae_lambda,
                   clip_range=config.clip_range, ent_coef=config.ent_coef,
                   vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm,
                   policy_kwargs=dict(lstm_hidden_size=config.lstm_hidden_size,
                                      net_arch=list(config.net_arch),
                                      log_std_init=config.log_std_init),
                   **common)
        if config.feedforward != "none" and config.zero_init_correction:
            zero_action_head(model.policy)
        return model
    if config.algo == "ppo":
        return cls("MlpPolicy", env, n_steps=config.n_steps, batch_size=config.batch_size,
                   n_epochs=config.n_epochs, gae_lambda=config.gae_lambda,
                   clip_range=config.clip_range, ent_coef=config.ent_coef,
                   vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm,
                   policy_kwargs=dict(net_arch=list(config.net_arch),
                                      log_std_init=config.log_std_init),
                   **common)
    # Off-policy baselines: one gradient step per env step of every rig.
    return cls("MlpPolicy", env, buffer_size=config.buffer_size,
               learning_starts=config.learning_starts, batch_size=256,
               train_freq=1, gradient_steps=max(1, config.n_envs // 4),
               policy_kwargs=dict(net_arch=list(config.net_arch)), **common)
