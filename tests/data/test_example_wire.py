"""The tf.Example indexer returns what the protobuf parser does, as views, and rejects damage."""

import numpy as np
import pytest
from tensorflow_datasets.proto import tf_example_pb2

from sarm_jax.data import example_wire


def _example(frames, floats):
    ex = tf_example_pb2.Example()
    ex.features.feature["img"].bytes_list.value.extend(bytes(f) for f in frames)
    ex.features.feature["vals"].float_list.value.extend(floats)
    ex.features.feature["ids"].int64_list.value.extend([3, 1 << 40])
    return ex.SerializeToString()


def test_index_matches_the_protobuf_parser_and_frames_are_views():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (7, 4, 5, 3), dtype=np.uint8)
    floats = rng.normal(size=13).astype(np.float32)
    raw = _example(frames, floats)
    feats = example_wire.index_features(raw)
    assert set(feats) == {"img", "vals", "ids"}
    assert feats["img"][0] == example_wire.BYTES_LIST and feats["vals"][0] == example_wire.FLOAT_LIST
    assert feats["ids"][0] == example_wire.INT64_LIST
    view = example_wire.fixed_size_values(raw, example_wire.bytes_spans(raw, *feats["img"][1:]), 4 * 5 * 3)
    np.testing.assert_array_equal(view.reshape(frames.shape), frames)
    assert not view.flags.writeable and not view.flags.owndata  # a view into the record, no copy
    np.testing.assert_array_equal(example_wire.float_values(raw, *feats["vals"][1:]), floats)
    spans = example_wire.bytes_spans(raw, *feats["img"][1:])
    assert [raw[a:b] for a, b in spans] == [bytes(f) for f in frames]


def test_unpacked_floats_and_frames_of_unequal_size():
    floats = np.arange(5, dtype=np.float32) / 3
    raw = _example([], floats)
    # Hand-write the unpacked form: entry{key, Feature{FloatList{fixed32 x5}}}.
    body = b"".join(b"\x0d" + v.tobytes() for v in floats)
    flist = b"\x12" + bytes([len(body)]) + body
    entry = b"\x0a\x04vals" + b"\x12" + bytes([len(flist)]) + flist
    features = b"\x0a" + bytes([len(entry)]) + entry
    unpacked = b"\x0a" + bytes([len(features)]) + features
    assert (tf_example_pb2.Example.FromString(unpacked).features.feature["vals"]
            == tf_example_pb2.Example.FromString(raw).features.feature["vals"])
    feats = example_wire.index_features(unpacked)
    np.testing.assert_array_equal(example_wire.float_values(unpacked, *feats["vals"][1:]), floats)
    ragged = _example([np.zeros(6, np.uint8), np.zeros(5, np.uint8)], [])
    f = example_wire.index_features(ragged)["img"]
    assert example_wire.fixed_size_values(ragged, example_wire.bytes_spans(ragged, *f[1:]), 6) is None
    assert [b - a for a, b in example_wire.bytes_spans(ragged, *f[1:])] == [6, 5]


def test_damaged_records_raise_wire_errors():
    raw = _example(np.zeros((3, 10), np.uint8), [1.0, 2.0])
    with pytest.raises(example_wire.WireError, match="runs past its message's end|truncated"):
        example_wire.index_features(raw[:-7])
    with pytest.raises(example_wire.WireError, match="unsupported wire type 7"):
        example_wire.index_features(b"\x0f\x00")
    with pytest.raises(example_wire.WireError, match="truncated varint"):
        example_wire.index_features(b"\x0a\xff")
