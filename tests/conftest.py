"""Shared test helpers."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread() -> Any:
    """The whole run in one torch thread (as test_fusion.py's module and everything after
    test_sb3_vector.py already ran): the test worlds' maps are small, so a second intra-op thread
    gains little, while on a shared 2-core machine with a busy neighbour it makes every conv spin
    and wait (the 120-step churn stress: 23 s with one thread, 221 s with two, one core busy
    elsewhere). The count is restored after the run."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def run_in_fresh_process(code: str, hash_seed: str) -> str:
    """stdout of ``code`` run by a new interpreter (other hash salt) with the repo on ``sys.path``."""
    return run_in_fresh_processes([(code, hash_seed)])[0]


def run_in_fresh_processes(runs: list[tuple[str, str]]) -> list[str]:
    """:func:`run_in_fresh_process` of each ``(code, hash_seed)``, the interpreters started together (a
    test that compares fresh processes waits for the slowest, not for their sum); stdouts in order."""
    prelude = f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}];"
    procs = [subprocess.Popen([sys.executable, "-c", prelude + code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env={"PYTHONHASHSEED": hash_seed, "PATH": ""}) for code, hash_seed in runs]
    outs = [p.communicate() for p in procs]
    for p, (stdout, stderr) in zip(procs, outs):
        if p.returncode:
            raise subprocess.CalledProcessError(p.returncode, p.args, stdout, stderr)
    return [stdout.strip() for stdout, _ in outs]


def digest(*items: Any) -> str:
    """sha256 of nested mappings / lists / arrays / scalars (keys sorted): equal digests mean equal
    env outputs, byte for byte (every key counts: the env's infos hold no wall-clock timings)."""
    h = hashlib.sha256()

    def feed(x: Any) -> None:
        if isinstance(x, Mapping):
            for k in sorted(x, key=str):
                h.update(str(k).encode())
                feed(x[k])
        elif isinstance(x, (tuple, list)):
            for v in x:
                feed(v)
        elif isinstance(x, np.ndarray):
            h.update(str(x.dtype).encode() + x.tobytes())
        else:
            h.update(repr(x).encode())

    for item in items:
        feed(item)
    return h.hexdigest()


def tree_paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value in a parsed JSON / YAML tree (mappings and lists, their items too): what
    the fuzz suites pick a field to corrupt from."""
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += tree_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += tree_paths(v, (*prefix, i))
    return out


def set_path(obj: Any, path: tuple, value: Any) -> None:
    """Set the value at ``path`` (of :func:`tree_paths`) in ``obj``."""
    for key in path[:-1]:
        obj = obj[key]
    obj[path[-1]] = value


def copy_zoo(out: Path, models: tuple[str, ...], aligners: tuple[str, ...] = ()) -> Path:
    """A private zoo at ``out`` holding copies of the shipped ``models`` and ``aligners`` (card and weights)."""
    import shutil

    from hydra_env.perception import zoo

    (out / "aligners").mkdir(parents=True, exist_ok=True)
    for name in models:
        for ext in ("json", "safetensors"):
            shutil.copy(zoo.ZOO_DIR / f"{name}.{ext}", out / f"{name}.{ext}")
    for name in aligners:
        for ext in ("json", "safetensors"):
            shutil.copy(zoo.ZOO_DIR / "aligners" / f"{name}.{ext}", out / "aligners" / f"{name}.{ext}")
    return out


# -- a process-wide memo of zoo models' perception, for the env test modules ------------------------
PERCEPTION_MEMO_MODULES = frozenset({
    "test_env", "test_pettingzoo", "test_no_aliasing", "test_links", "test_router_env", "test_oracle",
    "test_vector_env", "test_codec_routes", "test_parallel_vector", "test_sb3_vector",
    "test_defenses", "test_attacks", "test_router_guard", "test_router_relative",
})
"""Test modules whose envs share :class:`_PerceptionMemo` (their claims are about the env's API, seeding,
copies, churn and batching, or about what defenses and routers decide from the maps, not about how a
map is computed): they play the same small worlds with the same shipped models, and each fresh env
recomputed every map. An attacked map is never a hit of its honest one (the key digests the input). Modules that patch a model's code paths,
train, or compare a store or a device against a fresh computation are not in it.
(test_validation_fuzz and the churn stress play worlds of their own: the memo's hashing only cost them.)"""

PERCEPTION_MEMO_SKIP = frozenset({"test_churn_stress_every_id_once_per_episode"})

PERCEPTION_MEMO_BYTES = 1536 * 2**20


class _PerceptionMemo:
    """``Detector.encode`` / ``Detector.decode`` / ``CollaborativeModel.decode_alone`` of models loaded
    from a zoo card, memoized by (card digest, call, digest of the input array, thread count): only
    while the model's parameters and buffers are the ones loaded (same tensors, no in-place change).
    Hits return copies; the oldest entries go beyond ``PERCEPTION_MEMO_BYTES``."""

    def __init__(self, max_bytes: int) -> None:
        import weakref
        from collections import OrderedDict

        self.max_bytes = max_bytes
        self.entries: OrderedDict[tuple, tuple[Any, int]] = OrderedDict()
        self.nbytes = 0
        self.enabled = False
        self.hits = self.misses = 0
        self.tags: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

    @staticmethod
    def snapshot(module: Any) -> tuple:
        import itertools

        return tuple((id(t), t._version) for t in itertools.chain(module.parameters(), module.buffers()))

    def tag(self, module: Any, tag: tuple) -> None:
        self.tags[module] = (tag, self.snapshot(module))

    def key(self, module: Any, call: str, array: Any, *rest: Any) -> tuple | None:
        import torch

        if not self.enabled:
            return None
        entry = self.tags.get(module)
        if entry is None or entry[1] != self.snapshot(module):
            return None
        if isinstance(array, torch.Tensor):
            if array.device.type != "cpu" or array.requires_grad:
                return None
            array = array.detach().contiguous().numpy()
        array = np.ascontiguousarray(array)
        h = hashlib.blake2b(f"{array.dtype}{array.shape}".encode(), digest_size=20)
        h.update(memoryview(array).cast("B"))
        return (entry[0], call, h.hexdigest(), torch.get_num_threads(), *rest)

    def get(self, key: tuple) -> Any:
        found = self.entries.get(key)
        if found is None:
            self.misses += 1
            return None
        self.hits += 1
        self.entries.move_to_end(key)
        return found[0]

    def put(self, key: tuple, value: Any, nbytes: int) -> None:
        self.entries[key] = (value, nbytes)
        self.nbytes += nbytes
        while self.nbytes > self.max_bytes and self.entries:
            _, (_, n) = self.entries.popitem(last=False)
            self.nbytes -= n


_MEMO = _PerceptionMemo(PERCEPTION_MEMO_BYTES)


def _copy_detections(d: Any) -> Any:
    return type(d)(d.boxes.copy(), d.scores.copy(), d.labels.copy())


def _detections_bytes(d: Any) -> int:
    return d.boxes.nbytes + d.scores.nbytes + d.labels.nbytes


@pytest.fixture(scope="session")
def _perception_memo_installed() -> Any:
    """Wrap the zoo's loader (to tag what it loads) and the three calls (to look them up) once."""
    import json

    from hydra_env.perception import zoo
    from hydra_env.perception.collaborative import CollaborativeModel
    from hydra_env.perception.detector import Detector

    originals = (zoo._verify, Detector.encode, Detector.decode, CollaborativeModel.decode_alone)
    verify, encode, decode, decode_alone = originals

    def tagged_verify(name: str, raw: dict, card_path: Path, base: Path) -> Any:
        meta, model = verify(name, raw, card_path, base)
        card = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode()).hexdigest()
        if isinstance(model, CollaborativeModel):
            _MEMO.tag(model.detector, ("detector", card))
            _MEMO.tag(model, ("collaborative", card))
        else:
            _MEMO.tag(model, ("detector", card))
        return meta, model

    def memo_encode(self: Any, points: Any) -> Any:
        key = _MEMO.key(self, "encode", points)
        hit = None if key is None else _MEMO.get(key)
        if hit is not None:
            self.eval()
            return hit.clone()
        out = encode(self, points)
        if key is not None:
            _MEMO.put(key, out.clone(), out.nelement() * out.element_size())
        return out

    def memoized_decoder(original: Any, call: str) -> Any:
        def memo_decode(self: Any, features: Any, score_threshold: float = 0.1) -> Any:
            key = _MEMO.key(self, call, features, float(score_threshold))
            hit = None if key is None else _MEMO.get(key)
            if hit is not None:
                self.eval()
                return _copy_detections(hit)
            out = original(self, features, score_threshold)
            if key is not None:
                _MEMO.put(key, _copy_detections(out), _detections_bytes(out))
            return out
        return memo_decode

    zoo._verify = tagged_verify
    Detector.encode = memo_encode
    Detector.decode = memoized_decoder(decode, "decode")
    CollaborativeModel.decode_alone = memoized_decoder(decode_alone, "decode_alone")
    yield _MEMO
    zoo._verify, Detector.encode, Detector.decode, CollaborativeModel.decode_alone = originals


@pytest.fixture(autouse=True)
def _perception_memo(request: pytest.FixtureRequest) -> Any:
    """Look up and fill the memo in the modules of ``PERCEPTION_MEMO_MODULES`` only (and never when
    HYDRA_TEST_NO_MEMO is set: the run without it, for comparison)."""
    import os

    name = request.module.__name__.rpartition(".")[2]
    if (name not in PERCEPTION_MEMO_MODULES or getattr(request.function, "__name__", "") in PERCEPTION_MEMO_SKIP
            or os.environ.get("HYDRA_TEST_NO_MEMO")):
        yield
        return
    memo = request.getfixturevalue("_perception_memo_installed")
    memo.enabled = True
    try:
        yield
    finally:
        memo.enabled = False
