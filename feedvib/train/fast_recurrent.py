"""A fast drop-in for sb3-contrib's ``RecurrentPPO`` with identical results.

Stock ``RecurrentActorCriticPolicy._process_sequence`` runs the LSTM one time step at a time in
a Python loop whenever any sequence of the batch holds an episode start. During training that
is always the case: ``RecurrentRolloutBuffer`` cuts the rollout into sequences at every episode
start (and where the data switches to another env), so almost every padded minibatch has a
start somewhere, and the loop costs ``max_len`` small LSTM calls per network and minibatch.

Where can the episode starts sit? ``create_sequencers`` opens a new sequence at every
``episode_start`` flag, so inside a stock minibatch a start can only be the *first* step of a
sequence; padding after a sequence's end is zero. The loop then only ever resets the initial
state, which is the same as multiplying the initial state by ``1 − episode_start[0]`` and
running one ``nn.LSTM`` call over the whole padded batch (padding comes after the real steps,
and the LSTM is causal, so it cannot change them). :meth:`FastRecurrentActorCriticPolicy.
_process_sequence` does exactly that; when starts do occur mid-sequence (other callers, other
buffers) it splits every sequence into segments at its starts, runs all segments in one packed
LSTM call (segments that open at a start begin from a zero state, as the stock reset makes
them) and scatters the outputs back. Either way the outputs, final states and gradients equal
the stock loop's up to float rounding (``tests/test_fast_recurrent.py`` holds them to 1e-5).

:class:`FastRecurrentRolloutBuffer` builds the padded minibatches with one vectorised gather
instead of one tensor per sequence (same tensors, bit for bit).

:meth:`FastRecurrentPPO.collect_rollouts` is the stock loop with the per-step overheads
taken out (:meth:`FastRecurrentActorCriticPolicy.step`): the LSTM step called as the
``torch.lstm`` kernel that ``nn.LSTM`` itself calls (no module dispatch, no checks, no test
for starts inside a one-step sequence), the MLP heads as their functional calls, the
Gaussian action drawn and scored without building a ``torch.distributions.Normal``, the
episode-start mask made in numpy; the bootstrap values of truncated episodes take the same
light path. Every number comes from the same kernels on the same operands in the same
order as in the stock loop, and the same RNG draws, so rollouts (actions, values,
log-probabilities, LSTM states, rewards) are bit for bit the stock ones
(``tests/test_fast_recurrent.py`` compares them with ``==``). The optimiser is Adam's
multi-tensor (``foreach``) variant, whose updates equal the single-tensor loop's bit for bit
on CPU (tested) and save its Python loop over the parameters.
"""

from __future__ import annotations

import math
from copy import deepcopy
from typing import ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent.buffers import RecurrentRolloutBuffer, create_sequencers
from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
from sb3_contrib.common.recurrent.type_aliases import RecurrentRolloutBufferSamples, RNNStates
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import MlpExtractor
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch import nn

LSTMStates = tuple[th.Tensor, th.Tensor]


def process_sequence(features: th.Tensor, lstm_states: LSTMStates, episode_starts: th.Tensor,
                     lstm: nn.LSTM) -> tuple[th.Tensor, LSTMStates]:
    """Run ``lstm`` over a padded batch of sequences, resetting the state at episode starts.

    Same contract and results as ``RecurrentActorCriticPolicy._process_sequence``.

    :param features: (n_seq × max_len, features_dim), sequence-major (as the buffer pads).
    :param lstm_states: hidden and cell state before each sequence's first step,
        each (n_layers, n_seq, hidden).
    :param episode_starts: (n_seq × max_len,) 1.0 where an episode starts (the state is reset
        before that step), else 0.0.
    :param lstm: the LSTM (``batch_first=False``).
    :return: the LSTM output (n_seq × max_len, hidden) and the states after the last step.
    """
    n_seq = lstm_states[0].shape[1]
    # (n_seq × max_len, F) -> (max_len, n_seq, F), as the stock code does
    features_sequence = features.reshape((n_seq, -1, lstm.input_size)).swapaxes(0, 1)
    starts = episode_starts.reshape((n_seq, -1)).swapaxes(0, 1)
    if starts.shape[0] > 1 and bool(th.any(starts[1:] != 0.0)):
        return _process_segments(features_sequence, lstm_states, starts, lstm)
    # Starts only at the first step: the stock loop's reset there is this one multiplication
    # (by exactly 1.0 or 0.0), the remaining steps run without resets.
    keep = (1.0 - starts[0]).view(1, n_seq, 1)
    output, states = lstm(features_sequence, (keep * lstm_states[0], keep * lstm_states[1]))
    return th.flatten(output.transpose(0, 1), start_dim=0, end_dim=1), states


