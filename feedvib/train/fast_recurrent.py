"""A fast drop-in for sb3-contrib's ``RecurrentPPO``: the same results, 10+ times sooner.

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
and the LSTM is causal, so it cannot change them). :func:`process_sequence` does exactly that;
when starts do occur mid-sequence (other callers, other buffers) it splits every sequence into
segments at its starts, runs all segments in one packed LSTM call (segments that open at a
start begin from a zero state, as the stock reset makes them) and scatters the outputs back.

With the LSTM in one call per network (oneDNN's kernel, ~2/3 of an update on our
hyperparameters and not to be beaten from Python: a numpy backward and a block-diagonal fused
actor-critic LSTM were both measured slower), the rest is overhead of many small operations,
removed where it is measured to matter:

* :meth:`FastRecurrentPPO.train` takes the buffer's minibatches time-major
  (:class:`TimeMajorBatch`: one gather from two per-rollout tables, no transposes before or
  after the LSTMs), writes out the Gaussian's log-probability and entropy, and takes the
  gradient step on one flat tensor (:class:`FlatAdam`: zeroing, norm clipping and
  ``torch.optim.Adam`` once instead of per parameter);
* :meth:`FastRecurrentPPO.collect_rollouts` runs the policy's one-step forward in numpy
  (:class:`NumpyPolicyStep`, both LSTM cells in one pass), with the same random draws.

The results equal stock ``RecurrentPPO``'s to float32 rounding, not bit for bit: log-probs,
values, entropies and gradients of a minibatch to 1e-5, one whole update's weights to 1e-5,
rollouts to 1e-5 (``tests/test_fast_recurrent*.py``). Models are plain SB3 model files; either
implementation loads the other's.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from typing import ClassVar, NamedTuple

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
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from stable_baselines3.common.utils import explained_variance, obs_as_tensor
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


# In-place numpy counterparts of the activation modules SB3's MLPs use.
_ACTIVATIONS = {nn.Tanh: lambda x: np.tanh(x, out=x), nn.ReLU: lambda x: np.maximum(x, 0.0, out=x)}


def _numpy_mlp(net: nn.Module) -> list[tuple[np.ndarray, np.ndarray, object]] | None:
    """An ``nn.Sequential`` of ``Linear`` layers, each followed by at most one Tanh or ReLU,
    as (W^T, b, in-place activation or None) triples of numpy copies; None if it is not
    one."""
    layers: list[tuple[np.ndarray, np.ndarray, object]] = []
    if type(net) is not nn.Sequential:
        return None
    for layer in net:
        kind = type(layer)
        if kind is nn.Linear and layer.bias is not None:
            layers.append((layer.weight.detach().numpy().T.copy(),
                           layer.bias.detach().numpy().copy(), None))
        elif kind in _ACTIVATIONS and layers and layers[-1][2] is None:
            layers[-1] = (*layers[-1][:2], _ACTIVATIONS[kind])
        else:
            return None
    return layers


def _run_numpy_mlp(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray, object]]
                   ) -> np.ndarray:
    for weight_t, bias, activation in layers:
        x = x @ weight_t
        x += bias
        if activation is not None:
            activation(x)
    return x


class NumpyPolicyStep:
    """One time step of every env through the policy (rollout collection), in numpy float32.

    At 32 envs and 64 hidden units a rollout step is some thirty tiny array operations;
    torch spends 3–10 µs of dispatch on each (and its oneDNN LSTM kernel ~100 µs per call
    for a single step), numpy about 1 µs. This class holds numpy copies of the weights
    (take a new one whenever they change: once per rollout) and computes what the policy's
    ``forward`` computes for a sequence of length one: both LSTM cells in one pass (actor
    and critic stacked; the sigmoid gates as ``0.5 + 0.5 tanh(z / 2)``, their rows
    pre-scaled by the exact 0.5), the MLP heads, the value, and the Gaussian action with its
    log-probability from the SAME standard-normal draws of the global torch RNG as
    ``DiagGaussianDistribution`` makes. Results equal the torch forward's to float32
    rounding (``tests/test_fast_recurrent.py``: 1e-5), not bit for bit: other kernels.
    """

    def __init__(self, policy: RecurrentActorCriticPolicy) -> None:
        """:param policy: a policy for which :meth:`supports` holds."""
        lstms = (policy.lstm_actor, policy.lstm_critic)
        hidden = policy.lstm_actor.hidden_size
        self.hidden = hidden
        # Gate rows i, f, g, o (torch) -> i, f, o, g: the sigmoid gates contiguous.
        order = np.r_[0:2 * hidden, 3 * hidden:4 * hidden, 2 * hidden:3 * hidden]
        scale = np.r_[np.full(3 * hidden, 0.5), np.ones(hidden)].astype(np.float32)

        def rows(tensor: th.Tensor) -> np.ndarray:
            array = tensor.detach().numpy()[order]
            return array * (scale[:, None] if array.ndim == 2 else scale)

        # (F, 2·4H): input weights of both cells side by side; (2, H, 4H) recurrent ones.
        self.w_x = np.concatenate([rows(lstm.weight_ih_l0).T for lstm in lstms], axis=1)
        self.b_x = np.concatenate([rows(lstm.bias_ih_l0) + rows(lstm.bias_hh_l0)
                                   for lstm in lstms])
        self.w_h = np.stack([rows(lstm.weight_hh_l0).T for lstm in lstms])
        self.pi_layers = _numpy_mlp(policy.mlp_extractor.policy_net)
        self.vf_layers = _numpy_mlp(policy.mlp_extractor.value_net)
        self.action_layer = [(policy.action_net.weight.detach().numpy().T.copy(),
                              policy.action_net.bias.detach().numpy().copy(), None)]
        self.value_layer = [(policy.value_net.weight.detach().numpy().T.copy(),
                             policy.value_net.bias.detach().numpy().copy(), None)]
        self.log_std = policy.log_std.detach().numpy().copy()
        self.std = np.exp(self.log_std)
        self.action_dim = self.log_std.shape[0]

    @staticmethod
    def supports(policy: RecurrentActorCriticPolicy) -> bool:
        """The default layout: a flattened Box observation, separate one-layer actor and
        critic LSTMs of one size, MLP heads of Linear/Tanh/ReLU, a diagonal Gaussian."""
        lstms = (policy.lstm_actor, policy.lstm_critic)
        return (policy.lstm_critic is not None and not policy.shared_lstm
                and policy.share_features_extractor
                and type(policy.features_extractor) is FlattenExtractor
                and isinstance(policy.observation_space, spaces.Box)
                and len(policy.observation_space.shape) == 1
                and type(policy.action_dist) is DiagGaussianDistribution
                and all(type(lstm) is nn.LSTM and lstm.num_layers == 1 and lstm.bias
                        and not lstm.bidirectional and lstm.proj_size == 0
                        and lstm.hidden_size == policy.lstm_actor.hidden_size
                        for lstm in lstms)
                and type(policy.mlp_extractor) is MlpExtractor
                and _numpy_mlp(policy.mlp_extractor.policy_net) is not None
                and _numpy_mlp(policy.mlp_extractor.value_net) is not None
                and type(policy.action_net) is nn.Linear and type(policy.value_net) is nn.Linear
                and all(p.dtype == th.float32 and p.device.type == "cpu"
                        for p in policy.parameters()))

    def _cells(self, gates: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The LSTM cell update from pre-activations ``gates`` (K, N, 4H) (sigmoid rows
        halved) and cell states ``c`` (K, N, H); overwrites ``gates``."""
        hidden = self.hidden
        np.tanh(gates, out=gates)
        sig = gates[..., :3 * hidden]
        sig *= 0.5
        sig += 0.5
        c_new = gates[..., hidden:2 * hidden] * c
        c_new += gates[..., :hidden] * gates[..., 3 * hidden:]
        h_new = gates[..., 2 * hidden:3 * hidden] * np.tanh(c_new)
        return h_new, c_new

    def step(self, obs: np.ndarray, h: np.ndarray, c: np.ndarray, keep: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Actions, values, log-probabilities and the new states for one step of N envs.

        :param obs: (N, F) observations.
        :param h: (2, N, H) hidden states before the step, actor then critic.
        :param c: (2, N, H) cell states.
        :param keep: (N, 1) 0.0 where an episode starts (the states are reset), else 1.0;
            None: no starts.
        :return: actions (N, A), values (N, 1), log-probabilities (N,), new h, new c; None
            where ``torch.distributions.Normal`` would reject its parameters (NaN means):
            the caller then takes the torch path and raises its error.
        """
        if keep is not None:
            h, c = h * keep, c * keep
        n_envs = obs.shape[0]
        gates = np.matmul(h, self.w_h)
        gates += (obs.astype(np.float32, copy=False) @ self.w_x + self.b_x).reshape(
            n_envs, 2, -1).swapaxes(0, 1)
        h_new, c_new = self._cells(gates, c)
        mean = _run_numpy_mlp(_run_numpy_mlp(h_new[0], self.pi_layers), self.action_layer)
        values = _run_numpy_mlp(_run_numpy_mlp(h_new[1], self.vf_layers), self.value_layer)
        if np.isnan(mean).any():
            return None
        # DiagGaussianDistribution: Normal(mean, std).rsample() draws this very tensor.
        eps = th.empty(mean.shape, dtype=th.float32).normal_().numpy()
        noise = eps * self.std
        actions = mean + noise
        log_prob = (-(noise * noise) / (2.0 * self.std * self.std) - self.log_std
                    - math.log(math.sqrt(2.0 * math.pi))).sum(axis=1)
        return actions, values, log_prob, h_new, c_new

    def values(self, obs: np.ndarray, h_vf: np.ndarray, c_vf: np.ndarray) -> np.ndarray:
        """The critic's values (N, 1) of one step from critic states (N, H), no resets."""
        gates = h_vf @ self.w_h[1]
        gates += obs.astype(np.float32, copy=False) @ self.w_x[:, 4 * self.hidden:]
        gates += self.b_x[4 * self.hidden:]
        h_new, _ = self._cells(gates, c_vf)
        return _run_numpy_mlp(_run_numpy_mlp(h_new, self.vf_layers), self.value_layer)


ALIGN_BYTES = 64
"""Alignment of every parameter slot in :class:`FlatAdam`'s buffers (a cache line, and the
alignment torch's CPU allocator gives a fresh tensor)."""


def _aligned_offsets(numels: list[int], item_bytes: int = 4) -> tuple[list[int], int]:
    """Element offsets of consecutive slots of ``numels`` elements, each rounded up to a
    multiple of :data:`ALIGN_BYTES`, and the total length.

    :param numels: elements per slot.
    :param item_bytes: bytes per element (4 for float32).
    """
    step = ALIGN_BYTES // item_bytes
    offsets, total = [], 0
    for n in numels:
        offsets.append(total)
        total += -(-n // step) * step
    return offsets, total


def _aligned_zeros(n: int, dtype: th.dtype) -> th.Tensor:
    """A zero CPU tensor of ``n`` elements whose data starts at an :data:`ALIGN_BYTES`
    boundary (sliced out of a slightly longer one: the allocator's alignment is not part
    of torch's API)."""
    item = th.empty(0, dtype=dtype).element_size()
    spare = ALIGN_BYTES // item
    raw = th.zeros(n + spare, dtype=dtype)
    start = (-raw.data_ptr() % ALIGN_BYTES) // item
    return raw[start:start + n]


class FlatAdam:
    """A policy's ``torch.optim.Adam`` stepped as ONE tensor.

    The parameters, their gradients and Adam's two moment estimates become views of four
    flat buffers (every parameter's slot starts at a 64-byte boundary), so that zeroing the
    gradients, clipping their norm and the Adam update are a handful of operations on one
    tensor instead of a few per parameter (21 here). The optimiser keeps its per-parameter
    state (those views, and one shared step counter), so its ``state_dict`` and the saved
    model are those of the stock one; the update is
    ``torch.optim.Adam``'s own, run on the flat tensor with the same hyperparameters, so
    it is element for element the stock update (the gradient norm of the clipping is summed
    in another order: equal to float rounding).

    Build it again (:meth:`bound` says when) after anything replaced the parameters, the
    gradients or the optimiser state (loading a model, ``zero_grad(set_to_none=True)``).
    """

    def __init__(self, optimizer: th.optim.Adam) -> None:
        """:param optimizer: an Adam with one parameter group, all parameters dense float
        tensors on one device, either no state yet or the same step count everywhere
        (check with :meth:`supports`)."""
        self.optimizer = optimizer
        group = optimizer.param_groups[0]
        self.params: list[nn.Parameter] = list(group["params"])
        # Every parameter's slot starts at a 64-byte boundary: a view at an odd offset
        # (the one-element log_std comes first) makes BLAS take another kernel than for
        # the aligned tensors of a loaded model, and the actions differ by float rounding.
        # The padding between slots is zero in all four buffers and stays zero: its
        # gradient is zero, so Adam's moments and update there are zero too.
        self.offsets, total = _aligned_offsets([p.numel() for p in self.params])
        self.param = _aligned_zeros(total, self.params[0].dtype)
        self.grad = _aligned_zeros(total, self.params[0].dtype)
        states = [optimizer.state[p] for p in self.params]
        exp_avg = _aligned_zeros(total, self.params[0].dtype)
        exp_avg_sq = _aligned_zeros(total, self.params[0].dtype)
        step = states[0]["step"].clone() if states[0] else th.tensor(0.0)
        self._views: list[tuple[th.Tensor, th.Tensor, th.Tensor]] = []
        for p, state, offset in zip(self.params, states, self.offsets, strict=True):
            p_flat, g_flat, m_flat, v_flat = (t[offset:offset + p.numel()].view_as(p) for t in
                                              (self.param, self.grad, exp_avg, exp_avg_sq))
            p_flat.copy_(p.detach())
            if state:
                m_flat.copy_(state["exp_avg"])
                v_flat.copy_(state["exp_avg_sq"])
            p.data = p_flat
            p.grad = g_flat
            # One step tensor for all: the flat update's in-place increment counts for every
            # parameter, as the per-parameter updates would.
            optimizer.state[p] = {"step": step, "exp_avg": m_flat, "exp_avg_sq": v_flat}
            self._views.append((p.grad, m_flat, v_flat))
        self._step = step
        options = {key: value for key, value in group.items() if key != "params"}
        options.update(foreach=False, fused=False)
        self.inner = th.optim.Adam([self.param], **options)
        self.inner.state[self.param] = {"step": step, "exp_avg": exp_avg,
                                        "exp_avg_sq": exp_avg_sq}
        self.param.grad = self.grad

    @staticmethod
    def supports(optimizer: th.optim.Optimizer) -> bool:
        """Whether ``optimizer`` can be stepped flat: a plain ``torch.optim.Adam`` with one
        parameter group of dense float32 CPU parameters that all require gradients, without
        AMSGrad, capturable or differentiable modes, and no state or a complete one with
        one step count."""
        if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
            return False
        group = optimizer.param_groups[0]
        if (group["amsgrad"] or group["capturable"] or group["differentiable"]
                or isinstance(group["lr"], th.Tensor)):
            return False
        params = group["params"]
        if not params or any(p.dtype != th.float32 or p.device.type != "cpu" or p.is_sparse
                             or not p.requires_grad for p in params):
            return False
        states = [optimizer.state.get(p, {}) for p in params]
        if not any(states):
            return True
        return (all(set(s) == {"step", "exp_avg", "exp_avg_sq"}
                    and isinstance(s["step"], th.Tensor) for s in states)
                and len({float(s["step"]) for s in states}) == 1)

    def bound(self) -> bool:
        """Whether the parameters, gradients and state are still this object's views."""
        item, base = self.param.element_size(), self.param.data_ptr()
        for p, (grad, exp_avg, exp_avg_sq), offset in zip(self.params, self._views,
                                                          self.offsets, strict=True):
            state = self.optimizer.state.get(p, {})
            if (p.data_ptr() != base + offset * item or p.grad is not grad
                    or state.get("exp_avg") is not exp_avg
                    or state.get("exp_avg_sq") is not exp_avg_sq
                    or state.get("step") is not self._step):
                return False
        group_params = self.optimizer.param_groups[0]["params"]
        return len(group_params) == len(self.params) and all(
            a is b for a, b in zip(group_params, self.params, strict=True))

    def sync_hyperparameters(self) -> None:
        """Copy the learning rate (and any other option) the policy's optimiser has now."""
        inner = self.inner.param_groups[0]
        for key, value in self.optimizer.param_groups[0].items():
            if key not in ("params", "foreach", "fused"):
                inner[key] = value

    def zero_grad(self) -> None:
        self.grad.zero_()

    def clip_grad_norm_(self, max_norm: float) -> None:
        """``torch.nn.utils.clip_grad_norm_`` over all parameters (2-norm)."""
        total_norm = th.linalg.vector_norm(self.grad)
        self.grad.mul_(th.clamp(max_norm / (total_norm + 1e-6), max=1.0))

    def step(self) -> None:
        self.inner.step()


class TimeMajorBatch(NamedTuple):
    """A padded minibatch laid out as the LSTM consumes it, for :meth:`FastRecurrentPPO.train`.

    Rows of the padded fields are time-major (row ``t × n_seq + s`` is step ``t`` of
    sequence ``s``), so the LSTM reads them and the heads read its output without a
    transpose; padding rows are zero. The loss targets hold only the valid steps, in the
    order ``valid`` selects them from the padded rows.
    """

    observations: th.Tensor
    """(max_len × n_seq, *obs_shape) padded observations."""
    actions: th.Tensor
    """(max_len × n_seq, action_dim) padded actions."""
    valid: th.Tensor
    """(n_valid,) int64: indices of the valid (not padded) rows, ascending."""
    old_values: th.Tensor
    """(n_valid,) values at collection."""
    old_log_prob: th.Tensor
    """(n_valid,) log-probabilities at collection."""
    advantages: th.Tensor
    """(n_valid,) GAE advantages."""
    returns: th.Tensor
    """(n_valid,) value targets."""
    lstm_states: RNNStates
    """States before each sequence's first step, (n_layers, n_seq, hidden) each."""
    keep: th.Tensor
    """(1, n_seq, 1) 1 − episode start of each sequence's first step (the buffer cuts
    sequences at every start, so there are none later in a sequence)."""


class FastRecurrentActorCriticPolicy(RecurrentActorCriticPolicy):
    """``RecurrentActorCriticPolicy`` whose LSTM pass runs whole padded sequences in one call.

    Same parameters, same state dict, same results as the stock policy: only
    :meth:`_process_sequence` differs (see :func:`process_sequence`), and
    :meth:`evaluate_time_major` is added for :meth:`FastRecurrentPPO.train`.
    """

    @staticmethod
    def _process_sequence(features: th.Tensor, lstm_states: LSTMStates,
                          episode_starts: th.Tensor, lstm: nn.LSTM) -> tuple[th.Tensor, LSTMStates]:
        return process_sequence(features, lstm_states, episode_starts, lstm)

    def evaluate_time_major(self, batch: TimeMajorBatch
                            ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """``evaluate_actions`` on a :class:`TimeMajorBatch`, for the valid steps only.

        For the layout :meth:`NumpyPolicyStep.supports` (the default). The LSTMs read the
        time-major rows as they are and the heads read the LSTMs' time-major output, so no
        transposes; the Gaussian's log-probability and entropy are
        ``torch.distributions.Normal``'s formulas written out (no distribution objects).

        :return: values (n_valid,), log-probabilities (n_valid,) and the entropy, which is
            the same for every step of a state-independent Gaussian (a scalar).
        """
        keep = batch.keep
        n_seq = keep.shape[1]
        features = batch.observations.view(-1, n_seq, self.lstm_actor.input_size)
        (h_pi, c_pi), (h_vf, c_vf) = batch.lstm_states
        out_pi, _ = self.lstm_actor(features, (keep * h_pi, keep * c_pi))
        out_vf, _ = self.lstm_critic(features, (keep * h_vf, keep * c_vf))
        latent_pi = run_sequential(out_pi.view(-1, out_pi.shape[-1]),
                                   self.mlp_extractor.policy_net)
        latent_vf = run_sequential(out_vf.view(-1, out_vf.shape[-1]),
                                   self.mlp_extractor.value_net)
        valid = batch.valid
        values = nn.functional.linear(latent_vf, self.value_net.weight,
                                      self.value_net.bias).flatten().index_select(0, valid)
        mean_actions = nn.functional.linear(latent_pi, self.action_net.weight,
                                            self.action_net.bias)
        action_std = th.ones_like(mean_actions) * self.log_std.exp()
        log_prob = (-((batch.actions - mean_actions) ** 2) / (2 * action_std**2)
                    - action_std.log() - math.log(math.sqrt(2 * math.pi))).sum(dim=1)
        log_prob = log_prob.index_select(0, valid)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + self.log_std.exp().log()).sum()
        return values, log_prob, entropy


class FastMlpLstmPolicy(FastRecurrentActorCriticPolicy):
    """The fast counterpart of sb3-contrib's ``MlpLstmPolicy``."""


class FastRecurrentRolloutBuffer(RecurrentRolloutBuffer):
    """``RecurrentRolloutBuffer`` that pads a minibatch with one vectorised gather.

    The stock buffer builds one tensor per sequence and calls ``pad_sequence`` once per field
    (and once more to learn the padded length). ``get`` yields the same tensors;
    :meth:`get_time_major` the same minibatches laid out for :meth:`FastRecurrentPPO.train`.
    """

    def reset(self) -> None:
        super().reset()
        self._tables: tuple[np.ndarray, np.ndarray] | None = None

    def get_time_major(self, batch_size: int) -> Generator[TimeMajorBatch, None, None]:
        """The minibatches of ``get(batch_size)`` as :class:`TimeMajorBatch`: the same
        sequences and the same shuffle (the same single ``np.random.randint`` draw)."""
        assert self.full, "Rollout buffer must be full before sampling from it"
        if not self.generator_ready:
            # What get() does first: states to (steps, envs, layers, dim), then every field
            # flattened env-major, keeping the time order.
            for name in ("hidden_states_pi", "cell_states_pi", "hidden_states_vf",
                         "cell_states_vf"):
                self.__dict__[name] = self.__dict__[name].swapaxes(1, 2)
            for name in ("observations", "actions", "values", "log_probs", "advantages",
                         "returns", "hidden_states_pi", "cell_states_pi", "hidden_states_vf",
                         "cell_states_vf", "episode_starts"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        n_total = self.buffer_size * self.n_envs
        split_index = np.random.randint(n_total)
        indices = np.concatenate((np.arange(split_index, n_total), np.arange(split_index)))
        env_change = np.zeros((self.buffer_size, self.n_envs))
        env_change[0, :] = 1.0
        env_change = self.swap_and_flatten(env_change)
        for start in range(0, n_total, batch_size):
            yield self._time_major_batch(indices[start:start + batch_size], env_change)

    def _time_major_batch(self, batch_inds: np.ndarray, env_change: np.ndarray
                          ) -> TimeMajorBatch:
        if self._tables is None:
            # All per-step fields in two tables, gathered with one indexing each.
            n = self.buffer_size * self.n_envs
            self._tables = (
                np.concatenate([self.observations.reshape(n, -1),
                                self.actions.reshape(n, -1)], axis=1).astype(np.float32),
                np.stack([self.values, self.log_probs, self.advantages, self.returns],
                         axis=1).reshape(n, 4).astype(np.float32))
        padded_table, targets_table = self._tables
        seq_starts, _, _ = create_sequencers(self.episode_starts[batch_inds],
                                             env_change[batch_inds], self.device)
        n_batch = len(batch_inds)
        lengths = np.append(seq_starts[1:], n_batch) - seq_starts
        n_seq, max_length = len(seq_starts), int(lengths.max())
        step = np.arange(max_length)
        valid = step[:, None] < lengths[None, :]  # (max_length, n_seq), time-major
        gather = batch_inds[np.minimum(seq_starts[None, :] + step[:, None], n_batch - 1)]
        rows = padded_table[gather.reshape(-1)]
        flat_valid = valid.reshape(-1)
        rows[~flat_valid] = 0.0
        targets = th.from_numpy(targets_table[gather.reshape(-1)[flat_valid]])
        obs_dim = padded_table.shape[1] - self.action_dim
        rows_t = th.from_numpy(rows)
        first = batch_inds[seq_starts]

        def states(array: np.ndarray) -> th.Tensor:
            # (n_envs × n_steps, n_layers, dim) -> (n_layers, n_seq, dim)
            return th.from_numpy(np.ascontiguousarray(array[first].swapaxes(0, 1)))

        keep = 1.0 - self.episode_starts[first].astype(np.float32)
        return TimeMajorBatch(
            observations=rows_t[:, :obs_dim].reshape((-1, *self.obs_shape)),
            actions=rows_t[:, obs_dim:],
            valid=th.from_numpy(np.flatnonzero(flat_valid)),
            old_values=targets[:, 0], old_log_prob=targets[:, 1],
            advantages=targets[:, 2], returns=targets[:, 3],
            lstm_states=RNNStates((states(self.hidden_states_pi), states(self.cell_states_pi)),
                                  (states(self.hidden_states_vf), states(self.cell_states_vf))),
            keep=th.from_numpy(keep).view(1, n_seq, 1))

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

    def _excluded_save_params(self) -> list[str]:
        # The flat optimiser views are rebuilt on the next train(); they are not model data.
        return [*super()._excluded_save_params(), "_flat_adam"]

    def _flat_optimizer(self) -> FlatAdam | None:
        """The policy optimiser's :class:`FlatAdam`, (re)built if needed; None if it does
        not apply (then the stock per-parameter update runs)."""
        optimizer = self.policy.optimizer
        flat = getattr(self, "_flat_adam", None)
        if flat is not None and flat.optimizer is optimizer and flat.bound():
            return flat
        self._flat_adam = FlatAdam(optimizer) if FlatAdam.supports(optimizer) else None
        return self._flat_adam

    def train(self) -> None:
        """``RecurrentPPO.train`` with the same losses, updates and logs, computed cheaper.

        Differences in *how*, not in what: the minibatches are the stock ones laid out
        time-major (:meth:`FastRecurrentRolloutBuffer.get_time_major`), evaluated without
        transposes or distribution objects (:meth:`FastRecurrentActorCriticPolicy.
        evaluate_time_major`), with the loss terms taken over the valid steps (stock masks
        the padding out of every mean: the same means); and the gradient step (zeroing,
        norm clipping, Adam) runs on one flat tensor (:class:`FlatAdam`). Falls back to the
        stock ``train`` for other policy layouts, buffers or optimisers.
        """
        policy = self.policy
        if (not isinstance(policy, FastRecurrentActorCriticPolicy)
                or not isinstance(self.rollout_buffer, FastRecurrentRolloutBuffer)
                or not NumpyPolicyStep.supports(policy)):
            return super().train()
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        flat = self._flat_optimizer()
        if flat is None:
            return super().train()
        flat.sync_hyperparameters()
        clip_range = self.clip_range(self._current_progress_remaining)
        clip_range_vf = (None if self.clip_range_vf is None
                         else self.clip_range_vf(self._current_progress_remaining))
        entropy_losses, pg_losses, value_losses, clip_fractions = [], [], [], []
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for batch in self.rollout_buffer.get_time_major(self.batch_size):
                values, log_prob, entropy = policy.evaluate_time_major(batch)
                advantages = batch.advantages
                if self.normalize_advantage:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                log_ratio = log_prob - batch.old_log_prob
                ratio = th.exp(log_ratio)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.mean(th.min(policy_loss_1, policy_loss_2))
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                if clip_range_vf is None:
                    values_pred = values
                else:
                    values_pred = batch.old_values + th.clamp(values - batch.old_values,
                                                              -clip_range_vf, clip_range_vf)
                value_loss = th.mean((batch.returns - values_pred) ** 2)
                value_losses.append(value_loss.item())
                entropy_loss = -entropy
                entropy_losses.append(entropy_loss.item())
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                with th.no_grad():
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: "
                              f"{approx_kl_div:.2f}")
                    break
                flat.zero_grad()
                loss.backward()
                flat.clip_grad_norm_(self.max_grad_norm)
                flat.step()
            self._n_updates += 1
            if not continue_training:
                break
        explained_var = explained_variance(self.rollout_buffer.values.flatten(),
                                           self.rollout_buffer.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if hasattr(policy, "log_std"):
            self.logger.record("train/std", th.exp(policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        """The stock ``RecurrentPPO.collect_rollouts`` with the policy steps in numpy.

        Same loop, same callbacks, same buffer contents up to float32 rounding of the
        network outputs (:class:`NumpyPolicyStep`; the random draws are the same). The LSTM
        states travel as (2, N, H) arrays, actor then critic; the buffer and
        ``_last_lstm_states`` get torch views of them. Falls back to the stock loop where
        that does not apply (gSDE, a GPU, dict observations, other policy layouts).

        :param env: the training VecEnv.
        :param callback: called at every step and at the rollout's start and end.
        :param rollout_buffer: filled with ``n_rollout_steps`` steps of every env.
        :param n_rollout_steps: steps per env.
        :return: False if a callback stopped the rollout early.
        """
        policy = self.policy
        if (self.use_sde or self.device.type != "cpu"
                or not isinstance(self.action_space, spaces.Box)
                or not isinstance(rollout_buffer, RecurrentRolloutBuffer)
                or isinstance(self._last_obs, dict) or not NumpyPolicyStep.supports(policy)):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        policy.set_training_mode(False)
        net = NumpyPolicyStep(policy)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        states = self._last_lstm_states
        h = np.concatenate([states.pi[0].numpy(), states.vf[0].numpy()])
        c = np.concatenate([states.pi[1].numpy(), states.vf[1].numpy()])
        low, high = self.action_space.low, self.action_space.high
        dones = self._last_episode_starts
        new_obs = self._last_obs
        while n_steps < n_rollout_steps:
            starts = np.asarray(self._last_episode_starts)
            # Exactly 1.0 - start for the 0/1 flags (the stock code's 1 - float(start)).
            keep = (np.logical_not(starts).astype(np.float32).reshape(-1, 1)
                    if starts.any() else None)
            result = net.step(np.asarray(self._last_obs), h, c, keep)
            if result is None:
                # NaN means: the stock forward raises torch.distributions' own error.
                policy(obs_as_tensor(self._last_obs, self.device), self._last_lstm_states,
                       th.as_tensor(starts, dtype=th.float32))
                raise RuntimeError("NaN in the policy's action means")
            actions, values, log_probs, h, c = result
            clipped_actions = np.clip(actions, low, high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            # Truncated episodes bootstrap with the value of their terminal observation.
            for idx in np.flatnonzero(dones):
                info = infos[idx]
                if (info.get("terminal_observation") is not None
                        and info.get("TimeLimit.truncated", False)):
                    terminal_obs = np.asarray(info["terminal_observation"],
                                              dtype=np.float32).reshape(1, -1)
                    terminal_value = net.values(terminal_obs, h[1, idx:idx + 1],
                                                c[1, idx:idx + 1])[0, 0]
                    rewards[idx] += self.gamma * terminal_value
            rollout_buffer.add(self._last_obs, actions, rewards, self._last_episode_starts,
                               th.from_numpy(values), th.from_numpy(log_probs),
                               lstm_states=self._last_lstm_states)
            self._last_obs = new_obs
            self._last_episode_starts = dones
            self._last_lstm_states = RNNStates((th.from_numpy(h[0:1]), th.from_numpy(c[0:1])),
                                               (th.from_numpy(h[1:2]), th.from_numpy(c[1:2])))
        keep = np.logical_not(dones).astype(np.float32).reshape(-1, 1)
        values = net.values(np.asarray(new_obs), h[1] * keep, c[1] * keep)
        rollout_buffer.compute_returns_and_advantage(last_values=th.from_numpy(values),
                                                     dones=dones)
        callback.on_rollout_end()
        return True
