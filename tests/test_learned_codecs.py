"""The learned feature codecs (issue 29, item 2): the 1x1 channel compressor and the CodeFilling-style
codebook: payload sizes, bit-exact round trips, refused forgeries and tampered weights, the spec
parser, their bench policies and a tiny training run that resumes."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hydra_env.comm.codecs import CODECS, CodecError, codec_from_spec
from hydra_env.comm.learned import (WEIGHTS_DIR, WEIGHTS_MAX_BYTES, Codebook, LearnedCompressor, card_sha256,
                                    load_weights, weights_name, write_weights)
from hydra_env.comm.wire import decode_message, encode_message
from hydra_env.core.detections import Detections

SHAPES = {"pp-d0-s0": (64, 120, 120), "second-d0-s3": (128, 120, 120), "voxelnet-d0-s4": (96, 80, 80)}


def _map(shape: tuple[int, int, int], seed: int = 0) -> torch.Tensor:
    """A non-negative float32 map like a backbone's (ReLU output, a few large values)."""
    rng = np.random.default_rng(seed)
    return torch.from_numpy((np.maximum(rng.normal(0.0, 1.0, shape), 0) * 2).astype(np.float32))


def _tiny_weights(root: Path, kind: str) -> Path:
    """Random valid weights for 64-channel maps under ``root`` (the card's path)."""
    rng = np.random.default_rng(1)
    if kind == "learned":
        shapes = {"encoder.0.weight": (64, 64), "encoder.0.bias": 64, "encoder.2.weight": (16, 64), "encoder.2.bias": 16,
                  "decoder.0.weight": (64, 16), "decoder.0.bias": 64, "decoder.2.weight": (64, 64), "decoder.2.bias": 64}
        tensors = {k: rng.normal(size=v) / 8 for k, v in shapes.items()}
    else:
        tensors = {"codewords": rng.normal(size=(256, 64))}
    fields = {"grid": [120, 120], "training": {"command": "test"}, "reconstruction": {"rel_mse": 0.5}}
    return write_weights(root, kind, "pp-d0-s0", 4 if kind == "learned" else 256, tensors, fields)


@pytest.mark.parametrize("codec, shape, size", [
    (LearnedCompressor(4), (64, 120, 120), 2 * 16 * 120 * 120),  # 460,800: 1/8 of dense float32
    (LearnedCompressor(8), (64, 120, 120), 2 * 8 * 120 * 120),  # 230,400
    (LearnedCompressor(4), (128, 120, 120), 2 * 32 * 120 * 120),
    (LearnedCompressor(8), (96, 80, 80), 2 * 12 * 80 * 80),
    (Codebook(256), (64, 120, 120), 120 * 120),  # 14,400: one u8 index per cell
    (Codebook(256), (96, 80, 80), 80 * 80),
])
def test_payload_sizes_are_hand_computed(codec, shape, size) -> None:  # noqa: ANN001
    assert codec.payload_bytes(shape) == size


@pytest.mark.parametrize("codec", [LearnedCompressor(4), Codebook(256)])
def test_a_map_no_weights_fit_is_refused_naming_its_shape(codec) -> None:  # noqa: ANN001
    with pytest.raises(CodecError, match=r"shape \(32, 10, 10\) \(32 channels\); shipped: pp-d0-s0 \(64"):
        codec.encode(_map((32, 10, 10)))


@pytest.mark.parametrize("model", sorted(SHAPES))
@pytest.mark.parametrize("spec", ["learned@4", "learned@8", "codebook@256"])
def test_shipped_weights_round_trip_bit_for_bit(model: str, spec: str) -> None:
    codec = codec_from_spec(spec)
    x = _map(SHAPES[model], seed=len(spec))
    payload = codec.encode(x)
    decoded, size = codec.roundtrip(x)
    assert size == len(payload) == codec.payload_bytes(SHAPES[model]) == codec.size_of(SHAPES[model])
    assert decoded.dtype == torch.float32 and decoded.shape == x.shape
    assert np.array_equal(codec.decode(payload, SHAPES[model]), decoded.numpy())
    assert (decoded >= 0).all() if spec.startswith("learned") else True