def _process_segments(features_sequence: th.Tensor, lstm_states: LSTMStates, starts: th.Tensor,
                      lstm: nn.LSTM) -> tuple[th.Tensor, LSTMStates]:
    """The general case: episode starts in the middle of sequences.

    Each sequence is cut before every start into segments; a segment that opens at a start
    begins from ``(1 − start) × state``, i.e. zero for the 0/1 flags, and the first segment
    of a sequence from its given (possibly reset) state. All segments run in one packed call.

    :param features_sequence: (max_len, n_seq, F).
    :param starts: (max_len, n_seq) episode-start flags.
    """
    max_len, n_seq = starts.shape
    device = features_sequence.device
    # Segment bookkeeping in sequence-major order: seg_open[s, t] marks a segment's first step.
    starts_sm = starts.transpose(0, 1)  # (n_seq, max_len)
    seg_open = starts_sm != 0.0
    seg_open[:, 0] = True
    seg_id = th.cumsum(seg_open.flatten().long(), dim=0).reshape(n_seq, max_len) - 1
    n_segments = int(seg_id[-1, -1].item()) + 1
    open_seq, open_t = th.nonzero(seg_open, as_tuple=True)  # ordered by segment id
    lengths = th.bincount(seg_id.flatten(), minlength=n_segments)
    # Gather every segment's steps into one padded tensor.
    max_seg = int(lengths.max().item())
    offset = th.arange(max_seg, device=device)[None, :]
    t_index = (open_t[:, None] + offset).clamp(max=max_len - 1)
    # (n_segments, max_seg, F); slots past a segment's length are ignored by the packing.
    seg_features = features_sequence[t_index, open_seq[:, None]]
    # Initial states: the stock loop multiplies the running state by (1 − start) before each
    # step. At a sequence's first step that is (1 − start) × the given state; at a
    # mid-sequence start (flag 1.0) it is zero, whatever the previous segment left.
    keep = (1.0 - starts_sm[open_seq, open_t]).view(1, n_segments, 1)
    first = (open_t == 0).view(1, n_segments, 1)
    keep = keep * first
    h_init, c_init = lstm_states[0][:, open_seq], lstm_states[1][:, open_seq]
    packed = nn.utils.rnn.pack_padded_sequence(seg_features.swapaxes(0, 1), lengths.cpu(),
                                               enforce_sorted=False)
    packed_out, (h_n, c_n) = lstm(packed, (keep * h_init, keep * c_init))
    seg_out, _ = nn.utils.rnn.pad_packed_sequence(packed_out, total_length=max_seg)
    # Scatter back: step (s, t) is step t − open_t[seg] of segment seg_id[s, t].
    local_t = th.arange(max_len, device=device)[None, :] - open_t[seg_id]
    output = seg_out[local_t, seg_id]  # (n_seq, max_len, hidden)
    last_segment = seg_id[:, -1]
    states = (h_n[:, last_segment].contiguous(), c_n[:, last_segment].contiguous())
    return th.flatten(output, start_dim=0, end_dim=1), states


def lstm_step(features: th.Tensor, lstm_states: LSTMStates, lstm: nn.LSTM,
              keep: th.Tensor | None = None) -> tuple[th.Tensor, LSTMStates]:
    """One LSTM time step of a batch of envs, as the stock single-step forward computes it.

    Calls the ``torch.lstm`` kernel directly, with the arguments ``nn.LSTM.forward`` passes it
    (that forward only adds argument checks and dispatch around the same call).

    :param features: (n_envs, features_dim).
    :param lstm_states: hidden and cell state, each (n_layers, n_envs, hidden).
    :param lstm: the LSTM (``batch_first=False``).
    :param keep: (1, n_envs, 1) 0.0 where an episode starts (the state is reset), else 1.0;
        None: no starts (the stock code's multiplication by 1.0 changes no bit).
    :return: the LSTM output (n_envs, hidden) and the new states.
    """
    if keep is not None:
        lstm_states = (keep * lstm_states[0], keep * lstm_states[1])
    output, h_n, c_n = th.lstm(features.unsqueeze(0), lstm_states, lstm._flat_weights,
                               lstm.bias, lstm.num_layers, lstm.dropout, lstm.training,
                               lstm.bidirectional, lstm.batch_first)
    return output[0], (h_n, c_n)


