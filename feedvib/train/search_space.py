"""The search space of ``feedvib tune``: the PPO-LSTM hyperparameters a trial samples."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import optuna

#: Named MLP shapes between the LSTM and the policy/value heads (Optuna categoricals must be
#: plain values, so the search picks a name).
NET_ARCHS: dict[str, list[int]] = {"tiny": [32], "small": [64, 64], "medium": [128, 128]}

TUNED_SETTINGS = frozenset({
    "learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "ent_coef",
    "clip_range", "lstm_hidden_size", "net_arch"})
"""The ``TrainConfig`` fields :func:`sample_hyperparameters` proposes."""


def sample_hyperparameters(trial: optuna.Trial, n_envs: int) -> dict[str, Any]:
    """``TrainConfig`` settings proposed by ``trial``: the PPO-LSTM hyperparameters.

    Rollouts are whole episodes or halves/doubles of one (the horizon is 150 steps). The
    minibatch is capped at the rollout (``n_steps × n_envs``): a larger one is not another
    setting, just a full-batch update.
    """
    n_steps = trial.suggest_categorical("n_steps", [75, 150, 300])
    batch_size = trial.suggest_categorical("batch_size", [300, 600, 1200, 2400])
    return {
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 3e-3, log=True),
        "n_steps": n_steps,
        "batch_size": min(batch_size, n_steps * n_envs),
        "n_epochs": trial.suggest_categorical("n_epochs", [4, 10]),
        "gamma": trial.suggest_categorical("gamma", [0.95, 0.98, 0.99, 0.995]),
        "gae_lambda": trial.suggest_categorical("gae_lambda", [0.8, 0.9, 0.95, 0.98, 1.0]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-6, 0.03, log=True),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "lstm_hidden_size": trial.suggest_categorical("lstm_hidden_size", [16, 32, 64, 128]),
        "net_arch": NET_ARCHS[trial.suggest_categorical("net_arch", list(NET_ARCHS))],
    }
