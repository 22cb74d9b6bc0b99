"""The message store: the env's action-independent products of each frame, on disk, read by memory map.

A store is a folder written once (``hydra-env cache build``, :mod:`hydra_env.env.store_build`) and
read by :class:`~hydra_env.env.messages.MessageCache` before it computes anything
(``EnvConfig.message_store``). It holds, for every ``(sequence, frame, agent index)`` it was built
for and every ``(model, domain)`` *group*, exactly what the cache computes: the detector's feature
map and boxes (:class:`~hydra_env.env.types.Message`), the ego's local decoding of that map, the
sender head's confidence (for the sparse codec), and per domain the scan's hit counts. It holds no
scans and nothing action-dependent: stage-1 fusion stays computed (it depends on routes and poses).

**Layout.** ``manifest.json`` (the record: format, :class:`StoreFingerprint`, groups, and every file
with its size, dtype, shape and sha256) and raw little-endian ``.npy`` files::

    frames/keys.npy, frames/digests.npy            (F, 2) int64 and (F, 32) uint8: each frame's truth digest
    hits/<domain>/{keys,offsets,counts}.npy        (K, 3) (sequence, frame, agent), CSR offsets, counts
    groups/<model>@<domain>/keys.npy               (K, 3) int64 rows of the group
    groups/<model>@<domain>/features.npy           (K, C, H, W): mapped, never read whole
    groups/<model>@<domain>/features_rows.npy      (K, 32) uint8: sha256 of each map row
    groups/<model>@<domain>/{boxes,scores,labels,box_offsets}.npy        the sender's own boxes (CSR)
    groups/<model>@<domain>/local_{boxes,scores,labels,offsets}.npy      the ego's local decoding (CSR)
    groups/<model>@<domain>/confidence.npy, confidence_rows.npy          (K, H, W) and its row digests

**Zero copy.** The map files are opened with ``np.load(mmap_mode="c")`` (a private, copy-on-write
mapping: writable, so ``torch.from_numpy`` needs no copy and does not warn; a write would change this
process's pages, never the file). A step's map is a view of the page cache.

**Verified when read** (docs/trust.md: a store is untrusted data). On open: the manifest is a regular
file under :data:`MANIFEST_MAX_BYTES`; every path is one the writer writes and stays inside the folder
(:func:`hydra_env.core.paths.contained`); every file is a regular file of the recorded size (a truncated
file is refused, naming it); the small files are read whole (under :data:`SMALL_FILE_MAX_BYTES`) and
their sha256 checked; the mapped ones have the recorded dtype and shape. Each map row's sha256 is
checked the first time it is read (so opening a 10 GB store costs no 10 GB hash), and the truth of
each frame (objects, agents, poses) is compared with the store's digest the first time the frame is
read, which catches a world generator that changed since the build. ``hydra-env cache verify``
hashes every file whole. The hashes detect corruption, not a forger (docs/trust.md).

**Keyed by everything the products depend on** (:class:`StoreFingerprint`: the frame source's
identity, the ego model and its card digest, ``score_threshold``, the crop grid, the aligners, the
torch version; each group's model card digest). A store whose fingerprint differs from the env's is
refused at construction with one line naming the field (:class:`MessageStoreMismatch`).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import stat
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hydra_env.core.detections import Detections
from hydra_env.core.files import UnsafeFileError, read_regular_file
from hydra_env.core.manifest import NotOursError, OwnFiles, own_files, read_record
from hydra_env.core.paths import PathEscapeError, contained
from hydra_env.data.frame import Frame, FrameSource

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "MANIFEST", "MANIFEST_MAX_BYTES", "SMALL_FILE_MAX_BYTES",
           "MessageStore", "MessageStoreError", "MessageStoreMismatch", "StoreFingerprint", "StoreStats",
           "frame_digest", "group_dir", "source_fingerprint", "store_own_files"]

FORMAT_NAME = "hydra-env message store"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MANIFEST_MAX_BYTES = 64 * 2**20
"""Largest ``manifest.json`` read (a store of 10^5 rows lists a few hundred files: well under 1 MiB)."""
SMALL_FILE_MAX_BYTES = 2 * 2**30
"""Largest file read whole and hashed when a store is opened (keys, boxes, hit counts, row digests)."""
MAPPED_FILE_MAX_BYTES = 2**40
"""Largest mapped file (a map file is never read whole: the bound only keeps sizes sane)."""
MAX_ROWS = 10**7
"""Most rows of one group or hit table (10^4 frames x 1024 agents)."""

MAPPED = ("features", "confidence")
"""The files opened by memory map (the rest are read whole)."""
_NAME = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}"
_FILES = re.compile(rf"(frames|hits/{_NAME}|groups/{_NAME}@{_NAME})/[a-z_]+\.npy")
"""Every path the writer writes (relative to the store)."""


class MessageStoreError(ValueError):
    """A store folder that cannot be used: missing, not a store, a file corrupt, truncated or not a
    regular file. One line naming the file (or manifest field) and the problem."""


class MessageStoreMismatch(MessageStoreError):
    """A store built for other settings than the env's (one line naming the first field that differs)."""