def diag_gaussian_sample(mean_actions: th.Tensor, log_std: th.Tensor
                         ) -> tuple[th.Tensor, th.Tensor] | None:
    """Sample SB3's ``DiagGaussianDistribution`` and its log-probability, without building it.

    The operations of ``proba_distribution(mean, log_std).get_actions()`` and ``.log_prob``
    (``torch.distributions.Normal``'s ``rsample`` and ``log_prob``, summed over the action
    dimensions) in the same order, drawing the same normal numbers from the global torch RNG.

    :param mean_actions: (n, action_dim) means.
    :param log_std: (action_dim,) log standard deviations.
    :return: actions (n, action_dim) and log-probabilities (n,); None where ``Normal``
        would reject its parameters (NaN means, zero σ), so that the caller takes the stock
        path and raises its error.
    """
    action_std = th.ones_like(mean_actions) * log_std.exp()
    if bool(th.isnan(mean_actions).any()) or not bool((action_std > 0.0).all()):
        return None
    eps = th.empty(mean_actions.shape, dtype=mean_actions.dtype,
                   device=mean_actions.device).normal_()
    actions = mean_actions + eps * action_std
    log_prob = (-((actions - mean_actions) ** 2) / (2 * action_std**2) - action_std.log()
                - math.log(math.sqrt(2 * math.pi)))
    return actions, log_prob.sum(dim=1)


def run_sequential(x: th.Tensor, net: nn.Module) -> th.Tensor:
    """``net(x)`` for the MLPs SB3 builds, without module dispatch.

    ``nn.Linear``, ``nn.Tanh`` and ``nn.ReLU`` become the functional calls their ``forward``
    makes (same kernels, same results); any other layer is called as a module.

    :param x: the input batch.
    :param net: an ``nn.Sequential`` (or any module, which is then just called).
    """
    if type(net) is not nn.Sequential:
        return net(x)
    for layer in net:
        kind = type(layer)
        if kind is nn.Linear:
            x = nn.functional.linear(x, layer.weight, layer.bias)
        elif kind is nn.Tanh:
            x = th.tanh(x)
        elif kind is nn.ReLU and not layer.inplace:
            x = th.relu(x)
        else:
            x = layer(x)
    return x


class FastRecurrentActorCriticPolicy(RecurrentActorCriticPolicy):
    """``RecurrentActorCriticPolicy`` whose LSTM pass runs whole padded sequences in one call.

    Same parameters, same state dict, same results as the stock policy; only
    :meth:`_process_sequence` differs (see :func:`process_sequence`).
    """

    @staticmethod
    def _process_sequence(features: th.Tensor, lstm_states: LSTMStates,
                          episode_starts: th.Tensor, lstm: nn.LSTM) -> tuple[th.Tensor, LSTMStates]:
        return process_sequence(features, lstm_states, episode_starts, lstm)

    @property
    def has_fast_step(self) -> bool:
        """Whether :meth:`step` applies: actor and critic each have their own LSTM and SB3's
        own MLP heads (the default); other layouts take the stock ``forward``."""
        return (self.lstm_critic is not None and not self.shared_lstm
                and not self.lstm_actor.batch_first and not self.lstm_critic.batch_first
                and type(self.mlp_extractor) is MlpExtractor
                and type(self.value_net) is nn.Linear)

    def step(self, obs: th.Tensor, lstm_states: RNNStates, keep: th.Tensor
             ) -> tuple[th.Tensor, th.Tensor, th.Tensor, RNNStates]:
        """``forward`` for one time step of every env (rollout collection), lighter.

        Same operations in the same order as ``forward`` with a sequence length of one.

        :param obs: (n_envs, *obs_shape) observations.
        :param lstm_states: the states before this step.
        :param keep: (1, n_envs, 1) 1.0 − episode start.
        :return: actions, values, log-probabilities and the new states.
        """
        features = self.extract_features(obs)
        pi_features, vf_features = ((features, features) if self.share_features_extractor
                                    else features)
        latent_pi, states_pi = lstm_step(pi_features, lstm_states.pi, self.lstm_actor, keep)
        latent_vf, states_vf = lstm_step(vf_features, lstm_states.vf, self.lstm_critic, keep)
        latent_pi = run_sequential(latent_pi, self.mlp_extractor.policy_net)
        latent_vf = run_sequential(latent_vf, self.mlp_extractor.value_net)
        values = nn.functional.linear(latent_vf, self.value_net.weight, self.value_net.bias)
        sampled = None
        if type(self.action_dist) is DiagGaussianDistribution:
            mean_actions = nn.functional.linear(latent_pi, self.action_net.weight,
                                                self.action_net.bias)
            sampled = diag_gaussian_sample(mean_actions, self.log_std)
        if sampled is None:
            distribution = self._get_action_dist_from_latent(latent_pi)
            actions = distribution.get_actions()
            log_prob = distribution.log_prob(actions)
        else:
            actions, log_prob = sampled
        actions = actions.reshape((-1, *self.action_space.shape))
        return actions, values, log_prob, RNNStates(states_pi, states_vf)

    def step_values(self, obs: th.Tensor, vf_states: LSTMStates) -> th.Tensor:
        """``predict_values`` for one time step without episode starts, lighter.

        :param obs: (n, *obs_shape) observations.
        :param vf_states: the critic's states before this step.
        """
        features = BasePolicy.extract_features(self, obs, self.vf_features_extractor)
        latent_vf, _ = lstm_step(features, vf_states, self.lstm_critic)
        latent_vf = run_sequential(latent_vf, self.mlp_extractor.value_net)
        return nn.functional.linear(latent_vf, self.value_net.weight, self.value_net.bias)


