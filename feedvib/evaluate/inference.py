"""The trained recurrent policy on the control loop: one observation in, one command out, fast.

SB3's ``RecurrentPPO.predict`` is written for batches of environments: every call converts the
observation and the LSTM states between numpy and torch, builds a distribution object and
copies the states back, and each of its ~30 torch operators costs tens of microseconds of
dispatch. On the axis there is one environment and a hard 20 ms step, so :class:`LstmPolicy`
runs the deterministic actor (the Gaussian's mean — exactly what ``predict(deterministic=True)``
returns before clipping) and the critic for one observation in numpy
(:class:`feedvib.policy_forward.LstmForward`, the forward training's rollouts use too),
keeping the LSTM states itself. Same actions as ``predict`` to float32 rounding (``tests/test_policy_file.py``), many
times faster (``benchmarks/bench_eval.py``).

Loading: the weights come from the weights-only policy file (:mod:`feedvib.policy_file`) of a
run folder written by ``feedvib train`` (``runs/NAME/best_policy.json``, else
``policy.json``), never from SB3's pickled ``model.zip``: loading a policy executes nothing it
reads. Neither torch nor SB3 is imported here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.errors import InputError
from feedvib.policy_file import PolicyFile, load_policy
from feedvib.policy_forward import LstmForward


class LstmPolicy:
    """The deterministic actor and the critic of a weights-only ``lstm`` policy, one env, fast.

    Follows SB3's ``predict`` contract for one env (``observation`` of shape (1, obs_dim) or
    (obs_dim,)); the recurrent state lives inside the object (the ``state`` argument and return
    value are kept for the contract and ignored), ``episode_start`` resets it. After each call
    :attr:`last_value` holds the critic's value of that observation.

    :param policy: a weights-only policy (:func:`feedvib.policy_file.load_policy`).
    :raises InputError: a policy of another kind.
    """

    def __init__(self, policy: PolicyFile) -> None:
        if policy.kind != "lstm":
            raise InputError(f"{policy.path or 'the policy'} is of kind {policy.kind!r}; "
                             "LstmPolicy runs kind 'lstm'")
        self.source = policy
        self.low = float(np.min(policy.meta["action"]["low"]))
        self.high = float(np.max(policy.meta["action"]["high"]))
        self.last_value = math.nan
        self._net = LstmForward.from_policy(policy)
        self.obs_dim = self._net.obs_dim
        self.critic = self._net.critic
        self.reset()

    @classmethod
    def load(cls, path: str | Path) -> LstmPolicy:
        """From a run folder or its ``policy.json`` (see :func:`feedvib.policy_file.load_policy`).

        :raises InputError: no weights-only file (an old run folder: how to convert it), a
            corrupted one, or one of another kind.
        """
        return cls(load_policy(path))

    def reset(self) -> None:
        """Zero the LSTM states (a new move)."""
        self._h, self._c = self._net.zero_state(1)

    @property
    def actor_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The actor LSTM's ``(h, c)``, each (layers, hidden), after the last step."""
        return self._h[0, :, 0], self._c[0, :, 0]

    def mean(self, observation: np.ndarray) -> tuple[np.ndarray, float]:
        """One step: the Gaussian's mean (unclipped, all action dimensions) and the value."""
        x = np.asarray(observation, dtype=np.float32).reshape(1, -1)
        mean, value, self._h, self._c = self._net.step(x, self._h, self._c)
        return mean[0], float(value[0, 0])

    def step(self, observation: np.ndarray) -> tuple[float, float]:
        """One control step: ``(action in [low, high], value)``; NaN in → NaN out."""
        mean, value = self.mean(observation)
        action = float(mean[0])
        self.last_value = value
        if math.isfinite(action):
            action = min(max(action, self.low), self.high)
        return action, value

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

    :param model: a loaded RecurrentPPO (benchmarks and tests on one's own runs only: loading
        one unpickles its zip).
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


def load_deployed_policy(path: str | Path) -> Any:
    """The policy of a run folder as it drives the axis, from the weights-only file only.

    A residual policy (trained with ``feedforward=robust`` or ``optimal``) comes back as a
    :class:`~feedvib.control.feedforward.FeedforwardPolicy`: it plans each move on the rig
    recorded in the policy file (the model it was trained for), with the planner and detune
    its training settings name, and adds the network's correction; otherwise the
    :class:`LstmPolicy` itself.

    :raises InputError: no usable weights-only file (see :meth:`LstmPolicy.load`), or a
        residual policy whose file lacks its rig.
    """
    return deployed_policy(load_policy(path))


def deployed_policy(policy: PolicyFile) -> Any:
    """:func:`load_deployed_policy` of a policy file already read (kind ``lstm``, or a
    distilled ``mlp-framestack`` student: :mod:`feedvib.evaluate.framestack`)."""
    if policy.kind == "mlp-framestack":
        from feedvib.evaluate.framestack import FrameStackMlpPolicy

        network: Any = FrameStackMlpPolicy(policy)
    else:
        network = LstmPolicy(policy)
    meta = policy.meta
    train = meta.get("train") or {}
    # Runs from before the feed-forward have no such setting: they command alone.
    if train.get("feedforward", "none") == "none":
        return network
    from feedvib.config import rig_from_dict
    from feedvib.control.feedforward import FeedforwardPolicy, planner_for
    from feedvib.errors import ConfigError

    if not isinstance(meta.get("rig"), dict):
        raise InputError(f"{network.source.path}: a residual policy needs the rig it was "
                         "trained for, and the file holds none")
    try:
        rig = rig_from_dict(meta["rig"], source=str(network.source.path))
    except ConfigError as exc:
        raise InputError(f"{network.source.path}: its rig is unusable ({exc})") from None
    try:
        planner = planner_for(rig, train)
    except ConfigError as exc:
        raise InputError(f"{network.source.path}: its feed-forward is unusable ({exc})") \
            from None
    return FeedforwardPolicy(network, planner)
