"""Export a trained recurrent policy to ONNX, with the LSTM state as explicit inputs/outputs.

A deployment runtime (onnxruntime, TwinCAT's machine-learning server, a C++ loop) holds the
state itself, so the graph is one control step of the deterministic actor::

    (obs, h, c, episode_start) -> (action, h_out, c_out)

| tensor          | shape                     | meaning                                        |
|-----------------|---------------------------|------------------------------------------------|
| ``obs``         | (batch, obs_dim) float32  | the observation of docs/design.md §4           |
| ``h``, ``c``    | (layers, batch, hidden)   | the actor LSTM's state after the previous step |
| ``episode_start``| (batch,) float32         | 1.0 at a move's first step: the state is reset |
| ``action``      | (batch, act_dim) float32  | the deterministic action, clipped to the box   |
| ``h_out``, ``c_out`` | (layers, batch, hidden) | feed back as ``h``, ``c`` at the next step   |

This is exactly what ``RecurrentActorCriticPolicy.predict(obs, state, episode_start,
deterministic=True)`` computes for one step (the reset ``state × (1 − episode_start)`` is the
stock one): :func:`compare_with_torch` runs both side by side over real episodes.
Only the actor is exported; the critic is not needed to act.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from feedvib.errors import ConfigError, InputError, OutputError

if TYPE_CHECKING:  # heavy imports stay inside the functions
    import torch as th
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

#: Model files looked for in a run folder, in this order: the best model of the periodic
#: evaluation (what one deploys), then the final model.
MODEL_FILES: tuple[str, ...] = ("best_model.zip", "model.zip")

#: ONNX opset of the exported graph; onnxruntime ≥ 1.12 runs it (LSTM-14 and friends).
DEFAULT_OPSET = 17

#: Opsets the graph exports to and runs in onnxruntime with (below 9, Min/Max do not
#: broadcast the action bounds; above 23 torch's exporter has no symbolics).
OPSETS = range(9, 24)

INPUT_NAMES = ("obs", "h", "c", "episode_start")
OUTPUT_NAMES = ("action", "h_out", "c_out")


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_policy` wrote and how well it matches the torch policy."""

    onnx_path: Path
    model_path: Path
    opset: int
    obs_dim: int
    action_dim: int
    lstm_layers: int
    lstm_hidden: int
    checked_steps: int
    """Steps compared between onnxruntime and torch (0 when the check was skipped)."""
    max_abs_diff: float
    """Largest |onnx − torch| over actions and states in the check (NaN when skipped)."""

    def to_dict(self) -> dict[str, Any]:
        return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(self).items()}


def check_opset(opset: int) -> None:
    """:raises InputError: when ``opset`` is not one of :data:`OPSETS`."""
    if opset not in OPSETS:
        raise InputError(f"opset {opset} is not supported; use {OPSETS.start}–{OPSETS.stop - 1} "
                         f"(default {DEFAULT_OPSET})")


def find_model(run: str | Path) -> Path:
    """The model file of a run: ``run`` itself if it is a ``.zip``, else the first of
    :data:`MODEL_FILES` inside the folder ``run``.

    :raises InputError: when there is no such file.
    """
    path = Path(run)
    if path.is_file():
        return path
    if not path.exists():
        raise InputError(f"run {str(path)!r} does not exist; give a run folder written by "
                         "'feedvib train' or 'feedvib tune', or a model .zip")
    for name in MODEL_FILES:
        if (path / name).is_file():
            return path / name
    raise InputError(f"no model in {str(path)!r} (looked for {', '.join(MODEL_FILES)}); "
                     "train one with 'feedvib train -o RUN' first")


def run_rig(run_dir: Path) -> Any:
    """The rig a training run recorded in ``run_dir/config.json`` (None when there is none)."""
    from feedvib.config import rig_from_dict

    path = Path(run_dir) / "config.json"
    try:
        return rig_from_dict(json.loads(path.read_text(encoding="utf-8"))["rig"],
                             source=str(path))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as exc:
        raise InputError(f"{str(path)!r} holds no usable rig ({exc}); pass --rig") from None


def load_recurrent_policy(model_path: str | Path) -> RecurrentActorCriticPolicy:
    """Load the recurrent policy of an SB3 model file (stock or fast RecurrentPPO), on CPU.

    :raises InputError: when the file is not an SB3 model or its policy is not recurrent.
    """
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
    from stable_baselines3.common.save_util import load_from_zip_file

    path = Path(model_path)
    if not zipfile.is_zipfile(path):
        raise InputError(f"{str(path)!r} is not an SB3 model file (a .zip saved by model.save)")
    try:
        data, params, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
    except Exception as exc:  # a zip that is not an SB3 model: say so in one line
        raise InputError(f"{str(path)!r} is not a readable SB3 model: {exc}") from exc
    policy_class = (data or {}).get("policy_class")
    if not (isinstance(policy_class, type) and issubclass(policy_class, RecurrentActorCriticPolicy)):
        name = getattr(policy_class, "__name__", repr(policy_class))
        raise InputError(f"{str(path)!r} holds a {name}, not a recurrent (LSTM) policy; "
                         "export-policy needs a RecurrentPPO MlpLstmPolicy")
    if "policy" not in (params or {}):
        raise InputError(f"{str(path)!r} has no policy weights")
    from sb3_contrib import RecurrentPPO

    # RecurrentPPO.load rebuilds the stored policy class (stock or fast) exactly as saved.
    policy = RecurrentPPO.load(path, device="cpu").policy
    policy.set_training_mode(False)
    return policy