class FastMlpLstmPolicy(FastRecurrentActorCriticPolicy):
    """The fast counterpart of sb3-contrib's ``MlpLstmPolicy``."""


class FastRecurrentRolloutBuffer(RecurrentRolloutBuffer):
    """``RecurrentRolloutBuffer`` that pads a minibatch with one vectorised gather.

    The stock buffer builds one tensor per sequence and calls ``pad_sequence`` once per field
    (and once more to learn the padded length). The samples are the same tensors.
    """

    def _get_samples(self, batch_inds: np.ndarray, env_change: np.ndarray,
                     env: VecNormalize | None = None) -> RecurrentRolloutBufferSamples:
        seq_starts, _, _ = create_sequencers(self.episode_starts[batch_inds],
                                             env_change[batch_inds], self.device)
        self.seq_start_indices = seq_starts
        n_batch = len(batch_inds)
        # A sequence runs from its start to just before the next one (the last to the end).
        seq_ends = np.append(seq_starts[1:], n_batch)
        lengths = seq_ends - seq_starts
        n_seq, max_length = len(seq_starts), int(lengths.max())
        step = np.arange(max_length)
        valid = step[None, :] < lengths[:, None]  # (n_seq, max_length)
        # Indices into the flattened buffer of every padded slot (padding points anywhere,
        # it is zeroed below).
        gather = batch_inds[np.minimum(seq_starts[:, None] + step[None, :], n_batch - 1)]

        def padded(array: np.ndarray) -> th.Tensor:
            values = array[gather]
            values[~valid] = 0
            return self.to_torch(values.reshape((n_seq * max_length, *array.shape[1:])))

        def padded_flat(array: np.ndarray) -> th.Tensor:
            return padded(array).flatten()

        first = batch_inds[seq_starts]

        def states(array: np.ndarray) -> th.Tensor:
            # (n_envs × n_steps, n_layers, dim) -> (n_layers, n_seq, dim)
            return self.to_torch(array[first].swapaxes(0, 1)).contiguous()

        return RecurrentRolloutBufferSamples(
            observations=padded(self.observations),
            actions=padded(self.actions),
            old_values=padded_flat(self.values),
            old_log_prob=padded_flat(self.log_probs),
            advantages=padded_flat(self.advantages),
            returns=padded_flat(self.returns),
            lstm_states=RNNStates(
                (states(self.hidden_states_pi), states(self.cell_states_pi)),
                (states(self.hidden_states_vf), states(self.cell_states_vf)),
            ),
            episode_starts=padded_flat(self.episode_starts),
            mask=self.to_torch(valid.astype(np.float32).reshape(-1)),
        )


