"""A reader of serialized `tf.Example` records that indexes them instead of parsing them.

An RLDS episode record holds every frame of every camera: tens of MB.  The protobuf parser
copies each frame into a Python `bytes` object and holds the GIL throughout, and joining the
frames copies them once more; decoding episodes in threads then runs one at a time (measured on
a 2-core CPU: 65 ms of GIL-held work per 300-frame 224x224 episode, a ceiling of about 4,600
frames/s however many threads decode).  This reader walks only the protobuf framing (a few
hundred varints per episode) and returns numpy views into the record: frames of equal size,
which lie in the record at a fixed stride, become one strided [t, ...] array without a copy.

Wire format (https://protobuf.dev/programming-guides/encoding/): Example{1: Features},
Features{1: repeated entry{1: key, 2: Feature}}, Feature{1: BytesList, 2: FloatList,
3: Int64List}, each list {1: repeated value} (floats and ints packed or not).
"""

from __future__ import annotations

import numpy as np

BYTES_LIST, FLOAT_LIST, INT64_LIST = 1, 2, 3
_LEN, _FIXED32, _VARINT, _FIXED64 = 2, 5, 0, 1


class WireError(ValueError):
    """The record is not a well-formed tf.Example (the message says where it broke)."""


def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        if pos >= end:
            raise WireError(f"truncated varint at byte {pos}")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise WireError(f"varint longer than 10 bytes at byte {pos}")


def _fields(buf: bytes, start: int, end: int):
    """(field number, wire type, value or (payload start, payload end)) of each field in [start, end)."""
    pos = start
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        field, wire = tag >> 3, tag & 7
        if wire == _LEN:
            n, pos = _varint(buf, pos, end)
            if pos + n > end:
                raise WireError(f"field {field} of {n} bytes at byte {pos} runs past its message's end {end}")
            yield field, wire, (pos, pos + n)
            pos += n
        elif wire == _VARINT:
            value, pos = _varint(buf, pos, end)
            yield field, wire, value
        elif wire in (_FIXED32, _FIXED64):
            width = 4 if wire == _FIXED32 else 8
            if pos + width > end:
                raise WireError(f"truncated fixed-width field {field} at byte {pos}")
            yield field, wire, (pos, pos + width)
            pos += width
        else:
            raise WireError(f"unsupported wire type {wire} (field {field}) at byte {pos}")


def index_features(raw: bytes) -> dict[str, tuple[int, int, int]]:
    """{feature key: (list kind, payload start, payload end)} of a serialized tf.Example."""
    features = {}
    for field, wire, span in _fields(raw, 0, len(raw)):
        if field != 1 or wire != _LEN:
            continue
        for efield, ewire, espan in _fields(raw, *span):
            if efield != 1 or ewire != _LEN:
                continue
            key, value = None, None
            for kfield, kwire, kspan in _fields(raw, *espan):
                if kfield == 1 and kwire == _LEN:
                    key = bytes(raw[kspan[0]:kspan[1]]).decode("utf-8")
                elif kfield == 2 and kwire == _LEN:
                    value = kspan
            if key is None:
                raise WireError(f"a feature entry without a key at byte {espan[0]}")
            kind = None
            for vfield, vwire, vspan in _fields(raw, *(value or (0, 0))):
                if vwire == _LEN and vfield in (BYTES_LIST, FLOAT_LIST, INT64_LIST):
                    kind, start, end = vfield, vspan[0], vspan[1]
            features[key] = (kind, start, end) if kind is not None else (None, 0, 0)
    return features


def bytes_spans(raw: bytes, start: int, end: int) -> list[tuple[int, int]]:
    """(start, end) of each value of a BytesList payload."""
    return [span for field, wire, span in _fields(raw, start, end) if field == 1 and wire == _LEN]


def fixed_size_values(raw: bytes, spans: list[tuple[int, int]], size: int) -> np.ndarray | None:
    """The BytesList values at `spans` (from `bytes_spans`) as one read-only uint8 [count, size]
    view into `raw`, or None when they are not all `size` bytes at one stride (the caller then
    reports what it expected)."""
    if not spans or any(b - a != size for a, b in spans):
        return None
    stride = spans[1][0] - spans[0][0] if len(spans) > 1 else size
    if any(spans[k][0] != spans[0][0] + k * stride for k in range(len(spans))):
        return None
    base = np.frombuffer(raw, np.uint8)
    return np.lib.stride_tricks.as_strided(base[spans[0][0]:], shape=(len(spans), size), strides=(stride, 1),
                                           writeable=False)


def float_values(raw: bytes, start: int, end: int) -> np.ndarray:
    """The FloatList values (packed, unpacked or both, in record order) as a float32 array (a copy)."""
    parts = []
    for field, wire, span in _fields(raw, start, end):
        if field == 1 and wire in (_LEN, _FIXED32):
            parts.append(np.frombuffer(raw, "<f4", count=(span[1] - span[0]) // 4, offset=span[0]))
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)