def group_dir(model: str, domain: str) -> str:
    """The folder of the ``(model, domain)`` group inside a store."""
    return f"groups/{model}@{domain}"


# -- fingerprints -----------------------------------------------------------------------------------
def _canonical(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def source_fingerprint(source: FrameSource) -> dict[str, Any]:
    """What identifies the frames of ``source``: for the generated world the whole ``DatasetConfig``
    (seed, sizes, domains and every scenario option; two configs that differ anywhere give other
    frames) and its digest. Any other source is refused (:class:`MessageStoreError`): a recorded
    dataset's frames are whatever its files hold, and nothing here binds a store to those files."""
    from hydra_env.data.synthetic import SyntheticDataset

    if type(source) is not SyntheticDataset:
        raise MessageStoreError(f"a message store can be used only with the generated world (SyntheticDataset); "
                                f"this env's frame source is a {type(source).__name__}, which the store has no "
                                "fingerprint of (EnvConfig.message_store must be None for it)")
    dataset = json.loads(json.dumps(source.config.to_json()))  # JSON-normal: what the manifest reads back
    return {"kind": "synthetic", "dataset": dataset, "sha256": hashlib.sha256(_canonical(dataset).encode()).hexdigest()}


@dataclass(frozen=True)
class StoreFingerprint:
    """Everything a store's products depend on beyond the (sequence, frame, agent, model, domain) of
    each row (each group also records its model's card digest)."""

    source: dict[str, Any]  # source_fingerprint(): kind, the DatasetConfig, its sha256
    ego_model: str  # local decodings are the ego's collaborative path
    ego_sha256: str  # the ego's zoo card digest (covers its weights, fusion net included)
    score_threshold: float
    crop_grid: dict[str, Any]  # the ego's feature grid: scans are cropped to it
    aligners: tuple[tuple[str, str], ...] = ()  # (aligner, card sha256): they change local decodings
    torch: str = str(torch.__version__)  # maps are bit-exact only within one torch build
    device: str = "cpu"  # the device type the products were computed on: a GPU's last bits are not the CPU's

    def to_json(self) -> dict[str, Any]:
        out = {"source": self.source, "ego_model": self.ego_model, "ego_sha256": self.ego_sha256,
               "score_threshold": self.score_threshold, "crop_grid": self.crop_grid,
               "aligners": [list(a) for a in self.aligners], "torch": self.torch}
        return out if self.device == "cpu" else {**out, "device": self.device}  # CPU stores: as before

    @classmethod
    def from_json(cls, data: Any) -> StoreFingerprint:
        keys = ("source", "ego_model", "ego_sha256", "score_threshold", "crop_grid", "aligners", "torch")
        if not isinstance(data, dict) or set(data) - {"device"} != set(keys):
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise MessageStoreError(f"manifest field fingerprint must hold exactly {list(keys)} (and 'device' for a "
                                    f"store built off the CPU); got {got}")
        types = {"source": dict, "ego_model": str, "ego_sha256": str, "score_threshold": (int, float), "crop_grid": dict,
                 "aligners": list, "torch": str, "device": str}
        for k, t in types.items():
            if k in data and (not isinstance(data[k], t) or isinstance(data[k], bool)):
                raise MessageStoreError(f"manifest field fingerprint.{k} has the wrong type: {data[k]!r:.200}")
        try:
            aligners = tuple((str(a), str(b)) for a, b in data["aligners"])
        except (TypeError, ValueError):
            raise MessageStoreError(f"manifest field fingerprint.aligners is not a list of [name, sha256] pairs: "
                                    f"{data['aligners']!r:.200}") from None
        return cls(data["source"], data["ego_model"], data["ego_sha256"], data["score_threshold"], data["crop_grid"],
                   aligners, data["torch"], data.get("device", "cpu"))

    def mismatch(self, env: StoreFingerprint) -> str | None:
        """``"<field> is <store's> in the store, <env's> in this env"`` for the first field (dotted, in
        sorted order) where the store (``self``) and ``env`` differ; None where they agree."""
        mine, theirs = _flat(self.to_json()), _flat(json.loads(json.dumps(env.to_json())))  # both JSON-normal
        for key in sorted(set(mine) | set(theirs)):
            a, b = mine.get(key, "<absent>"), theirs.get(key, "<absent>")
            if a != b or type(a) is not type(b):
                return f"{key} is {_short(a)} in the store, {_short(b)} in this env"
        return None


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    """``data`` as ``dotted.key -> leaf`` (lists by index), for naming the field that differs."""
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for k, v in data.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(data, list):
        out = {}
        for i, v in enumerate(data):
            out.update(_flat(v, f"{prefix}[{i}]"))
        return out if data else {prefix: []}
    return {prefix: data}


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def frame_digest(frame: Frame) -> bytes:
    """sha256 of a frame's truth (objects, agents, poses, sensor heights): what ties a store's rows to
    the frames the env plays (a changed world generator gives other truth)."""
    h = hashlib.sha256()
    for a in (frame.object_ids, frame.object_labels, frame.object_boxes, frame.agent_ids, frame.agent_poses,
              frame.agent_sensor_heights):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.digest()


# -- the record ------------------------------------------------------------------------------------
def store_own_files(root: Path) -> OwnFiles:
    """The files of the store ``root`` its manifest lists (the rule by which a rebuild replaces it:
    :mod:`hydra_env.core.manifest`); :class:`NotOursError` if the manifest is missing or bad."""
    manifest = read_record(root, MANIFEST, MANIFEST_MAX_BYTES, "a message store manifest (MANIFEST_MAX_BYTES)")
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, list) or not all(isinstance(f, dict) for f in files):
        raise NotOursError(root, MANIFEST, "is not a message store manifest (no files list)")
    return own_files(root, MANIFEST, [(f.get("path"), f.get("sha256")) for f in files], _FILES, "a message store")