def actor_module(policy: RecurrentActorCriticPolicy) -> th.nn.Module:
    """A ``torch.nn.Module`` computing one deterministic step of ``policy``'s actor.

    ``forward(obs, h, c, episode_start) -> (action, h_out, c_out)``; see the module docstring.
    """
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.distributions import DiagGaussianDistribution

    if not isinstance(policy.action_space, spaces.Box):
        raise InputError(f"only Box action spaces can be exported, not {policy.action_space}")
    if not isinstance(policy.action_dist, DiagGaussianDistribution):
        raise InputError("only Gaussian policies (use_sde=False) can be exported, not "
                         f"{type(policy.action_dist).__name__}")
    if not isinstance(policy.observation_space, spaces.Box):
        raise InputError(f"only Box observations can be exported, not {policy.observation_space}")

    low = th.as_tensor(policy.action_space.low, dtype=th.float32)
    high = th.as_tensor(policy.action_space.high, dtype=th.float32)

    class RecurrentActor(th.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.features = policy.pi_features_extractor
            self.lstm = policy.lstm_actor
            self.mlp = policy.mlp_extractor.policy_net
            self.action_net = policy.action_net
            self.squash = bool(policy.squash_output)
            self.register_buffer("low", low)
            self.register_buffer("high", high)

        def forward(self, obs: th.Tensor, h: th.Tensor, c: th.Tensor,
                    episode_start: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
            # The stock reset: the state is multiplied by (1 − episode_start) before the step.
            keep = (1.0 - episode_start).view(1, -1, 1)
            features = self.features(obs.float())
            latent, (h_out, c_out) = self.lstm(features.unsqueeze(0), (keep * h, keep * c))
            mean = self.action_net(self.mlp(latent.squeeze(0)))
            if self.squash:  # predict() maps [-1, 1] onto the box
                action = self.low + 0.5 * (mean + 1.0) * (self.high - self.low)
            else:  # predict() clips the Gaussian's mean to the box
                action = th.maximum(th.minimum(mean, self.high), self.low)
            return action, h_out, c_out

    return RecurrentActor().eval()


def export_onnx(policy: RecurrentActorCriticPolicy, onnx_path: str | Path,
                opset: int = DEFAULT_OPSET, metadata: dict[str, str] | None = None) -> Path:
    """Write ``policy``'s deterministic actor step as an ONNX graph (dynamic batch size).

    :param policy: a recurrent SB3 policy.
    :param onnx_path: output file.
    :param opset: ONNX opset.
    :param metadata: extra ``metadata_props`` (strings) stored in the model.
    :raises OutputError: when the file cannot be written.
    """
    import onnx
    import torch as th

    check_opset(opset)
    module = actor_module(policy)
    obs_dim = int(np.prod(policy.observation_space.shape))
    layers, hidden = policy.lstm_actor.num_layers, policy.lstm_actor.hidden_size
    example = (th.zeros(1, obs_dim), th.zeros(layers, 1, hidden), th.zeros(layers, 1, hidden),
               th.ones(1))
    out = Path(onnx_path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {str(out.parent)!r}: {exc.strerror}") from exc
    batch = {"obs": {0: "batch"}, "h": {1: "batch"}, "c": {1: "batch"},
             "episode_start": {0: "batch"}, "action": {0: "batch"}, "h_out": {1: "batch"},
             "c_out": {1: "batch"}}
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of the torch.export one, which needs
        # onnxscript; for this small fixed graph the classic exporter gives the same LSTM op.
        # nn.LSTM's shape checks emit TracerWarnings that do not affect a one-step graph.
        warnings.simplefilter("ignore")
        try:
            with th.no_grad():
                th.onnx.export(module, example, str(out), dynamo=False, opset_version=opset,
                               input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                               dynamic_axes=batch)
        except OSError as exc:
            raise OutputError(f"cannot write {str(out)!r}: {exc.strerror}") from exc
    model = onnx.load(str(out))
    info = {"producer": "feedvib export-policy", "obs_dim": str(obs_dim),
            "action_dim": str(int(np.prod(policy.action_space.shape))),
            "lstm_layers": str(layers), "lstm_hidden": str(hidden),
            "action_low": json.dumps(policy.action_space.low.tolist()),
            "action_high": json.dumps(policy.action_space.high.tolist()),
            **(metadata or {})}
    for key, value in info.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(out))
    return out


def compare_with_torch(policy: RecurrentActorCriticPolicy, onnx_path: str | Path,
                       observations: np.ndarray, episode_starts: np.ndarray) -> float:
    """Run ``policy.predict`` and the ONNX graph side by side, each carrying its own state.

    :param observations: (T, batch, obs_dim) observations in time order.
    :param episode_starts: (T, batch) 1 where a new episode starts.
    :return: the largest absolute difference over all actions and states.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    # One step of a small LSTM: more threads only fight over a shared machine's cores.
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
    n_batch = observations.shape[1]
    layers, hidden = policy.lstm_actor.num_layers, policy.lstm_actor.hidden_size
    h = np.zeros((layers, n_batch, hidden), np.float32)
    c = np.zeros_like(h)
    torch_state: tuple[np.ndarray, ...] | None = None
    worst = 0.0
    for obs, start in zip(observations, episode_starts, strict=True):
        obs32 = np.asarray(obs, np.float32)
        start32 = np.asarray(start, np.float32)
        action, h, c = session.run(None, {"obs": obs32, "h": h, "c": c, "episode_start": start32})
        torch_action, torch_state = policy.predict(obs32, state=torch_state,
                                                   episode_start=start32.astype(bool),
                                                   deterministic=True)
        worst = max(worst, float(np.abs(action - torch_action.reshape(action.shape)).max()),
                    float(np.abs(h - torch_state[0]).max()),
                    float(np.abs(c - torch_state[1]).max()))
    return worst


def feed_drive_observations(policy: RecurrentActorCriticPolicy, episodes: int = 2,
                            seed: int = 0, config: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Observations of real ``FeedDriveEnv`` episodes driven by ``policy`` (deterministic).

    :param episodes: number of consecutive episodes (150 steps each by default).
    :param config: rig config or rig file of the env (default: the reference rig).
    :return: observations (T, 1, obs_dim) and episode starts (T, 1).
    """
    from feedvib.envs.feed_drive import FeedDriveEnv

    env = FeedDriveEnv(config)
    if env.observation_space.shape != policy.observation_space.shape:
        raise InputError(f"the policy expects observations of shape "
                         f"{policy.observation_space.shape}, the feed-drive env gives "
                         f"{env.observation_space.shape}")
    observations, starts = [], []
    state = None
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        start = True
        while True:
            observations.append(obs[None])
            starts.append([float(start)])
            action, state = policy.predict(obs[None], state=state,
                                           episode_start=np.array([start]), deterministic=True)
            obs, _, terminated, truncated, _ = env.step(action.reshape(-1))
            start = False
            if terminated or truncated:
                break
    return np.asarray(observations, np.float32), np.asarray(starts, np.float32)


def export_policy(run: str | Path, onnx_path: str | Path, opset: int = DEFAULT_OPSET,
                  check_episodes: int = 2, tolerance: float = 1e-5,
                  config: Any = None) -> ExportResult:
    """Export the policy of a training run to ONNX and check it against torch.

    :param run: a run folder (``best_model.zip`` or ``model.zip`` inside) or a model ``.zip``.
    :param onnx_path: the ONNX file to write.
    :param opset: ONNX opset.
    :param check_episodes: feed-drive episodes over which onnxruntime is compared with torch
        (0 skips the check, e.g. for a policy of another env).
    :param tolerance: largest accepted |onnx − torch| over actions and states.
    :param config: rig config or file for the check episodes (default: the rig the run's
        ``config.json`` records next to the model, else the reference rig).
    :raises InputError: no model, not a recurrent policy.
    :raises OutputError: the file cannot be written or does not match torch.
    """
    check_opset(opset)  # before loading anything
    if check_episodes < 0:
        raise InputError(f"--check-episodes must be ≥ 0, got {check_episodes}")
    model_path = find_model(run)
    if config is None:
        config = run_rig(model_path.parent)
    policy = load_recurrent_policy(model_path)
    out = export_onnx(policy, onnx_path, opset=opset,
                      metadata={"source_model": model_path.name})
    checked, worst = 0, float("nan")
    if check_episodes > 0:
        import torch as th

        threads = th.get_num_threads()
        th.set_num_threads(1)  # batch-1 steps: extra threads only add contention
        try:
            observations, starts = feed_drive_observations(policy, check_episodes, config=config)
            worst = compare_with_torch(policy, out, observations, starts)
        finally:
            th.set_num_threads(threads)
        checked = len(observations)
        if not worst <= tolerance:
            raise OutputError(f"the exported graph differs from the torch policy by {worst:.3g} "
                              f"(> {tolerance:g}); {str(out)!r} should not be deployed")
    return ExportResult(onnx_path=out, model_path=model_path, opset=opset,
                        obs_dim=int(np.prod(policy.observation_space.shape)),
                        action_dim=int(np.prod(policy.action_space.shape)),
                        lstm_layers=policy.lstm_actor.num_layers,
                        lstm_hidden=policy.lstm_actor.hidden_size,
                        checked_steps=checked, max_abs_diff=worst)