def test_shipped_cards_record_their_training() -> None:
    for path in sorted(WEIGHTS_DIR.glob("*.json")):
        card = json.loads(path.read_text())
        kind, param = card["kind"], card.get("ratio", card.get("codewords"))
        weights = load_weights(kind, card["model"], param)
        assert weights.card["training"]["command"].startswith("hydra-env train-codec")
        assert weights.card["training"]["data_seed"] == 1000 and weights.card["reconstruction"]["split_seed"] == 9000
        assert 0 < weights.card["reconstruction"]["rel_mse"] < 1
        assert path.with_suffix(".safetensors").stat().st_size < 5 * 10**6
    assert len(list(WEIGHTS_DIR.glob("*.json"))) == 9


def test_the_codecs_travel_in_a_message() -> None:
    assert CODECS["learned"] is LearnedCompressor and CODECS["codebook"] is Codebook
    x = _map((64, 120, 120))
    dets = Detections(np.zeros((1, 7)), np.array([0.5]), np.array([0]))
    for codec in (LearnedCompressor(4), LearnedCompressor(8), Codebook(256)):
        data = encode_message(3, 7, np.zeros(3), dets, x, codec)
        assert len(data) == 32 + 24 + 33 + codec.payload_bytes(x.shape)
        assert np.array_equal(decode_message(data, codec).features, codec.roundtrip(x)[0].numpy())
        if codec != LearnedCompressor(8):  # the header's id alone gives the default options (ratio 4), as for sparse
            assert np.array_equal(decode_message(data).features, codec.roundtrip(x)[0].numpy())
    with pytest.raises(CodecError, match="learned@4 payload is 230400 bytes; its shape needs 460800"):
        decode_message(encode_message(3, 7, np.zeros(3), dets, x, LearnedCompressor(8)))


def test_forged_payloads_are_refused() -> None:
    learned, book, shape = LearnedCompressor(4), Codebook(256), (64, 120, 120)
    good = learned.encode(_map(shape))
    with pytest.raises(CodecError, match="payload is 460799 bytes; its shape needs 460800"):
        learned.decode(good[:-1], shape)
    nan = bytearray(good)
    nan[0:2] = np.array([np.nan], dtype="<f2").tobytes()
    with pytest.raises(CodecError, match="NaN or an infinity"):
        learned.decode(bytes(nan), shape)
    with pytest.raises(CodecError, match="payload is 14401 bytes; its shape needs 14400"):
        book.decode(book.encode(_map(shape)) + b"\0", shape)
    with pytest.raises(CodecError, match="feature shape must be three positive ints"):
        book.decode(b"", (64, 0, 120))
    with pytest.raises(CodecError, match="over the bound"):
        learned.decode(b"", (64, 2**14, 2**14))  # refused before anything is allocated
    bad = _map(shape).clone()
    bad[0, 0, 0] = float("inf")
    for codec in (learned, book):
        with pytest.raises(CodecError, match="NaN or an infinity"):
            codec.roundtrip(bad)
    with pytest.raises(CodecError, match="over float16's 65504"):
        learned.encode(_map(shape) * 1e6)


def test_custom_weights_load_and_differ_from_the_shipped(tmp_path: Path) -> None:
    _tiny_weights(tmp_path, "learned")
    _tiny_weights(tmp_path, "codebook")
    x = _map((64, 120, 120))
    for ours, shipped in ((LearnedCompressor(4, str(tmp_path)), LearnedCompressor(4)),
                          (Codebook(256, str(tmp_path)), Codebook(256))):
        assert ours != shipped and hash(ours) != hash(shipped)  # distinct keys of the env's message cache
        assert np.array_equal(ours.decode(ours.encode(x), x.shape), ours.roundtrip(x)[0].numpy())
        assert not np.array_equal(ours.roundtrip(x)[0].numpy(), shipped.roundtrip(x)[0].numpy())