@dataclass(frozen=True)
class FileEntry:
    """One file of the manifest."""

    path: str
    bytes: int
    sha256: str
    dtype: str
    shape: tuple[int, ...]

    @classmethod
    def from_json(cls, data: Any, k: int) -> FileEntry:
        ok = (isinstance(data, dict) and set(data) == {"path", "bytes", "sha256", "dtype", "shape"}
              and isinstance(data["path"], str) and _FILES.fullmatch(data["path"]) is not None
              and type(data["bytes"]) is int and 0 <= data["bytes"] <= MAPPED_FILE_MAX_BYTES
              and isinstance(data["sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", data["sha256"]) is not None
              and data["dtype"] in _DTYPES and isinstance(data["shape"], list) and len(data["shape"]) <= 4
              and all(type(n) is int and 0 <= n <= MAPPED_FILE_MAX_BYTES for n in data["shape"]))
        if not ok:
            raise MessageStoreError(f"manifest field files[{k}] is not a file entry the writer writes: {data!r:.200}")
        return cls(data["path"], data["bytes"], data["sha256"], data["dtype"], tuple(data["shape"]))

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "bytes": self.bytes, "sha256": self.sha256, "dtype": self.dtype,
                "shape": list(self.shape)}


_DTYPES = ("<f4", "<f8", "<i8", "|u1", "<i4", "<f2")
"""The dtypes a store's files may have (little-endian, never object)."""


@dataclass(frozen=True)
class GroupInfo:
    """One ``(model, domain)`` group of a store."""

    model: str
    domain: str
    model_sha256: str  # the model's zoo card digest (covers its weights)
    weights_sha256: str
    rows: int
    map_shape: tuple[int, int, int]
    confidence: bool

    def to_json(self) -> dict[str, Any]:
        return {"model": self.model, "domain": self.domain, "model_sha256": self.model_sha256,
                "weights_sha256": self.weights_sha256, "rows": self.rows, "map_shape": list(self.map_shape),
                "confidence": self.confidence}

    @classmethod
    def from_json(cls, data: Any, k: int) -> GroupInfo:
        keys = {"model", "domain", "model_sha256", "weights_sha256", "rows", "map_shape", "confidence"}
        ok = (isinstance(data, dict) and set(data) == keys and all(isinstance(data[n], str) and re.fullmatch(_NAME, data[n])
                                                                    for n in ("model", "domain"))
              and type(data["rows"]) is int and 0 <= data["rows"] <= MAX_ROWS and isinstance(data["map_shape"], list)
              and len(data["map_shape"]) == 3 and all(type(n) is int and 1 <= n <= 2**16 for n in data["map_shape"])
              and isinstance(data["confidence"], bool)
              and all(isinstance(data[n], str) for n in ("model_sha256", "weights_sha256")))
        if not ok:
            raise MessageStoreError(f"manifest field groups[{k}] is not a group the writer writes: {data!r:.200}")
        return cls(data["model"], data["domain"], data["model_sha256"], data["weights_sha256"], data["rows"],
                   tuple(data["map_shape"]), data["confidence"])  # type: ignore[arg-type]


