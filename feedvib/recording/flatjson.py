"""Fixed-layout JSON messages of the flat channels, many at a time: the writer's batch
encoder and the reader's fast path.

The writer emits every ``/axis/state`` and ``/deflection`` message as one flat JSON object
whose keys come in the declared order (:attr:`~feedvib.recording.schema.ChannelSpec.fields`),
with no whitespace: ``{"time_s":0.001,"plc_cycle":1,…}``. :func:`encode_messages` formats a
batch of them with Arrow (shortest round-trip floats, like ``repr``). :func:`decode_messages`
parses a whole channel out of the decompressed chunk records, block by block, with a few
dozen numpy passes per block and no Python per message:

1. the channel's records are copied into the block and their binary headers blanked; the
   separators of the messages are then exactly the commas of the block, ``k - 1`` per
   message (checked: the count, and each message's first and last inside it);
2. every key, with its quotes and colon, is compared in full at the place the layout puts
   it (16-byte windows read at once from an unaligned view);
3. per field, one Arrow string array spans the whole block — odd entries the values, even
   entries (null) whatever lies between — so Arrow's cast parses the values where they lie
   into float64/int64; the shortest round-trip text gives back the same double, as
   ``json.loads`` does.

Numbers must look like JSON numbers at both ends (``-`` or a digit first, a digit last, no
leading zero; Arrow alone would also take ``.5``, ``+1``, ``5.``, ``inf``, ``01``; it still
takes ``1.e5``, which no JSON encoder writes), ``null`` is a missing float, strings
must be quoted, valid UTF-8 and without escapes. Whenever a check fails the function returns
None and the caller parses the messages with ``json.loads``: slower, never different.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pandas as pd

from feedvib.recording.schema import ChannelSpec

#: Record header in front of each message's data: opcode, length, channel, sequence, 2 × time.
MESSAGE_HEAD_BYTES = 31
#: Messages are parsed in blocks of about this many buffer bytes (stays in the CPU cache).
BLOCK_BYTES = 1 << 20
#: Threads that parse blocks at once (numpy's and Arrow's loops release the GIL).
WORKERS = min(2, os.cpu_count() or 1)

_MASKS = np.array([(1 << (8 * k)) - 1 for k in range(9)], np.uint64)  # low k bytes of a word
_NUMBER_FIRST = np.zeros(256, np.bool_)
_NUMBER_FIRST[list(b"-0123456789")] = True
_DIGIT = np.zeros(256, np.bool_)
_DIGIT[list(b"0123456789")] = True
_SPACES = np.uint64(int.from_bytes(b" " * 8, "little"))


def _windows(block: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The 16 bytes at each byte position ``at`` of ``block``: shape ``at.shape + (2,)`` u64."""
    view = np.ndarray((len(block) - 15,), "V16", buffer=block, strides=(1,))
    return view[at].view("<u8").reshape(*at.shape, 2)


class _Layout:
    """What the messages of one flat channel must look like, as word patterns."""

    def __init__(self, spec: ChannelSpec) -> None:
        self.fields, self.dtypes = spec.fields, spec.dtypes
        # After the '{' or the separating ',' comes "name": (brace and commas are known).
        keys = [b'"' + f.encode() + b'":' for f in spec.fields]
        self.key_lengths = np.array([len(p) for p in keys], np.int64)
        self.pieces = []  # (byte offset, (k, 2) wanted words, (k, 2) masks) per 16 bytes
        for off in range(0, max(map(len, keys)), 16):
            want = np.zeros((len(keys), 2), np.uint64)
            mask = np.zeros((len(keys), 2), np.uint64)
            for j, key in enumerate(keys):
                for w in range(2):
                    part = key[off + 8 * w:off + 8 * w + 8]
                    want[j, w] = int.from_bytes(part, "little")
                    mask[j, w] = _MASKS[len(part)]
            self.pieces.append((off, want, mask))
        self.pad_bytes = 16 * len(self.pieces) + 32


