"""The trained recurrent policy on the control loop: one observation in, one command out, fast.

SB3's ``RecurrentPPO.predict`` is written for batches of environments: every call converts the
observation and the LSTM states between numpy and torch, builds a distribution object and
copies the states back (≈ 0.3–0.5 ms per step on this machine, more with its jitter). On the
axis there is one environment and a hard 20 ms step, so :class:`LstmPolicy` keeps the LSTM
states as torch tensors, runs the deterministic actor (the Gaussian's mean — exactly what
``predict(deterministic=True)`` returns before clipping) and the critic under
``torch.inference_mode`` and only moves two floats out. Same numbers as ``predict``
(``tests/test_eval_inference.py``), several times faster (``benchmarks/bench_eval.py``).

Loading: :func:`load_policy_run` accepts a run folder written by ``feedvib train``
(``runs/NAME/best_model.zip``, else ``model.zip``) or a model ``.zip`` itself.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.errors import InputError

MODEL_FILES = ("best_model.zip", "model.zip")
"""Model files looked for in a run folder, in this order."""


def find_model_file(path: str | Path) -> Path:
    """The model file of a run folder (or the file itself).

    :raises InputError: nothing usable there.
    """
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir():
        for name in MODEL_FILES:
            if (path / name).is_file():
                return path / name
        raise InputError(f"policy run {path} holds no {' or '.join(MODEL_FILES)}; train one "
                         f"with `feedvib train -o {path}` or pass the model .zip")
    raise InputError(f"policy run {path} does not exist; train one with "
                     f"`feedvib train -o {path}` or pass --methods without rl")


def load_recurrent_model(path: str | Path) -> Any:
    """Load a RecurrentPPO model (stock or feedvib's fast variant) on the CPU.

    :raises InputError: the file is not a recurrent SB3 model.
    """
    file = find_model_file(path)
    from sb3_contrib import RecurrentPPO
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

    try:
        model = RecurrentPPO.load(file, device="cpu")
    except Exception as err:  # noqa: BLE001 - zip, pickle and key errors alike
        raise InputError(f"{file} is not a RecurrentPPO model ({type(err).__name__}: "
                         f"{str(err)[:120]}); pass the run folder of `feedvib train`") from None
    if not isinstance(model.policy, RecurrentActorCriticPolicy):
        raise InputError(f"{file} holds a {type(model.policy).__name__}, not a recurrent "
                         "(PPO-LSTM) policy")
    return model


class LstmPolicy:
    """The deterministic actor and the critic of a RecurrentPPO policy, one env, fast.

    Follows SB3's ``predict`` contract for one env (``observation`` of shape (1, obs_dim) or
    (obs_dim,)); the recurrent state lives inside the object (the ``state`` argument and return
    value are kept for the contract and ignored), ``episode_start`` resets it. After each call
    :attr:`last_value` holds the critic's value of that observation.

    :param policy: ``model.policy`` of a loaded RecurrentPPO.
    :param threads: torch intra-op threads; one avoids thread wake-up jitter for these tiny
        matrices.
    """

    def __init__(self, policy: Any, threads: int | None = 1) -> None:
        import torch as th
        from gymnasium import spaces

        if threads is not None:
            th.set_num_threads(threads)
        self._th = th
        self.policy = policy
        policy.set_training_mode(False)
        if not isinstance(policy.action_space, spaces.Box):
            raise InputError("the policy's action space is not continuous (Box)")
        self.low = float(np.min(policy.action_space.low))
        self.high = float(np.max(policy.action_space.high))
        self.obs_dim = int(np.prod(policy.observation_space.shape))
        self.last_value = math.nan
        self.reset()

    @classmethod
    def load(cls, path: str | Path) -> LstmPolicy:
        """From a run folder or model file (see :func:`load_recurrent_model`)."""
        return cls(load_recurrent_model(path).policy)

    def reset(self) -> None:
        """Zero the LSTM states (a new move)."""
        th = self._th
        p = self.policy
        shape = (p.lstm_actor.num_layers, 1, p.lstm_actor.hidden_size)
        self._pi = (th.zeros(shape), th.zeros(shape))
        if p.lstm_critic is not None:
            cshape = (p.lstm_critic.num_layers, 1, p.lstm_critic.hidden_size)
            self._vf = (th.zeros(cshape), th.zeros(cshape))
        else:
            self._vf = None

    def step(self, observation: np.ndarray) -> tuple[float, float]:
        """One control step: ``(action in [low, high], value)``; NaN in → NaN out."""
        th, p = self._th, self.policy
        obs = th.from_numpy(np.ascontiguousarray(observation, dtype=np.float32).reshape(1, -1))
        with th.inference_mode():
            # Box observations need no preprocessing; (1, F) -> (seq 1, batch 1, F).
            feat = p.pi_features_extractor(obs).unsqueeze(0)
            out_pi, self._pi = p.lstm_actor(feat, self._pi)
            latent_pi = p.mlp_extractor.forward_actor(out_pi[0])
            mean = p.action_net(latent_pi)
            if self._vf is not None:
                vf_feat = feat if p.share_features_extractor else \
                    p.vf_features_extractor(obs).unsqueeze(0)
                out_vf, self._vf = p.lstm_critic(vf_feat, self._vf)
                latent_vf = out_vf[0]
            elif p.shared_lstm:
                latent_vf = out_pi[0]
            else:
                latent_vf = p.critic(feat[0])
            value = p.value_net(p.mlp_extractor.forward_critic(latent_vf))
        action = float(mean[0, 0])
        self.last_value = float(value[0, 0])
        if math.isfinite(action):
            action = min(max(action, self.low), self.high)
        return action, self.last_value

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        """SB3's contract for one env (always deterministic: this is the deployed actor)."""
        if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
            self.reset()
        action, _ = self.step(observation)
        return np.array([[action]], dtype=np.float32), state


class Sb3Policy:
    """Stock per-step ``model.predict`` behind the same interface (the comparison baseline).

    :param model: a loaded RecurrentPPO.
    """

    def __init__(self, model: Any) -> None:
        self.model = model
        self.state: Any = None
        self.last_value = math.nan

    def reset(self) -> None:
        self.state = None

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        obs = np.asarray(observation, dtype=np.float32).reshape(1, -1)
        starts = np.ones(1, bool) if episode_start is None else np.asarray(episode_start)
        action, self.state = self.model.predict(obs, state=self.state, episode_start=starts,
                                                deterministic=deterministic)
        return np.asarray(action, dtype=np.float32).reshape(1, -1), self.state