@dataclass
class StoreStats:
    """Reads served by a store (``hits``) and asked of it but absent (``misses``, then computed), by
    product: ``message``, ``local``, ``confidence``, ``hits``."""

    hits: dict[str, int] = field(default_factory=dict)
    misses: dict[str, int] = field(default_factory=dict)

    def count(self, kind: str, hit: bool) -> None:
        table = self.hits if hit else self.misses
        table[kind] = table.get(kind, 0) + 1


# -- reading -----------------------------------------------------------------------------------------
def _index(keys: np.ndarray, where: str) -> dict[tuple[int, ...], int]:
    """Row of each key (``MessageStoreError`` naming ``where`` on a duplicate)."""
    out = {tuple(int(v) for v in k): i for i, k in enumerate(keys.tolist())}
    if len(out) != len(keys):
        raise MessageStoreError(f"{where} lists a key twice")
    return out


def _csr(offsets: np.ndarray, rows: int, total: int, where: str) -> None:
    """``offsets`` is ``(rows + 1,)``, starts at 0, never decreases, ends at ``total``."""
    ok = (offsets.shape == (rows + 1,) and offsets.dtype == np.int64 and int(offsets[0]) == 0
          and int(offsets[-1]) == total and bool(np.all(np.diff(offsets) >= 0)))
    if not ok:
        raise MessageStoreError(f"{where} is not a table of {rows} row offsets into {total} items")


@dataclass(frozen=True, eq=False)
class _Table:
    """Variable-length rows, concatenated (row ``i``: ``values[offsets[i]:offsets[i+1]]``)."""

    values: np.ndarray
    offsets: np.ndarray

    def row(self, i: int) -> np.ndarray:
        return self.values[int(self.offsets[i]):int(self.offsets[i + 1])]