def _copy(kind: str, tmp_path: Path) -> tuple[Path, Path]:
    """The shipped 64-channel weights of ``kind`` copied into ``tmp_path``: (card, weights)."""
    name = weights_name(kind, "pp-d0-s0", 4 if kind == "learned" else 256)
    for ext in (".json", ".safetensors"):
        shutil.copy(WEIGHTS_DIR / f"{name}{ext}", tmp_path / f"{name}{ext}")
    return tmp_path / f"{name}.json", tmp_path / f"{name}.safetensors"


def _codec(kind: str, root: Path) -> LearnedCompressor | Codebook:
    return LearnedCompressor(4, str(root)) if kind == "learned" else Codebook(256, str(root))


@pytest.mark.parametrize("kind", ["learned", "codebook"])
def test_tampered_weights_and_cards_are_refused(kind: str, tmp_path: Path) -> None:
    x = _map((64, 120, 120))
    cases = {}
    for case in ("edit", "resign", "weights", "key", "missing", "fifo", "huge"):
        root = tmp_path / case
        root.mkdir()
        card_path, weights_path = _copy(kind, root)
        card = json.loads(card_path.read_text())
        if case == "edit":  # a figure changed, the digest not
            card["reconstruction"]["rel_mse"] = 0.001
        elif case == "resign":  # re-signed with another channel count: the card's own checks
            card["channels"] = 32
            card["sha256"] = card_sha256(card)
        elif case == "key":
            card["signed_by"] = "me"
            card["sha256"] = card_sha256(card)
        elif case == "weights":
            blob = bytearray(weights_path.read_bytes())
            blob[-1] ^= 1
            weights_path.write_bytes(bytes(blob))
        elif case == "missing":
            weights_path.unlink()
        elif case == "fifo":
            weights_path.unlink()
            os.mkfifo(weights_path)
        elif case == "huge":
            with weights_path.open("r+b") as f:
                f.truncate(WEIGHTS_MAX_BYTES + 1)
        card_path.write_text(json.dumps(card))
        with pytest.raises(CodecError) as err:
            _codec(kind, root).roundtrip(x)
        cases[case] = str(err.value)
    assert "sha256 does not match its contents" in cases["edit"]
    assert "expected finite float32 (32, 32)" in cases["resign"] or "expected finite float32 (256, 32)" in cases["resign"]
    assert "sha256 does not match its card's weights_sha256" in cases["weights"]
    assert "keys" in cases["key"] and "signed_by" in cases["key"]
    assert "not found" in cases["missing"] and "train-codec" in cases["missing"]
    assert "FIFO" in cases["fifo"]
    assert "over the 5 MiB" in cases["huge"]


def test_the_spec_parser() -> None:
    assert codec_from_spec("learned") == LearnedCompressor(4) == codec_from_spec("learned@4")
    assert codec_from_spec("learned@8") == LearnedCompressor(8)
    assert codec_from_spec("codebook") == Codebook(256) == codec_from_spec("codebook@256")
    assert codec_from_spec("sparse@0.1").threshold == 0.1 and codec_from_spec("fp16").name == "fp16"  # unchanged
    for bad, message in (("learned@3", "ratio must be one of"), ("codebook@16", "codewords must be one of"),
                         ("learned@", "ratio must be a positive integer"), ("learned@4.0", "positive integer"),
                         ("codebook@x", "positive integer"), ("learned@04", "positive integer"),
                         ("fp16@2", "is not one of"), ("dense", "is not one of"), ("codebook@-1", "positive integer")):
        with pytest.raises(ValueError, match=message):
            codec_from_spec(bad)


