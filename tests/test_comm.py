"""The wire format and the feature codecs (issue 29, items 1 and 2): sizes against hand-computed
values, encode / decode round trips bit for bit, error bounds of the lossy codecs, and payloads from
outside refused with one clear line."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_env.comm import (BOX_ROW_BYTES, HEADER_BYTES, POSE_BYTES, Dense, Float16, Int8, MessageKind, Sparse,
                            box_message_bytes, decode_message, encode_message, make_codec, message_bytes)
from hydra_env.comm.codecs import MAX_FEATURE_ELEMENTS, CodecError
from hydra_env.core.detections import Detections

EGO_GRID = (64, 120, 120)  # pp-d0-s0's map


def _detections(k: int, seed: int = 0) -> Detections:
    rng = np.random.default_rng(seed)
    return Detections(rng.normal(size=(k, 7)) * 10, rng.uniform(size=k), rng.integers(0, 3, size=k))


def _map(shape: tuple[int, int, int], seed: int = 0) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).gamma(1.0, 1.0, size=shape).astype(np.float32))


# -- sizes, by hand ----------------------------------------------------------------------------
def test_fixed_parts_have_their_documented_sizes() -> None:
    assert (HEADER_BYTES, POSE_BYTES, BOX_ROW_BYTES) == (32, 24, 33)  # 4+1+1+1+1+4*4+2*4; 3*8; 7*4+4+1


def test_dense_payload_of_the_ego_grid_is_3686400_bytes() -> None:
    assert Dense().payload_bytes(EGO_GRID) == 64 * 120 * 120 * 4 == 3_686_400


def test_payload_sizes_of_every_codec_by_hand() -> None:
    assert Float16().payload_bytes(EGO_GRID) == 1_843_200
    assert Int8().payload_bytes(EGO_GRID) == 8 * 64 + 921_600 == 922_112
    # 14400 cells: a bitmask is 1800 bytes, a u16 list 2 per kept cell, so 900 cells or more take the mask
    assert Sparse().payload_bytes(EGO_GRID, kept=100) == 5 + 200 + 100 * 64 * 4 == 25_805
    assert Sparse().payload_bytes(EGO_GRID, kept=900) == 5 + 1800 + 900 * 256
    assert Sparse(values="float16").payload_bytes(EGO_GRID, kept=0) == 5
    assert Sparse().payload_bytes((2, 300, 300), kept=10) == 5 + 40 + 10 * 2 * 4  # 90000 cells: u32 indices


def test_message_sizes_by_hand() -> None:
    assert box_message_bytes(0) == 56
    assert box_message_bytes(20) == 32 + 24 + 20 * 33 == 716
    assert message_bytes(20, Dense(), EGO_GRID) == 716 + 3_686_400
    assert message_bytes(3, Sparse(), EGO_GRID, kept=10) == 32 + 24 + 99 + 5 + 20 + 2560


@pytest.mark.parametrize("codec", [Dense(), Float16(), Int8(), Sparse(0.5), Sparse(0.2, "float16")], ids=repr)
def test_encoded_lengths_equal_the_computed_sizes(codec) -> None:
    shape = (8, 20, 30)
    features = _map(shape)
    confidence = np.random.default_rng(1).uniform(size=shape[1:])
    data = encode_message(7, 12, np.array([1.5, -2.0, 0.3]), _detections(5), features, codec, confidence)
    kept = int((confidence > codec.threshold).sum()) if isinstance(codec, Sparse) else None
    assert len(data) == message_bytes(5, codec, shape, kept)
    assert codec.roundtrip(features, confidence)[1] == codec.payload_bytes(shape, kept)
    assert codec.size_of(shape, confidence) == len(codec.encode(features, confidence))  # priced, never encoded


# -- round trips --------------------------------------------------------------------------------
@pytest.mark.parametrize("codec", [Dense(), Float16(), Int8(), Sparse(0.5), Sparse(0.2, "float16")], ids=repr)
def test_roundtrip_is_decode_of_encode_bit_for_bit(codec) -> None:
    features = _map((8, 20, 30), seed=3)
    confidence = np.random.default_rng(4).uniform(size=(20, 30))
    decoded = codec.decode(codec.encode(features, confidence), (8, 20, 30))
    assert np.array_equal(codec.roundtrip(features, confidence)[0].numpy(), decoded)


def test_dense_roundtrip_is_the_map_itself() -> None:
    features = _map((4, 5, 6))
    out, size = Dense().roundtrip(features)
    assert out is features and size == 480


def test_message_roundtrip_keeps_pose_boxes_and_features() -> None:
    det = _detections(4)
    features = _map((3, 4, 5))
    msg = decode_message(encode_message(3, 41, np.array([10.0, -5.0, 0.25]), det, features, Dense()))
    assert (msg.kind, msg.sender, msg.frame, msg.codec) == (MessageKind.FEATURES, 3, 41, "dense")
    assert np.array_equal(msg.pose, [10.0, -5.0, 0.25])
    assert np.array_equal(msg.detections.boxes, det.boxes.astype(np.float32).astype(np.float64))
    assert np.array_equal(msg.detections.labels, det.labels) and np.array_equal(msg.features, features.numpy())
    late = decode_message(encode_message(3, 41, np.zeros(3), det))
    assert late.kind == MessageKind.BOXES and late.features is None and len(late.detections) == 4


def test_int8_error_is_at_most_half_a_step_per_channel() -> None:
    features = _map((6, 16, 16), seed=5)
    out, _ = Int8().roundtrip(features)
    x = features.numpy()
    half_step = (x.max(axis=(1, 2)) - x.min(axis=(1, 2))) / 255 / 2
    err = np.abs(out.numpy() - x).max(axis=(1, 2))
    assert np.all(err <= half_step * (1 + 1e-5) + 1e-6)


def test_int8_of_a_constant_channel_is_exact() -> None:
    features = torch.full((2, 3, 3), 0.7)
    assert np.array_equal(Int8().roundtrip(features)[0].numpy(), features.numpy())


def test_sparse_sends_only_the_confident_cells_and_zeros_the_rest() -> None:
    features = _map((2, 2, 3))
    confidence = np.array([[0.0, 0.02, 0.5], [0.01, 0.9, 0.001]])
    out, size = Sparse().roundtrip(features, confidence)  # thre 0.01: > 0.01 keeps 3 cells
    keep = confidence > 0.01
    assert np.array_equal(out.numpy()[:, keep], features.numpy()[:, keep]) and not out.numpy()[:, ~keep].any()
    assert size == 5 + 1 + 3 * 2 * 4  # 6 cells: a 1-byte mask beats 3 u16 indices (6 bytes)
    assert Sparse.index_bytes(6, 3) == (0, 1)


def test_sparse_needs_a_matching_confidence() -> None:
    with pytest.raises(CodecError, match="confidence map"):
        Sparse().roundtrip(_map((2, 3, 3)))
    with pytest.raises(CodecError, match=r"does not match the map's grid \(3, 3\)"):
        Sparse().roundtrip(_map((2, 3, 3)), np.zeros((3, 4)))


@settings(max_examples=40, deadline=None)
@given(c=st.integers(1, 4), h=st.integers(1, 12), w=st.integers(1, 12), seed=st.integers(0, 2**16),
       threshold=st.floats(-0.1, 1.1), half=st.booleans())
def test_sparse_roundtrip_property(c: int, h: int, w: int, seed: int, threshold: float, half: bool) -> None:
    codec = Sparse(threshold, "float16" if half else "float32")
    features = _map((c, h, w), seed)
    confidence = np.random.default_rng(seed + 1).uniform(size=(h, w))
    payload = codec.encode(features, confidence)
    assert len(payload) == codec.payload_bytes((c, h, w), int((confidence > threshold).sum()))
    assert np.array_equal(codec.decode(payload, (c, h, w)), codec.roundtrip(features, confidence)[0].numpy())


# -- what the codecs refuse ----------------------------------------------------------------------
def test_codecs_refuse_non_finite_maps_and_float16_overflow() -> None:
    bad = _map((2, 2, 2)).clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(CodecError, match="NaN or an infinity"):
        Int8().encode(bad)
    with pytest.raises(CodecError, match="over float16's 65504"):
        Float16().encode(torch.full((1, 2, 2), 1e5))


@pytest.mark.parametrize("codec,payload,match", [
    (Dense(), b"\0" * 7, "payload is 7 bytes; its shape needs 32"),
    (Float16(), b"\0" * 15, "payload is 15 bytes; its shape needs 16"),
    (Int8(), b"\0" * (16 + 8), "offset or step is not finite, or a step is not > 0"),
    (Sparse(), b"\x00\xff\xff\xff\xff", "do not fit a 2 x 2 grid"),
    (Sparse(), b"\x00\x01\x00\x00\x00", "payload is 5 bytes; its shape needs 14"),
    (Dense(), np.full(8, np.nan, "<f4").tobytes(), "NaN or an infinity"),
])
def test_decode_refuses_payloads_that_do_not_fit(codec, payload: bytes, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        codec.decode(payload, (2, 2, 2))


def test_sparse_decode_refuses_a_repeated_or_wrong_kind_index() -> None:
    values = b"\0" * 2 * 4  # two cells of one channel, float32
    repeated = b"\x01\x02\x00\x00\x00" + b"\x01\x00\x01\x00" + values  # a list naming cell 1 twice (8 x 8 grid)
    with pytest.raises(CodecError, match="does not name 2 distinct cells in order"):
        Sparse().decode(repeated, (1, 8, 8))
    as_mask = b"\x00\x02\x00\x00\x00" + b"\x03" + b"\0" * 7 + values  # two cells: the list is smaller
    with pytest.raises(CodecError, match=r"index kind 0 is not the smaller one \(1\)"):
        Sparse().decode(as_mask, (1, 8, 8))


def test_decode_bounds_the_declared_shape_before_allocating() -> None:
    with pytest.raises(CodecError, match=f"over the bound of {MAX_FEATURE_ELEMENTS}"):
        Dense().decode(b"", (65535, 65535, 65535))


def test_decode_message_refuses_forged_headers() -> None:
    good = encode_message(1, 2, np.zeros(3), _detections(2), _map((2, 3, 3)), Dense())
    with pytest.raises(CodecError, match="shorter than its header"):
        decode_message(good[:40])
    with pytest.raises(CodecError, match="magic b'XXXX'"):
        decode_message(b"XXXX" + good[4:])
    with pytest.raises(CodecError, match="its header declares"):
        decode_message(good + b"\0")
    with pytest.raises(CodecError, match="codec id 1, but decoding with 'int8'"):
        decode_message(good, Int8())
    flipped = bytearray(good)
    flipped[6] = 9  # codec id
    with pytest.raises(CodecError, match="unknown codec id 9"):
        decode_message(bytes(flipped))


def test_make_codec_names_bad_names_and_options() -> None:
    assert make_codec("sparse", threshold=0.2) == Sparse(0.2)
    with pytest.raises(ValueError, match="unknown feature codec 'zip'"):
        make_codec("zip")
    with pytest.raises(ValueError, match="feature codec 'int8': bad options"):
        make_codec("int8", bits=4)
    with pytest.raises(ValueError, match="Sparse.threshold must be a finite number; got True"):
        Sparse(True)