@dataclass(frozen=True, eq=False)
class _Boxes:
    """Detections of many rows, concatenated (row ``i``: ``boxes[offsets[i]:offsets[i+1]]``)."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    offsets: np.ndarray

    def row(self, i: int) -> Detections:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return Detections(self.boxes[a:b], self.scores[a:b], self.labels[a:b])


class _Mapped:
    """A mapped ``(K, ...)`` file whose rows are checked against their sha256 the first time each is read."""

    def __init__(self, array: np.ndarray, digests: np.ndarray, path: str) -> None:
        self.array, self.digests, self.path = array, digests, path
        self.verified = np.zeros(len(array), dtype=bool)

    def row(self, i: int, what: str) -> np.ndarray:
        view = self.array[i]
        if not self.verified[i]:
            if hashlib.sha256(memoryview(view)).digest() != self.digests[i].tobytes():
                raise MessageStoreError(f"message store file {self.path} row {i} ({what}) does not match its sha256: "
                                        "the file is corrupt or was changed after the build (hydra-env cache verify)")
            self.verified[i] = True
        return view


@dataclass(eq=False)
class _Group:
    info: GroupInfo
    rows: dict[tuple[int, ...], int]
    features: _Mapped
    own: _Boxes
    local: _Boxes
    confidence: _Mapped | None


class MessageStore:
    """A store folder opened for reading (module docstring: what is checked when).

    ``expected``: the env's fingerprint; a store built for another is refused
    (:class:`MessageStoreMismatch`). ``model_sha256(name)``: the env's zoo card digest of a model;
    a group whose model's digest differs (retrained weights, another zoo) is refused too.
    """

    def __init__(self, path: str | os.PathLike[str], expected: StoreFingerprint | None = None,
                 model_sha256: Callable[[str], str] | None = None) -> None:
        self.root = Path(path)
        if not self.root.is_dir():
            raise MessageStoreError(f"message store {self.root} is not a folder (build one with hydra-env cache build)")
        manifest = self._manifest()
        self.fingerprint = StoreFingerprint.from_json(manifest["fingerprint"])
        if expected is not None:
            problem = self.fingerprint.mismatch(expected)
            if problem is not None:
                raise MessageStoreMismatch(f"message store {self.root} was built for other settings: fingerprint.{problem} "
                                           "(rebuild it for this env with hydra-env cache build)")
        self.built: dict[str, Any] = manifest.get("built", {})
        self.files = {e.path: e for e in (FileEntry.from_json(f, k) for k, f in enumerate(manifest["files"]))}
        if len(self.files) != len(manifest["files"]):
            raise MessageStoreError(f"message store {self.root}: manifest field files lists a path twice")
        self.groups_info = [GroupInfo.from_json(g, k) for k, g in enumerate(manifest["groups"])]
        if model_sha256 is not None:
            for g in self.groups_info:
                self._check_model(g, model_sha256)
        self._check_files()
        keys = self._small("frames/keys.npy")
        digests = self._small("frames/digests.npy")
        if keys.ndim != 2 or keys.shape[1] != 2 or digests.shape != (len(keys), 32):
            raise MessageStoreError(f"message store {self.root}: frames/keys.npy and frames/digests.npy disagree")
        self._frame_rows = _index(keys, f"message store file {self.root / 'frames/keys.npy'}")
        self._frame_digests = digests
        self._frames_checked: set[tuple[int, int]] = set()
        self._groups: dict[tuple[str, str], _Group] = {}
        for g in self.groups_info:
            if (g.model, g.domain) in self._groups:
                raise MessageStoreError(f"message store {self.root}: manifest lists group {g.model}@{g.domain} twice")
            self._groups[(g.model, g.domain)] = self._open_group(g)
        self._hits: dict[str, tuple[dict[tuple[int, ...], int], _Table]] = {}
        domains = manifest["hits"]
        if not isinstance(domains, list) or not all(isinstance(d, str) and re.fullmatch(_NAME, d) for d in domains):
            raise MessageStoreError(f"message store {self.root}: manifest field hits is not a list of domain names")
        for d in domains:
            self._hits[d] = self._open_hits(d)
        self.stats = StoreStats()

    # -- opening ---------------------------------------------------------------------------------
    def _manifest(self) -> dict[str, Any]:
        try:
            data = read_record(self.root, MANIFEST, MANIFEST_MAX_BYTES, "a message store manifest (MANIFEST_MAX_BYTES)")
        except NotOursError as exc:
            raise MessageStoreError(f"message store {self.root}: {exc.entry} {exc.problem}") from None
        needed = ("format", "version", "fingerprint", "groups", "hits", "files")
        if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
            raise MessageStoreError(f"message store {self.root}: {MANIFEST} is not a {FORMAT_NAME} manifest")
        if data.get("version") != FORMAT_VERSION:
            raise MessageStoreError(f"message store {self.root}: manifest field version is {data.get('version')!r}; "
                                    f"this hydra-env reads version {FORMAT_VERSION} (rebuild the store)")
        missing = [k for k in needed if k not in data]
        if missing or not isinstance(data["files"], list) or not isinstance(data["groups"], list):
            raise MessageStoreError(f"message store {self.root}: manifest lacks {missing or 'a files or groups list'}")
        return data

    def _check_model(self, g: GroupInfo, model_sha256: Callable[[str], str]) -> None:
        try:
            mine = model_sha256(g.model)
        except Exception as exc:  # noqa: BLE001 - any failure to find the model is a refusal of the store
            raise MessageStoreMismatch(f"message store {self.root}: group {g.model}@{g.domain}: model {g.model!r} is not "
                                       f"usable in this env's zoo ({exc})") from None
        if mine != g.model_sha256:
            raise MessageStoreMismatch(f"message store {self.root} was built for other settings: groups[{g.model}@{g.domain}]"
                                       f".model_sha256 is {g.model_sha256[:12]}... in the store, {mine[:12]}... in this "
                                       "env's zoo (retrained weights or another zoo_dir; rebuild the store)")

    def _path(self, rel: str) -> Path:
        try:
            return contained(self.root, rel, f"message store file {rel!r}")
        except PathEscapeError as exc:
            raise MessageStoreError(f"message store {self.root}: {exc}") from None

    def _check_files(self) -> None:
        """Every listed file a regular file of its recorded size (a truncated one named)."""
        for rel, e in self.files.items():
            path = self._path(rel)
            try:
                st = os.stat(path)
            except FileNotFoundError:
                raise MessageStoreError(f"message store file {path} is missing (the manifest lists it)") from None
            if not stat.S_ISREG(st.st_mode):
                raise MessageStoreError(f"message store file {path} is not a regular file")
            if st.st_size != e.bytes:
                how = "truncated" if st.st_size < e.bytes else "longer than recorded"
                raise MessageStoreError(f"message store file {path} is {how}: {st.st_size} bytes, the manifest says "
                                        f"{e.bytes} (rebuild the store)")

    def _entry(self, rel: str) -> FileEntry:
        if rel not in self.files:
            raise MessageStoreError(f"message store {self.root}: the manifest lists no {rel}")
        return self.files[rel]

    def _checked_array(self, rel: str, array: np.ndarray) -> np.ndarray:
        e = self.files[rel]
        if array.dtype.str != e.dtype or array.shape != e.shape:
            raise MessageStoreError(f"message store file {self._path(rel)} holds {array.dtype.str} {array.shape}, the "
                                    f"manifest says {e.dtype} {e.shape}")
        return array

    def _small(self, rel: str) -> np.ndarray:
        """A small file read whole, its sha256 checked, as a read-only array."""
        e, path = self._entry(rel), self._path(rel)
        try:
            data = read_regular_file(path, f"message store file {rel!r}", SMALL_FILE_MAX_BYTES,
                                     "a message store file (SMALL_FILE_MAX_BYTES)")
        except UnsafeFileError as exc:
            raise MessageStoreError(str(exc)) from None
        if hashlib.sha256(data).hexdigest() != e.sha256:
            raise MessageStoreError(f"message store file {path} does not match its sha256 in the manifest: corrupt or "
                                    "changed after the build (rebuild the store)")
        try:
            array = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise MessageStoreError(f"message store file {path} is not a .npy array ({exc})") from None
        array = self._checked_array(rel, array)
        array.setflags(write=False)
        return array

    def _mapped(self, rel: str) -> np.ndarray:
        """A large file opened by copy-on-write memory map (dtype and shape checked; rows: :class:`_Mapped`)."""
        path = self._path(rel)
        self._entry(rel)
        try:
            array = np.load(path, mmap_mode="c", allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise MessageStoreError(f"message store file {path} is not a .npy array ({exc})") from None
        if not isinstance(array, np.memmap) or not array.flags.c_contiguous:
            raise MessageStoreError(f"message store file {path} is not a C-ordered array that can be mapped")
        return self._checked_array(rel, array)

    def _boxes(self, base: str, prefix: str, offsets: str, rows: int) -> _Boxes:
        boxes, scores = self._small(f"{base}/{prefix}boxes.npy"), self._small(f"{base}/{prefix}scores.npy")
        labels, offs = self._small(f"{base}/{prefix}labels.npy"), self._small(f"{base}/{offsets}.npy")
        n = len(boxes)
        if boxes.shape != (n, 7) or scores.shape != (n,) or labels.shape != (n,):
            raise MessageStoreError(f"message store {self.root}: {base}/{prefix}boxes, scores and labels disagree in length")
        _csr(offs, rows, n, f"message store file {self._path(f'{base}/{offsets}.npy')}")
        return _Boxes(boxes, scores, labels, offs)

    def _open_group(self, g: GroupInfo) -> _Group:
        base = group_dir(g.model, g.domain)
        keys = self._small(f"{base}/keys.npy")
        if keys.shape != (g.rows, 3):
            raise MessageStoreError(f"message store file {self._path(base + '/keys.npy')} has shape {keys.shape}; the "
                                    f"group has {g.rows} rows")
        features = self._mapped(f"{base}/features.npy")
        if features.shape != (g.rows, *g.map_shape):
            raise MessageStoreError(f"message store file {self._path(base + '/features.npy')} has shape {features.shape}; "
                                    f"the group's maps are {g.rows} x {g.map_shape}")
        digests = self._small(f"{base}/features_rows.npy")
        confidence = None
        if g.confidence:
            conf = self._mapped(f"{base}/confidence.npy")
            conf_digests = self._small(f"{base}/confidence_rows.npy")
            if conf.shape != (g.rows, *g.map_shape[1:]) or conf_digests.shape != (g.rows, 32):
                raise MessageStoreError(f"message store {self.root}: {base}/confidence.npy has shape {conf.shape}")
            confidence = _Mapped(conf, conf_digests, str(self._path(base + "/confidence.npy")))
        if digests.shape != (g.rows, 32):
            raise MessageStoreError(f"message store {self.root}: {base}/features_rows.npy has shape {digests.shape}")
        return _Group(g, _index(keys, f"message store file {self._path(base + '/keys.npy')}"),
                      _Mapped(features, digests, str(self._path(base + "/features.npy"))),
                      self._boxes(base, "", "box_offsets", g.rows), self._boxes(base, "local_", "local_offsets", g.rows),
                      confidence)

    def _open_hits(self, domain: str) -> tuple[dict[tuple[int, ...], int], _Table]:
        base = f"hits/{domain}"
        keys, offsets, counts = (self._small(f"{base}/{n}.npy") for n in ("keys", "offsets", "counts"))
        if keys.ndim != 2 or keys.shape[1] != 3 or counts.ndim != 1:
            raise MessageStoreError(f"message store {self.root}: {base} is not a hit-count table")
        _csr(offsets, len(keys), len(counts), f"message store file {self._path(base + '/offsets.npy')}")
        return _index(keys, f"message store file {self._path(base + '/keys.npy')}"), _Table(counts, offsets)

    # -- reading ---------------------------------------------------------------------------------
    def check_frame(self, sequence: int, index: int, frame: Callable[[], Frame]) -> bool:
        """Whether the store holds frame ``(sequence, index)``; ``MessageStoreError`` if it holds it and
        its truth digest differs from ``frame()``'s (checked once per frame: ``frame`` is called only then)."""
        key = (sequence, index)
        if key in self._frames_checked:
            return True
        row = self._frame_rows.get(key)
        if row is None:
            return False
        if frame_digest(frame()) != self._frame_digests[row].tobytes():
            raise MessageStoreError(f"message store {self.root}: frame {sequence}/{index} is not the frame this env plays "
                                    "(its objects, agents or poses differ: the world generator changed since the "
                                    "build; rebuild the store)")
        self._frames_checked.add(key)
        return True

    def message(self, sequence: int, index: int, agent: int, model: str, domain: str) -> tuple[torch.Tensor, Detections] | None:
        """The stored map (a zero-copy view of the mapped file) and boxes of a row, or None."""
        g, row = self._row(sequence, index, agent, model, domain)
        if g is None:
            return None
        where = f"sequence {sequence}, frame {index}, agent {agent}"
        return torch.from_numpy(g.features.row(row, where)), g.own.row(row)

    def local_decoding(self, sequence: int, index: int, agent: int, model: str, domain: str) -> Detections | None:
        """The ego's stored local decoding of a row's map, or None."""
        g, row = self._row(sequence, index, agent, model, domain)
        return None if g is None else g.local.row(row)

    def confidence(self, sequence: int, index: int, agent: int, model: str, domain: str) -> np.ndarray | None:
        """The sender head's stored confidence ``(H, W)`` of a row (a view of the mapped file), or None."""
        g, row = self._row(sequence, index, agent, model, domain)
        if g is None or g.confidence is None:
            return None
        return g.confidence.row(row, f"sequence {sequence}, frame {index}, agent {agent}")

    def hit_counts(self, sequence: int, index: int, agent: int, domain: str) -> np.ndarray | None:
        """The stored hit counts of an agent's ``domain`` scan, or None."""
        table = self._hits.get(domain)
        if table is None:
            return None
        row = table[0].get((sequence, index, agent))
        return None if row is None else table[1].row(row)

    def _row(self, sequence: int, index: int, agent: int, model: str, domain: str) -> tuple[_Group | None, int]:
        g = self._groups.get((model, domain))
        if g is None:
            return None, -1
        row = g.rows.get((sequence, index, agent))
        return (None, -1) if row is None else (g, row)

    # -- reporting -------------------------------------------------------------------------------
    @property
    def nbytes(self) -> int:
        """Bytes of every file of the store (the manifest's record)."""
        return sum(e.bytes for e in self.files.values())

    def hit_domains(self) -> dict[str, int]:
        """Rows of each domain's hit-count table."""
        return {d: len(t[0]) for d, t in self._hits.items()}

    def frames(self) -> list[tuple[int, int]]:
        """The ``(sequence, frame)`` pairs the store holds, sorted."""
        return sorted(self._frame_rows)

    def verify(self, progress: Callable[[Iterable[str]], Iterable[str]] | None = None) -> int:
        """Hash every file whole against the manifest and every map row against its digest
        (``MessageStoreError`` naming the first that differs); the bytes checked."""
        names: Iterable[str] = sorted(self.files)
        total = 0
        for rel in (progress(names) if progress is not None else names):
            e, path = self.files[rel], self._path(rel)
            h = hashlib.sha256()
            with open(path, "rb") as f:
                while chunk := f.read(1 << 22):
                    h.update(chunk)
            if h.hexdigest() != e.sha256:
                raise MessageStoreError(f"message store file {path} does not match its sha256 in the manifest: corrupt or "
                                        "changed after the build (rebuild the store)")
            total += e.bytes
        for g in self._groups.values():
            for mapped in (g.features, g.confidence):
                if mapped is not None:
                    for i in range(len(mapped.array)):
                        mapped.row(i, f"row {i}")
        return total