def test_the_bench_policies_find_their_route() -> None:
    from hydra_env.bench.policy_strings import POLICIES
    from policies.learned_codecs import CodeFilling, LearnedCodec

    assert POLICIES["codefilling"][0] == "policies.learned_codecs:CodeFilling"
    env = SimpleNamespace(config=SimpleNamespace(feature_codecs=("fp16", "codebook", "learned@8")))
    policy = CodeFilling()
    policy.reset(env)
    assert policy.act({"ego": None, "cav_000": None}, {})["cav_000"] == 4
    LearnedCodec(8).reset(env)
    with pytest.raises(ValueError, match=r"LearnedCodec needs a 'learned@4' route .*\['fp16', 'codebook', 'learned@8'\]"):
        LearnedCodec(4).reset(env)
    with pytest.raises(RuntimeError, match="before reset"):
        CodeFilling().act({}, {})


@pytest.mark.parametrize("kind", ["learned", "codebook"])
def test_a_tiny_training_resumes_from_its_checkpoint(kind: str, tmp_path: Path) -> None:
    from hydra_env.training import train_codec as tc

    def cfg(out: Path, **kw: object) -> tc.CodecTrainConfig:
        return tc.CodecTrainConfig(kind=kind, steps=30, iterations=4, batch_cells=256, checkpoint_every=1000,
                                   log_every=5, out_dir=str(out), **kw)

    rng = np.random.default_rng(0)
    cells = {split: (np.maximum(rng.normal(size=(n, 64)), 0).astype(np.float32), rng.random(n).astype(np.float32))
             for split, n in (("train", 3000), ("val", 500))}
    for out in (tmp_path / "straight", tmp_path / "resumed"):  # cached cells: no dataset to encode
        out.mkdir()
        for split, (v, c) in cells.items():
            np.savez(tc._cells_path(cfg(out), split), vectors=v, confidence=c)
    straight = tc.train_codec(cfg(tmp_path / "straight"), progress=False)
    assert tc.train_codec(cfg(tmp_path / "resumed", max_minutes=0.0), progress=False) is None  # stopped after one step
    resumed = tc.train_codec(cfg(tmp_path / "resumed"), progress=False)
    assert straight is not None and resumed is not None
    a = (straight.parent / straight.name.replace(".json", ".safetensors")).read_bytes()
    b = (resumed.parent / resumed.name.replace(".json", ".safetensors")).read_bytes()
    assert a == b  # the resumed run ends where the straight one does, bit for bit
    card = json.loads(resumed.read_text())
    assert card["training"]["command"].startswith(f"hydra-env train-codec --kind {kind} --model pp-d0-s0")
    assert 0 < card["reconstruction"]["rel_mse"] < 1.5
    codec = _codec(kind, resumed.parent)
    x = _map((64, 120, 120))
    assert np.array_equal(codec.decode(codec.encode(x), x.shape), codec.roundtrip(x)[0].numpy())


def test_the_env_routes_through_them_sized_as_encoded() -> None:
    from hydra_env.comm.link import LinkConfig
    from hydra_env.comm.wire import box_message_bytes
    from hydra_env.config import make_config
    from hydra_env.env.parallel_env import HydraParallelEnv
    from hydra_env.env.types import EGO, Route

    env = HydraParallelEnv(make_config("latent", episode_length=1, feature_codecs=("learned@8", "codebook"),
                                       link=LinkConfig()))
    env.reset(seed=0)
    frame = env._frame()
    for spec, payload in (("learned@8", 2 * 8 * 120 * 120), ("codebook", 120 * 120)):
        n_boxes = len(env._message("cav_000", frame).detections)
        assert env._message_bytes("cav_000", frame, Route.INTERMEDIATE, codec_from_spec(spec)) == \
            box_message_bytes(n_boxes) + payload
    actions = {a: np.array([0, 0]) if a == EGO else (3 if a == "cav_000" else 4) for a in env.agents}
    others = [a for a in env.agents if a not in (EGO, "cav_000")]
    infos = env.step(actions)[4]
    assert infos[EGO]["codecs"] == {"cav_000": "learned@8", **{a: "codebook" for a in others}}
    n_boxes = len(env._message("cav_001", frame).detections)
    assert infos["cav_001"]["comm"]["bytes"] == box_message_bytes(n_boxes) + 120 * 120