def _decode_block(block: np.ndarray, records: np.ndarray, layout: _Layout,
                  out: list[np.ndarray]) -> bool:
    """Parse the message records starting at ``records``, which fill ``block`` back to back,
    into ``out`` (one array per field, of the block's length); False: the layout does not hold.

    :param block: the records (header and data each), then ``layout.pad_bytes`` zero bytes;
        its headers are overwritten.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    n, k = len(records), len(layout.fields)
    size = len(block) - layout.pad_bytes
    # Blank the headers (binary: any byte may be a comma), then a message's separators are
    # exactly the commas of its data.
    words = np.ndarray((len(block) - 7,), "<u8", buffer=block, strides=(1,))
    for off in (0, 8, 16, MESSAGE_HEAD_BYTES - 8):
        words[records + off] = _SPACES
    starts = records + MESSAGE_HEAD_BYTES
    closing = np.empty(n, np.int64)
    closing[:-1] = records[1:] - 1
    closing[-1] = size - 1
    if not ((block[starts] == ord("{")).all() and (block[closing] == ord("}")).all()):
        return False
    commas = np.flatnonzero(block[:size] == ord(","))
    if len(commas) != n * (k - 1):
        return False
    separators = commas.reshape(n, k - 1)
    # Every message's k - 1 commas lie inside it, and there are n (k - 1): k - 1 in each.
    if k > 1 and not ((separators[:, 0] > starts).all()
                      and (separators[:, -1] < closing).all()):
        return False
    at = np.empty((k, n), np.int64)  # where each key's opening quote is
    at[0] = starts + 1
    at[1:] = separators.T + 1
    for off, want, mask in layout.pieces:
        window = _windows(block, at + off)
        for w in (0, 1):  # word by word: numpy is slow on an innermost axis of length 2
            if not ((window[..., w] & mask[:, w, None]) == want[:, w, None]).all():
                return False
    value_start = at
    value_start += layout.key_lengths[:, None]
    value_end = np.empty((k, n), np.int64)
    value_end[:-1] = separators.T
    value_end[-1] = closing
    data = pa.py_buffer(block)
    # One Arrow string array per field over the whole block: odd entries are the values,
    # even ones (null) what lies between; Arrow's cast parses only the valid entries.
    offsets = np.empty(2 * n + 2, np.int32)
    offsets[0], offsets[-1] = 0, size
    alternate = pa.py_buffer(np.full((2 * n + 1 + 7) // 8, 0xAA, np.uint8))
    for j, dtype in enumerate(layout.dtypes):
        first, last = block[value_start[j]], block[value_end[j] - 1]
        valid, null = alternate, None
        if dtype == "string":
            if not ((first == ord('"')).all() and (last == ord('"')).all()
                    and (value_end[j] - value_start[j] >= 2).all()):
                return False
            offsets[1:-1:2] = value_start[j] + 1  # the text between the quotes
            offsets[2:-1:2] = value_end[j] - 1
        else:
            # JSON numbers start with '-' or a digit and end in a digit (Arrow would also
            # take '.5', '+1', '5.', 'inf'); 'null' is a missing float.
            number = _NUMBER_FIRST[first] & _DIGIT[last]
            # …and have no leading zero ('01', '-01'; Arrow reads them as 1 and -1).
            lead = value_start[j] + (first == ord("-"))
            zero = np.flatnonzero(block[lead] == ord("0"))
            if len(zero):
                number[zero] &= ~_DIGIT[block[lead[zero] + 1]] | (lead[zero] + 1
                                                                   >= value_end[j][zero])
            if not number.all():
                null = ~number
                span = value_start[j][null]
                null[null] = ((first[null] == ord("n")) & (last[null] == ord("l"))
                              & (value_end[j][null] - span == 4) & (block[span + 1] == ord("u"))
                              & (block[span + 2] == ord("l")))
                if dtype != "float64" or not (number | null).all():
                    return False
                bits = np.zeros(2 * n + 1, np.bool_)
                bits[1::2] = ~null
                valid = pa.py_buffer(np.packbits(bits, bitorder="little"))
            offsets[1:-1:2] = value_start[j]
            offsets[2:-1:2] = value_end[j]
        array = pa.Array.from_buffers(pa.string(), 2 * n + 1,
                                      [valid, pa.py_buffer(offsets), data])
        try:
            if dtype == "string":
                array.validate(full=True)  # UTF-8 (of the valid entries)
                if pc.any(pc.match_substring_regex(array, r'["\\]')).as_py():
                    return False  # escapes or stray quotes: json.loads decides
                out[j][:] = array.to_numpy(zero_copy_only=False)[1::2]
                continue
            parsed = pc.cast(array, pa.float64() if dtype == "float64" else pa.int64())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return False
        out[j][:] = np.frombuffer(parsed.buffers()[1], dtype, count=2 * n + 1)[1::2]
        if null is not None:
            out[j][null] = np.nan
    return True


def decode_messages(pieces: Sequence[bytes], offsets: np.ndarray, spec: ChannelSpec,
                    block_bytes: int = BLOCK_BYTES, workers: int | None = None
                    ) -> pd.DataFrame | None:
    """A DataFrame of the fixed-layout messages whose records start at ``offsets``.

    :param pieces: decompressed chunk records (opcode, length, … per record), in file order;
        offsets count through them as if they were joined.
    :param offsets: (N,) sorted offsets of the channel's message records.
    :param spec: the channel (its ``fields`` and ``dtypes``; must be a flat channel).
    :param block_bytes: messages are parsed in blocks of about this many bytes of records.
    :param workers: threads parsing blocks at once (numpy and Arrow release the GIL);
        default :data:`WORKERS`.
    :returns: one column per field with the spec's dtypes (strings as objects), or None if
        any message does not follow the layout (parse those with ``json.loads``).
    """
    n = len(offsets)
    if not spec.fields or n == 0:
        return None
    layout = _Layout(spec)
    offsets = np.asarray(offsets, np.int64)
    sizes = np.array([len(p) for p in pieces], np.int64)
    piece_start = np.concatenate([[0], np.cumsum(sizes)])
    piece = np.searchsorted(piece_start, offsets, "right") - 1
    local = offsets - piece_start[np.maximum(piece, 0)]
    if piece[0] < 0 or piece[-1] >= len(pieces) or not (local + MESSAGE_HEAD_BYTES
                                                        <= sizes[piece]).all():
        return None
    # Record length: the u64 after the opcode (unaligned reads, piece by piece).
    arrays = [np.frombuffer(p, np.uint8) for p in pieces]
    lengths = np.empty(n, np.uint64)
    cuts = np.searchsorted(piece, np.arange(len(pieces) + 1))
    for p in np.flatnonzero(np.diff(cuts)).tolist():
        words = np.ndarray((len(arrays[p]) - 7,), "<u8", buffer=arrays[p], strides=(1,))
        lengths[cuts[p]:cuts[p + 1]] = words[local[cuts[p]:cuts[p + 1]] + 1]
    if int(lengths.max()) >= 1 << 31 or int(lengths.min()) < MESSAGE_HEAD_BYTES - 9 + 2:
        return None
    ends = local + 9 + lengths.astype(np.int64)
    if not (ends <= sizes[piece]).all() or (n > 1 and not (offsets[1:] >= offsets[:-1] + (
            ends - local)[:-1]).all()):
        return None
    # Blocks of about block_bytes of this channel's records; records that follow each other
    # in a piece (runs) are copied into the block in one slice.
    record_end = np.cumsum(ends - local)
    cuts = np.searchsorted(record_end, np.arange(block_bytes, int(record_end[-1]), block_bytes))
    bounds = [0, *np.unique(cuts[(cuts > 0) & (cuts < n)]).tolist(), n]
    breaks = np.flatnonzero((local[1:] != ends[:-1]) | (piece[1:] != piece[:-1])) + 1
    columns = [np.empty(n, object if t == "string" else t) for t in spec.dtypes]

    scratch = threading.local()

    def parse(a: int, b: int) -> bool:
        base = int(record_end[a - 1]) if a else 0
        size = int(record_end[b - 1]) - base
        if size >= 1 << 31:
            return False
        # One buffer per thread, reused: a fresh one per block costs page faults.
        spare = getattr(scratch, "block", None)
        if spare is None or len(spare) < size + layout.pad_bytes:
            spare = scratch.block = np.empty(max(size + layout.pad_bytes, 2 * block_bytes),
                                             np.uint8)
        block = spare[:size + layout.pad_bytes]
        block[size:] = 0
        runs = [a, *breaks[np.searchsorted(breaks, a, "right"):
                            np.searchsorted(breaks, b, "left")].tolist(), b]
        pos = 0
        for r0, r1 in zip(runs[:-1], runs[1:], strict=True):
            lo, hi = int(local[r0]), int(ends[r1 - 1])
            block[pos:pos + hi - lo] = arrays[int(piece[r0])][lo:hi]
            pos += hi - lo
        records = (record_end[a:b] - base) - (ends[a:b] - local[a:b])
        return _decode_block(block, records, layout, [c[a:b] for c in columns])

    spans = list(zip(bounds[:-1], bounds[1:], strict=True))
    workers = WORKERS if workers is None else workers
    if workers > 1 and len(spans) > 1:
        with ThreadPoolExecutor(min(workers, len(spans))) as pool:
            ok = all(pool.map(lambda span: parse(*span), spans))
    else:
        ok = all(parse(a, b) for a, b in spans)
    if not ok:
        return None
    # Strings stay Python objects, as the json path gives them (pandas would infer its own
    # string dtype from an object array).
    return pd.DataFrame({name: pd.Series(column, dtype=object, copy=False) if t == "string"
                         else column for name, column, t in zip(spec.fields, columns,
                                                                spec.dtypes, strict=True)},
                        copy=False)


# --- writing -------------------------------------------------------------------------------


def encode_messages(rows: Sequence[tuple], spec: ChannelSpec
                    ) -> tuple[bytes, np.ndarray, np.ndarray] | None:
    """The JSON of many messages of a flat channel at once, formatted by Arrow in C++.

    Floats are printed in their shortest round-trip form (as Python's ``repr``), so the
    file holds exactly the values given; NaN, ±inf and None become ``null`` (JSON has no
    NaN), negative zero ``-0.0`` (a JSON parser reads ``-0`` as the integer 0).

    :param rows: one tuple per message, the fields in the order of ``spec.fields``.
    :param spec: the channel.
    :returns: (the messages concatenated, (N,) byte length of each, (N,) first field as
        float64), or None if a value does not convert (encode those one by one).
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    n, k = len(rows), len(spec.fields)
    try:
        if "string" in spec.dtypes:
            columns: Sequence = list(zip(*rows, strict=True))
        else:  # all numbers: one C loop over the tuples instead of a transpose
            columns = np.fromiter(itertools.chain.from_iterable(rows), np.float64,
                                  n * k).reshape(n, k).T
        if len(columns) != k:
            return None
        texts = []
        first = None
        for column, dtype in zip(columns, spec.dtypes, strict=True):
            if dtype == "string":
                quoted = {value: json.dumps(str(value)) for value in set(column)}
                texts.append(pa.array([quoted[value] for value in column], pa.string()))
                continue
            if dtype == "int64" and isinstance(column, np.ndarray):
                if not (np.abs(column) < 2.0**53).all():
                    return None  # not exact in float64
            values = np.ascontiguousarray(column, np.float64 if dtype == "float64"
                                          else np.int64)
            if values.shape != (n,):
                return None
            if first is None:
                first = values.astype(np.float64)
            if dtype == "int64":
                texts.append(pc.cast(pa.array(values), pa.string()))
                continue
            finite = np.isfinite(values)
            text = pc.cast(pa.array(values, mask=~finite), pa.string())
            if not finite.all():
                text = pc.fill_null(text, "null")
            negative_zero = (values == 0) & np.signbit(values)
            if negative_zero.any():
                text = pc.if_else(pa.array(negative_zero), "-0.0", text)
            texts.append(text)
    except (TypeError, ValueError, OverflowError):
        return None
    if first is None:
        return None
    parts: list = []
    for j, (name, text) in enumerate(zip(spec.fields, texts, strict=True)):
        parts += [("{" if j == 0 else ",") + json.dumps(name) + ":", text]
    joined = pc.binary_join_element_wise(*parts, "}", "")
    _, offsets_buf, data_buf = joined.buffers()
    offsets = np.frombuffer(offsets_buf, np.int32, count=n + 1, offset=4 * joined.offset)
    payload = data_buf.to_pybytes()[offsets[0]:offsets[-1]]
    return payload, np.diff(offsets).astype(np.int64), first
