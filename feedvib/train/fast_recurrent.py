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
instead of one tensor per sequence (same tensors, bit for bit). Rollout collection is the
stock one: with seq_len 1 the stock forward is already a single LSTM call, and its cost per
env step shrinks with the number of envs stepped together (``FeedDriveVecEnv``).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import torch as th
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent.buffers import RecurrentRolloutBuffer, create_sequencers
from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
from sb3_contrib.common.recurrent.type_aliases import RecurrentRolloutBufferSamples, RNNStates
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import VecNormalize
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


class FastRecurrentActorCriticPolicy(RecurrentActorCriticPolicy):
    """``RecurrentActorCriticPolicy`` whose LSTM pass runs whole padded sequences in one call.

    Same parameters, same state dict, same results as the stock policy; only
    :meth:`_process_sequence` differs (see :func:`process_sequence`).
    """

    @staticmethod
    def _process_sequence(features: th.Tensor, lstm_states: LSTMStates,
                          episode_starts: th.Tensor, lstm: nn.LSTM) -> tuple[th.Tensor, LSTMStates]:
        return process_sequence(features, lstm_states, episode_starts, lstm)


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
        if type(self.rollout_buffer) is RecurrentRolloutBuffer:
            stock = self.rollout_buffer
            self.rollout_buffer = FastRecurrentRolloutBuffer(
                stock.buffer_size, stock.observation_space, stock.action_space,
                stock.hidden_state_shape, stock.device, gae_lambda=stock.gae_lambda,
                gamma=stock.gamma, n_envs=stock.n_envs)
