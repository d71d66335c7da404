"""The trained recurrent policy on the control loop: one observation in, one command out, fast.

SB3's ``RecurrentPPO.predict`` is written for batches of environments: every call converts the
observation and the LSTM states between numpy and torch, builds a distribution object and
copies the states back, and each of its ~30 torch operators costs tens of microseconds of
dispatch. On the axis there is one environment and a hard 20 ms step, so
:class:`LstmPolicy` copies the weights once and runs the deterministic actor (the Gaussian's
mean — exactly what ``predict(deterministic=True)`` returns before clipping) and the critic
for one observation in numpy, keeping the LSTM states itself. Same actions as ``predict`` to
float32 rounding (``tests/test_eval_cli.py``), many times faster
(``benchmarks/bench_eval.py``).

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


class _Unsupported(Exception):
    """The policy has a layer the numpy path does not know."""


def _mlp(module: Any) -> list[tuple[str, Any, Any]]:
    """An SB3 MLP (``nn.Sequential`` of Linear and activations) as numpy layers."""
    from torch import nn

    layers: list[tuple[str, Any, Any]] = []
    children = list(module) if isinstance(module, nn.Sequential) else [module]
    for layer in children:
        if isinstance(layer, nn.Linear):
            bias = layer.bias.detach().numpy().copy() if layer.bias is not None else \
                np.zeros(layer.out_features, np.float32)
            layers.append(("linear", layer.weight.detach().numpy().copy(), bias))
        elif isinstance(layer, nn.Tanh):
            layers.append(("tanh", None, None))
        elif isinstance(layer, nn.ReLU):
            layers.append(("relu", None, None))
        elif isinstance(layer, (nn.Identity, nn.Flatten)):
            continue
        else:
            raise _Unsupported(type(layer).__name__)
    return layers


def _forward(layers: list[tuple[str, Any, Any]], x: np.ndarray) -> np.ndarray:
    for kind, weight, bias in layers:
        if kind == "linear":
            x = weight @ x + bias
        elif kind == "tanh":
            x = np.tanh(x)
        else:
            x = np.maximum(x, 0.0)
    return x


class _NumpyLstm:
    """One single-layer ``nn.LSTM`` step for one env in numpy (PyTorch's gate order i, f, g, o).

    For a 64-unit LSTM a step is one 256×(I+64) matrix-vector product and a few element-wise
    operations: a few microseconds in numpy, against ~20 µs of dispatch per torch operator.
    """

    def __init__(self, lstm: Any) -> None:
        if lstm.num_layers != 1 or lstm.bidirectional or getattr(lstm, "proj_size", 0):
            raise _Unsupported("multi-layer, bidirectional or projected LSTM")
        w_ih = lstm.weight_ih_l0.detach().numpy()
        w_hh = lstm.weight_hh_l0.detach().numpy()
        self.weight = np.ascontiguousarray(np.hstack([w_ih, w_hh]), dtype=np.float32)
        self.bias = (lstm.bias_ih_l0.detach().numpy() + lstm.bias_hh_l0.detach().numpy()
                     ).astype(np.float32) if lstm.bias else np.zeros(4 * lstm.hidden_size,
                                                                        np.float32)
        self.hidden = lstm.hidden_size
        self.inputs = lstm.input_size
        self._xh = np.zeros(self.inputs + self.hidden, np.float32)
        self.reset()

    def reset(self) -> None:
        self.h = np.zeros(self.hidden, np.float32)
        self.c = np.zeros(self.hidden, np.float32)

    def step(self, x: np.ndarray) -> np.ndarray:
        n = self.hidden
        self._xh[:self.inputs] = x
        self._xh[self.inputs:] = self.h
        z = self.weight @ self._xh + self.bias
        i = 1.0 / (1.0 + np.exp(-z[:n]))
        f = 1.0 / (1.0 + np.exp(-z[n:2 * n]))
        g = np.tanh(z[2 * n:3 * n])
        o = 1.0 / (1.0 + np.exp(-z[3 * n:]))
        self.c = f * self.c + i * g
        self.h = o * np.tanh(self.c)
        return self.h


class LstmPolicy:
    """The deterministic actor and the critic of a RecurrentPPO policy, one env, fast.

    Follows SB3's ``predict`` contract for one env (``observation`` of shape (1, obs_dim) or
    (obs_dim,)); the recurrent state lives inside the object (the ``state`` argument and return
    value are kept for the contract and ignored), ``episode_start`` resets it. After each call
    :attr:`last_value` holds the critic's value of that observation.

    Two back-ends with the same numbers: ``numpy`` (default when the policy is the usual
    MlpLstmPolicy: flatten extractor, one LSTM layer, Linear/Tanh/ReLU heads) copies the
    weights once and runs the step in numpy; ``torch`` calls the policy's own modules under
    ``inference_mode`` with the states kept as tensors (any policy).

    :param policy: ``model.policy`` of a loaded RecurrentPPO.
    :param backend: ``numpy``, ``torch``, or ``auto`` (numpy when supported).
    :param threads: torch intra-op threads for the torch back-end; one avoids thread wake-up
        jitter for these tiny matrices.
    """

    def __init__(self, policy: Any, backend: str = "auto", threads: int | None = 1) -> None:
        import torch as th
        from gymnasium import spaces
        from stable_baselines3.common.torch_layers import FlattenExtractor

        self._th = th
        self.policy = policy
        policy.set_training_mode(False)
        if not isinstance(policy.action_space, spaces.Box):
            raise InputError("the policy's action space is not continuous (Box)")
        if backend not in ("auto", "numpy", "torch"):
            raise ValueError(f"backend must be auto, numpy or torch, got {backend!r}")
        self.low = float(np.min(policy.action_space.low))
        self.high = float(np.max(policy.action_space.high))
        self.obs_dim = int(np.prod(policy.observation_space.shape))
        self.last_value = math.nan
        self.backend = "torch"
        if backend != "torch":
            try:
                if not (isinstance(policy.pi_features_extractor, FlattenExtractor)
                        and isinstance(policy.vf_features_extractor, FlattenExtractor)):
                    raise _Unsupported("custom features extractor")
                self._np_build(policy)
                self.backend = "numpy"
            except _Unsupported:
                if backend == "numpy":
                    raise
        if self.backend == "torch" and threads is not None:
            th.set_num_threads(threads)
        self.reset()

    def _np_build(self, p: Any) -> None:
        with self._th.no_grad():
            self._np_pi = _NumpyLstm(p.lstm_actor)
            self._np_vf = _NumpyLstm(p.lstm_critic) if p.lstm_critic is not None else None
            self._np_critic = _mlp(p.critic) if p.critic is not None else None
            self._np_actor_mlp = _mlp(p.mlp_extractor.policy_net)
            self._np_critic_mlp = _mlp(p.mlp_extractor.value_net)
            self._np_action = _mlp(p.action_net)
            self._np_value = _mlp(p.value_net)

    @classmethod
    def load(cls, path: str | Path, backend: str = "auto") -> LstmPolicy:
        """From a run folder or model file (see :func:`load_recurrent_model`)."""
        return cls(load_recurrent_model(path).policy, backend=backend)

    def reset(self) -> None:
        """Zero the LSTM states (a new move)."""
        if self.backend == "numpy":
            self._np_pi.reset()
            if self._np_vf is not None:
                self._np_vf.reset()
            return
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
        if self.backend == "numpy":
            action, value = self._np_step(observation)
        else:
            action, value = self._torch_step(observation)
        self.last_value = value
        if math.isfinite(action):
            action = min(max(action, self.low), self.high)
        return action, value

    def _np_step(self, observation: np.ndarray) -> tuple[float, float]:
        x = np.asarray(observation, dtype=np.float32).reshape(-1)
        latent_pi = self._np_pi.step(x)
        mean = _forward(self._np_action, _forward(self._np_actor_mlp, latent_pi))
        if self._np_vf is not None:
            latent_vf = self._np_vf.step(x)
        elif self.policy.shared_lstm:
            latent_vf = latent_pi
        else:
            latent_vf = _forward(self._np_critic, x)
        value = _forward(self._np_value, _forward(self._np_critic_mlp, latent_vf))
        return float(mean[0]), float(value[0])

    def _torch_step(self, observation: np.ndarray) -> tuple[float, float]:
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
        return float(mean[0, 0]), float(value[0, 0])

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