class FastRecurrentPPO(RecurrentPPO):
    """``RecurrentPPO`` with :class:`FastMlpLstmPolicy` and :class:`FastRecurrentRolloutBuffer`.

    Takes exactly the arguments of ``RecurrentPPO``; ``"MlpLstmPolicy"`` means the fast policy.
    Models are saved and loaded like any SB3 model (``FastRecurrentPPO.load(path)``).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        **RecurrentPPO.policy_aliases,
        "MlpLstmPolicy": FastMlpLstmPolicy,
    }

    def _setup_model(self) -> None:
        super()._setup_model()
        optimizer = self.policy.optimizer
        if type(optimizer) is th.optim.Adam:
            # The multi-tensor Adam: one call per update for all parameters instead of a Python
            # loop over them; the same element-wise operations in the same order (the
            # training test holds the weights bit for bit to the single-tensor version's).
            for group in optimizer.param_groups:
                if group.get("foreach") is None and not group.get("fused"):
                    group["foreach"] = True
        if type(self.rollout_buffer) is RecurrentRolloutBuffer:
            stock = self.rollout_buffer
            self.rollout_buffer = FastRecurrentRolloutBuffer(
                stock.buffer_size, stock.observation_space, stock.action_space,
                stock.hidden_state_shape, stock.device, gae_lambda=stock.gae_lambda,
                gamma=stock.gamma, n_envs=stock.n_envs)

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        """The stock ``RecurrentPPO.collect_rollouts`` with less overhead per step, same results.

        See the module docstring; falls back to the stock loop for layouts or features the
        light path does not cover (gSDE, a GPU, discrete or dict spaces, a shared or no
        critic LSTM).

        :param env: the training VecEnv.
        :param callback: called at every step and at the rollout's start and end.
        :param rollout_buffer: filled with ``n_rollout_steps`` steps of every env.
        :param n_rollout_steps: steps per env.
        :return: False if a callback stopped the rollout early.
        """
        policy = self.policy
        if (self.use_sde or self.device.type != "cpu"
                or not isinstance(policy, FastRecurrentActorCriticPolicy)
                or not policy.has_fast_step or not isinstance(self.action_space, spaces.Box)
                or not isinstance(rollout_buffer, RecurrentRolloutBuffer)
                or isinstance(self._last_obs, dict)):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        lstm_states = deepcopy(self._last_lstm_states)
        low, high = self.action_space.low, self.action_space.high
        dones = self._last_episode_starts
        new_obs = self._last_obs
        while n_steps < n_rollout_steps:
            with th.no_grad():
                # Exactly 1.0 - start for the 0/1 flags (the stock code's 1 - float(start)).
                keep = th.from_numpy(np.logical_not(self._last_episode_starts)
                                     .astype(np.float32)).view(1, -1, 1)
                actions, values, log_probs, lstm_states = policy.step(
                    obs_as_tensor(self._last_obs, self.device), lstm_states, keep)
            actions = actions.numpy()
            clipped_actions = np.clip(actions, low, high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            # Truncated episodes bootstrap with the value of their terminal observation
            # (stock: one env at a time, so each value is computed as there).
            for idx in np.flatnonzero(dones):
                info = infos[idx]
                if (info.get("terminal_observation") is not None
                        and info.get("TimeLimit.truncated", False)):
                    terminal_obs = policy.obs_to_tensor(info["terminal_observation"])[0]
                    with th.no_grad():
                        terminal_states = (lstm_states.vf[0][:, idx:idx + 1, :].contiguous(),
                                           lstm_states.vf[1][:, idx:idx + 1, :].contiguous())
                        terminal_value = policy.step_values(terminal_obs, terminal_states)[0]
                    rewards[idx] += self.gamma * terminal_value
            rollout_buffer.add(self._last_obs, actions, rewards, self._last_episode_starts,
                               values, log_probs, lstm_states=self._last_lstm_states)
            self._last_obs = new_obs
            self._last_episode_starts = dones
            self._last_lstm_states = lstm_states
        with th.no_grad():
            keep = th.from_numpy(np.logical_not(dones).astype(np.float32)).view(1, -1, 1)
            features = BasePolicy.extract_features(policy, obs_as_tensor(new_obs, self.device),
                                                   policy.vf_features_extractor)
            latent_vf, _ = lstm_step(features, lstm_states.vf, policy.lstm_critic, keep)
            latent_vf = run_sequential(latent_vf, policy.mlp_extractor.value_net)
            values = nn.functional.linear(latent_vf, policy.value_net.weight,
                                          policy.value_net.bias)
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.on_rollout_end()
        return True
