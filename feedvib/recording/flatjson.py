"""Fixed-layout JSON messages of the flat channels, many at a time (the reader's fast path).

The writer emits every ``/axis/state`` and ``/deflection`` message as one flat JSON object
whose keys come in the declared order (:attr:`~feedvib.recording.schema.ChannelSpec.fields`),
with no whitespace: ``{"time_s":0.001,"plc_cycle":1,…}``. :func:`decode_messages` parses a
whole channel out of the decompressed chunk records with a handful of numpy passes per block
and no Python per message:

1. the commas of a block are found once; a message's ``k - 1`` separators are the first
   ``k - 1`` commas after its opening brace, and the next comma must lie past its closing
   brace (so no value holds a comma);
2. every key, with its quotes, colon and the preceding ``{`` / ``,``, is compared in full
   at the place the layout puts it (8-byte words read from unaligned views, one fancy
   index per word of the key);
3. each value becomes an entry of an Arrow ``string_view`` array that points into the block
   (no copy of the text), which Arrow's cast parses into float64/int64 — the shortest
   round-trip text the writer printed gives back the same double, as ``json.loads`` does.

Numbers must look like JSON numbers at both ends (``-`` or a digit first, a digit last),
``null`` is a missing float, strings must be quoted without escapes. Whenever any check
fails the function returns None and the caller parses the messages with ``json.loads``:
slower, never different.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from feedvib.recording.schema import ChannelSpec

#: Record header in front of each message's data: opcode, length, channel, sequence, 2 × time.
MESSAGE_HEAD_BYTES = 31
#: Messages are parsed in blocks of about this many buffer bytes (stays in the CPU cache).
BLOCK_BYTES = 4 << 20

_MASKS = np.array([(1 << (8 * k)) - 1 for k in range(9)], np.uint64)  # low k bytes of a word
_NUMBER_FIRST = np.zeros(256, np.bool_)
_NUMBER_FIRST[list(b"-0123456789")] = True
_DIGIT = np.zeros(256, np.bool_)
_DIGIT[list(b"0123456789")] = True
_NULL = np.uint64(int.from_bytes(b"null", "little"))
_SPACES = np.uint64(int.from_bytes(b" " * 8, "little"))
_U32 = np.uint64(32)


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
        self.string = np.array([t == "string" for t in spec.dtypes])[:, None]
        self.pad_bytes = 16 * len(self.pieces) + 32


def _decode_block(block: np.ndarray, records: np.ndarray, layout: _Layout
                  ) -> list[np.ndarray] | None:
    """The columns of the message records starting at ``records`` that fill ``block``
    back to back (None: the layout does not hold).

    :param block: the records (header and data each), then ``layout.pad_bytes`` zero bytes.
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
        return None
    commas = np.flatnonzero(block[:size] == ord(","))
    if len(commas) != n * (k - 1):
        return None
    separators = commas.reshape(n, k - 1)
    # Every message's k - 1 commas lie inside it, and there are n (k - 1): k - 1 in each.
    if k > 1 and not ((separators[:, 0] > starts).all()
                      and (separators[:, -1] < closing).all()):
        return None
    at = np.empty((k, n), np.int64)  # where each key's opening quote is
    at[0] = starts + 1
    at[1:] = separators.T + 1
    for off, want, mask in layout.pieces:
        window = _windows(block, at + off)
        for w in (0, 1):  # word by word: numpy is slow on an innermost axis of length 2
            if not ((window[..., w] & mask[:, w, None]) == want[:, w, None]).all():
                return None
    value_start = at + layout.key_lengths[:, None]
    value_end = np.empty((k, n), np.int64)
    value_end[:-1] = separators.T
    value_end[-1] = closing
    first, last = block[value_start], block[value_end - 1]
    quoted = (first == ord('"')) & (last == ord('"')) & (value_end - value_start >= 2)
    null = first == ord("n")
    if null.any():  # only "null" (4 bytes) may start with n
        where = np.flatnonzero(null)
        span = value_start.ravel()[where]
        null.ravel()[where] = ((value_end.ravel()[where] - span == 4) & (block[span + 1] == ord("u"))
                               & (block[span + 2] == ord("l")) & (block[span + 3] == ord("l")))
    number = (_NUMBER_FIRST[first] & _DIGIT[last]) | null
    if not np.where(layout.string, quoted, number).all():
        return None
    data = pa.py_buffer(block)
    # One Arrow string array per field over the whole block: odd entries are the values,
    # even ones (null) what lies between; Arrow's cast parses only the valid entries.
    offsets = np.empty(2 * n + 2, np.int32)
    offsets[0], offsets[-1] = 0, size
    alternate = pa.py_buffer(np.full((2 * n + 1 + 7) // 8, 0xAA, np.uint8))
    columns = []
    for j, dtype in enumerate(layout.dtypes):
        string = dtype == "string"
        offsets[1:-1:2] = value_start[j] + string  # strings: the text between the quotes
        offsets[2:-1:2] = value_end[j] - string
        valid = alternate
        if null[j].any():
            if dtype != "float64":
                return None
            bits = np.zeros(2 * n + 1, np.bool_)
            bits[1::2] = ~null[j]
            valid = pa.py_buffer(np.packbits(bits, bitorder="little"))
        array = pa.Array.from_buffers(pa.string(), 2 * n + 1,
                                      [valid, pa.py_buffer(offsets), data])
        try:
            if string:
                array.validate(full=True)  # UTF-8 (of the valid entries)
                if pc.any(pc.match_substring_regex(array, r'["\\]')).as_py():
                    return None  # escapes or stray quotes: json.loads decides
                columns.append(array.to_numpy(zero_copy_only=False)[1::2].astype(object))
                continue
            parsed = pc.cast(array, pa.float64() if dtype == "float64" else pa.int64())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return None
        values = np.frombuffer(parsed.buffers()[1], dtype, count=2 * n + 1)[1::2].copy()
        if valid is not alternate:
            values[null[j]] = np.nan
        columns.append(values)
    return columns


def decode_messages(buffer: np.ndarray, offsets: np.ndarray, spec: ChannelSpec,
                    block_bytes: int = BLOCK_BYTES) -> pd.DataFrame | None:
    """A DataFrame of the fixed-layout messages whose records start at ``offsets``.

    :param buffer: uint8 array of decompressed chunk records (opcode, length, … per record).
    :param offsets: (N,) sorted offsets of the channel's message records in ``buffer``.
    :param spec: the channel (its ``fields`` and ``dtypes``; must be a flat channel).
    :param block_bytes: messages are parsed in blocks of about this many bytes of records.
    :returns: one column per field with the spec's dtypes (strings as objects), or None if
        any message does not follow the layout (parse those with ``json.loads``).
    """
    n = len(offsets)
    if not spec.fields or n == 0 or len(buffer) < MESSAGE_HEAD_BYTES:
        return None
    layout = _Layout(spec)
    offsets = np.asarray(offsets, np.int64)
    # Record length: the u64 after the opcode (an unaligned read; once per message).
    lengths = np.ndarray((len(buffer) - 7,), "<u8", buffer=buffer, strides=(1,))[offsets + 1]
    if int(lengths.max()) >= 1 << 31 or int(lengths.min()) < MESSAGE_HEAD_BYTES - 9 + 2:
        return None
    ends = offsets + 9 + lengths.astype(np.int64)
    if int(ends.max()) > len(buffer) or (n > 1 and not (offsets[1:] >= ends[:-1]).all()):
        return None
    # Where the channel's records follow each other directly (runs), copy them in one piece.
    record_end = np.cumsum(ends - offsets)
    cuts = np.searchsorted(record_end, np.arange(block_bytes, int(record_end[-1]), block_bytes))
    bounds = [0, *np.unique(cuts[(cuts > 0) & (cuts < n)]).tolist(), n]
    breaks = np.flatnonzero(offsets[1:] != ends[:-1]) + 1
    parts: list[list[np.ndarray]] = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        base = int(record_end[a - 1]) if a else 0
        size = int(record_end[b - 1]) - base
        if size >= 1 << 31:
            return None
        block = np.empty(size + layout.pad_bytes, np.uint8)
        block[size:] = 0
        runs = [a, *breaks[np.searchsorted(breaks, a, "right"):
                            np.searchsorted(breaks, b, "left")].tolist(), b]
        pos = 0
        for r0, r1 in zip(runs[:-1], runs[1:], strict=True):
            lo, hi = int(offsets[r0]), int(ends[r1 - 1])
            block[pos:pos + hi - lo] = buffer[lo:hi]
            pos += hi - lo
        records = (record_end[a:b] - base) - (ends[a:b] - offsets[a:b])
        columns = _decode_block(block, records, layout)
        if columns is None:
            return None
        parts.append(columns)
    return _frame([np.concatenate(c) if len(c) > 1 else c[0] for c in zip(*parts, strict=True)],
                  spec)


def _frame(columns: Sequence[np.ndarray], spec: ChannelSpec) -> pd.DataFrame:
    frame = pd.DataFrame(dict(zip(spec.fields, columns, strict=True)))
    for name, dtype in zip(spec.fields, spec.dtypes, strict=True):
        want = object if dtype == "string" else dtype
        if frame[name].dtype != want:
            frame[name] = frame[name].astype(want)
    return frame