def stored_groups(store: MessageStore) -> Sequence[GroupInfo]:
    """The groups of ``store`` in manifest order."""
    return tuple(store.groups_info)


def describe(store: MessageStore) -> Mapping[str, Any]:
    """What ``hydra-env cache info`` prints: fingerprint, build record, frames, groups, hit tables, bytes."""
    return {"path": str(store.root), "fingerprint": store.fingerprint.to_json(), "built": store.built,
            "frames": len(store.frames()), "groups": [g.to_json() for g in store.groups_info],
            "hits": store.hit_domains(), "bytes": store.nbytes}


# -- writing ---------------------------------------------------------------------------------------
class StoreFiles:
    """The files written into a (private, temp) store folder, each recorded with its sha256 as the
    manifest lists it. Arrays are written little-endian, C-ordered, never as objects."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.entries: list[FileEntry] = []

    def save(self, rel: str, array: np.ndarray) -> None:
        """Write ``array`` whole as ``rel`` (a new, fsync'd file)."""
        array = _storable(np.ascontiguousarray(array), rel)
        buf = io.BytesIO()
        np.save(buf, array, allow_pickle=False)
        data = buf.getvalue()
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        self.entries.append(FileEntry(rel, len(data), hashlib.sha256(data).hexdigest(), array.dtype.str, array.shape))

    def mapped(self, rel: str, shape: tuple[int, ...], dtype: np.dtype) -> RowWriter:
        """A ``(K, ...)`` file written row by row through a memory map (:class:`RowWriter`)."""
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        return RowWriter(self, rel, np.lib.format.open_memmap(path, mode="w+", dtype=_storable_dtype(dtype, rel),
                                                              shape=shape))

    def record(self, rel: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
        """Hash and record a finished mapped file ``rel`` of ``shape`` and ``dtype``."""
        path = self.root / rel
        h = hashlib.sha256()
        with open(path, "rb") as f:
            os.fsync(f.fileno())
            while chunk := f.read(1 << 22):
                h.update(chunk)
        self.entries.append(FileEntry(rel, path.stat().st_size, h.hexdigest(), np.dtype(dtype).str, tuple(shape)))


class RowWriter:
    """Rows of one mapped file, each hashed as written (the ``*_rows.npy`` digests)."""

    def __init__(self, files: StoreFiles, rel: str, array: np.memmap) -> None:
        self.files, self.rel, self.array = files, rel, array
        self.digests = np.zeros((len(array), 32), dtype=np.uint8)

    def put(self, i: int, value: np.ndarray) -> None:
        """Write row ``i`` (``ValueError`` if its dtype or shape is not the file's)."""
        if value.dtype != self.array.dtype or value.shape != self.array.shape[1:]:
            raise ValueError(f"message store {self.rel}: row {i} is {value.dtype} {value.shape}, the file holds "
                             f"{self.array.dtype} {self.array.shape[1:]}")
        self.array[i] = value
        self.digests[i] = np.frombuffer(hashlib.sha256(memoryview(np.ascontiguousarray(value))).digest(), dtype=np.uint8)

    def close(self, digests_rel: str) -> None:
        """Flush the map, record the file and write its row digests."""
        self.array.flush()
        shape, dtype = self.array.shape, self.array.dtype
        del self.array  # unmapped before it is hashed
        self.files.record(self.rel, shape, dtype)
        self.files.save(digests_rel, self.digests)


def _storable_dtype(dtype: np.dtype, rel: str) -> np.dtype:
    out = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).byteorder == ">" else np.dtype(dtype)
    if out.str not in _DTYPES:
        raise ValueError(f"message store {rel}: dtype {out} is not one a store holds ({_DTYPES})")
    return out


def _storable(array: np.ndarray, rel: str) -> np.ndarray:
    return array.astype(_storable_dtype(array.dtype, rel), copy=False)


def write_manifest(files: StoreFiles, fingerprint: StoreFingerprint, groups: Sequence[GroupInfo],
                   hit_domains: Sequence[str], built: Mapping[str, Any]) -> None:
    """The manifest, written last (a folder without it is no store)."""
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "fingerprint": fingerprint.to_json(),
                "built": dict(built), "groups": [g.to_json() for g in groups], "hits": list(hit_domains),
                "files": [e.to_json() for e in files.entries]}
    data = json.dumps(manifest, indent=1, allow_nan=False).encode()
    with open(files.root / MANIFEST, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
