"""On-disk synthetic datasets: one compressed ``.npz`` per frame plus a JSON index.

Layout of a dataset folder ``DIR`` (and what sits beside it)::

    DIR/index.json                  format, version, DatasetConfig, per sequence its files + sha256
    DIR/seq_0000/layout.npz         the sequence's road layout (for rendering)
    DIR/seq_0000/frame_0000.npz     one Frame: world truth + every agent's scan per domain
    .DIR.lock                       beside DIR: the write lock (``fcntl.flock``), kept between writes
    .DIR.tmp-<id>, .DIR.old-<id>    beside DIR, only while a write runs (or after one was killed)

Writing (:func:`write_dataset`) is all or nothing: the whole dataset is written into a fresh
``.DIR.tmp-<id>`` folder next to ``DIR`` (same filesystem), every file and folder fsync'd, the
index last; then it is renamed into place. An existing dataset is renamed aside to
``.DIR.old-<id>`` first, the new one renamed in, and the old one deleted. A process killed at any
point therefore leaves either the previous dataset or the new complete one; the next write or read
of ``DIR`` finds the leftovers (a ``.tmp`` folder is always incomplete and deleted; an ``.old``
folder is deleted if ``DIR`` exists and renamed back to ``DIR`` if the kill fell between the two
renames). Writers hold ``.DIR.lock``: a second writer of the same folder fails at once with
:class:`DatasetBusyError` instead of interleaving files. An existing dataset is replaced only with
``overwrite=True`` (CLI ``--overwrite``), and a non-empty folder that is not a dataset never.

Reading (:class:`DiskDataset`): the index binds every file to its ``(sequence, frame)`` and its
sha256, both mandatory; paths must stay inside ``DIR``; a frame file also records its own
``(sequence, frame)``, checked on read, so swapped entries fail. Each file is hashed once and the
verification remembered by (device, inode, size, mtime_ns); a small LRU keeps the last frame files
with their arrays decoded on demand, so the environment's many per-step truth and scan requests
read, hash and decompress a file once. A file that changes after it was verified (new size, mtime
or inode) is read and hashed again; one rewritten in place with its size and mtime restored is not
(the cost of not hashing per read). Every problem raises :class:`DatasetFileError` naming the file
or the index entry.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import secrets
import shutil
import time
import warnings
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from hydra_env.data.frame import Frame, FrameSource
from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset
from hydra_env.world.lidar import LidarScan
from hydra_env.world.roads import RoadLayout

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: writes are not locked (documented)
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "DatasetBusyError",
    "DatasetFileError",
    "DiskDataset",
    "write_dataset",
    "FORMAT_NAME",
    "FORMAT_VERSION",
]

FORMAT_NAME = "hydra-env-synthetic"
FORMAT_VERSION = 2  # v2: entries bind (sequence, frame); layout files record their sequence
READABLE_VERSIONS = (1, 2)  # v1 (no bindings in the index) is still read; frame files always had "meta"
INDEX_FILE = "index.json"
LAYOUT_META = "meta.sequence"  # key of the layout file's own sequence index (v2)

_FRAME_ARRAYS = (
    "object_ids",
    "object_labels",
    "object_boxes",
    "clutter_ids",
    "clutter_boxes",
    "agent_ids",
    "agent_types",
    "agent_poses",
    "agent_sensor_heights",
)
_SHA256 = re.compile(r"[0-9a-f]{64}")
_SEQ_DIR = re.compile(r"seq_\d{4,}")
_TMP_TAG, _OLD_TAG = ".tmp-", ".old-"
_BUSY_WAIT_S = 5.0  # how long a reader waits for a writer that is between its two renames


class DatasetFileError(RuntimeError):
    """A dataset file is missing, corrupt or inconsistent with its index; the message names it."""


class DatasetBusyError(DatasetFileError):
    """Another process holds the dataset folder's write lock (a write is in progress)."""


def _checkpoint(point: str) -> None:
    """Hook called at each step of a write: ``frame:<k>`` after k frames, ``written`` (temp folder
    complete), ``aside`` (old dataset renamed aside), ``swapped`` (new one in place, old not yet
    deleted). Does nothing; crash tests replace it to kill or pause a writer at that point."""


# -- frames <-> arrays ----------------------------------------------------------------------------
def frame_to_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Flatten a Frame into named arrays (``scan.<domain>.<agent>.points`` / ``.hit_ids`` for scans);
    ``meta`` holds ``(sequence, index)``, which the reader checks against the index entry."""
    out: dict[str, np.ndarray] = {
        "meta": np.array([frame.sequence, frame.index], dtype=np.int64),
        "timestamp": np.array(frame.timestamp, dtype=np.float64),
        "domains": np.array(frame.domains, dtype=str),
    }
    out.update({name: np.asarray(getattr(frame, name)) for name in _FRAME_ARRAYS})
    for domain, scans in frame.scans.items():
        for a, scan in enumerate(scans):
            out[f"scan.{domain}.{a}.points"] = scan.points
            out[f"scan.{domain}.{a}.hit_ids"] = scan.hit_ids
    return out


def frame_from_arrays(arrays: dict[str, np.ndarray]) -> Frame:
    """Inverse of :func:`frame_to_arrays`."""
    num_agents = len(arrays["agent_ids"])
    scans = {
        str(d): tuple(
            LidarScan(points=arrays[f"scan.{d}.{a}.points"], hit_ids=arrays[f"scan.{d}.{a}.hit_ids"])
            for a in range(num_agents)
        )
        for d in arrays["domains"].tolist()
    }
    sequence, index = (int(v) for v in arrays["meta"])
    return Frame(
        sequence=sequence,
        index=index,
        timestamp=float(arrays["timestamp"]),
        scans=scans,
        **{name: arrays[name] for name in _FRAME_ARRAYS},
    )


# -- files ----------------------------------------------------------------------------------------
def _sha256(data: bytes) -> str:
    """Hex sha256 of ``data`` (one function, so tests and benchmarks can count the hashing)."""
    return hashlib.sha256(data).hexdigest()


def _write_synced(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file and fsync it (it lives in a private temp folder: no rename needed)."""
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    """fsync a folder so the names created or renamed in it survive a crash (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write a compressed npz as a new, fsync'd file; return its sha256."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    _write_synced(path, data)
    return _sha256(data)


_FileKey = tuple[int, int, int, int]  # (st_dev, st_ino, st_size, st_mtime_ns): "the same file, unchanged"


def _file_key(st: os.stat_result) -> _FileKey:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def _read_file(path: Path) -> tuple[bytes, _FileKey]:
    """The file's bytes and the identity of what was read (fstat of the open file, so a rename
    between stat and read cannot mix two files)."""
    with open(path, "rb") as f:
        key = _file_key(os.fstat(f.fileno()))
        return f.read(), key


def _decode_npz(data: bytes, what: str) -> dict[str, np.ndarray]:
    """Arrays of an npz, read-only (they may be served to several callers from the cache)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except Exception as exc:  # zipfile / numpy format errors
        raise DatasetFileError(f"dataset file cannot be read ({exc.__class__.__name__}: {exc}): {what}") from exc
    for arr in arrays.values():
        arr.flags.writeable = False
    return arrays


def _read_verified(ref: _FileRef, verified: dict[Path, _FileKey] | None = None) -> tuple[bytes, _FileKey]:
    """The bytes of index entry ``ref``'s file, checked against its sha256; returns them and the file key.

    The sha256 is computed unless ``verified`` already holds this path with the same file key (same
    inode, size and mtime: these bytes were hashed before); a verified file is recorded there.
    """
    try:
        data, key = _read_file(ref.path)
    except FileNotFoundError:
        raise DatasetFileError(f"dataset file is missing: {ref.path} (index entry {ref.entry})") from None
    except OSError as exc:
        raise DatasetFileError(f"dataset file cannot be opened ({exc}): {ref.path} (index entry {ref.entry})") from exc
    if verified is None or verified.get(ref.path) != key:
        if _sha256(data) != ref.sha256:
            raise DatasetFileError(f"dataset file is corrupt (sha256 mismatch with index entry {ref.entry}): "
                                   f"{ref.path}")
        if verified is not None:
            verified[ref.path] = key
    return data, key


def _load_npz(ref: _FileRef, verified: dict[Path, _FileKey] | None = None) -> dict[str, np.ndarray]:
    """Read, verify and decode every array of index entry ``ref``'s file (read-only arrays)."""
    data, _ = _read_verified(ref, verified)
    return _decode_npz(data, f"{ref.path} (index entry {ref.entry})")


# -- writing --------------------------------------------------------------------------------------
def write_dataset(dataset: SyntheticDataset, out_dir: str | os.PathLike[str], progress: bool = True,
                  overwrite: bool = False) -> Path:
    """Generate every frame of ``dataset`` and write it as the dataset folder ``out_dir``; returns
    the index path.

    All or nothing (see the module docstring): the files go to a temp folder beside ``out_dir``
    that is renamed into place once complete, under a lock that makes a concurrent writer of the
    same folder fail with :class:`DatasetBusyError`. ``out_dir`` may be missing or an empty folder;
    an existing dataset is replaced whole (no stale files) only with ``overwrite=True``; any other
    non-empty folder is refused, since replacing it would delete files that are not ours.
    """
    if not isinstance(overwrite, bool):
        raise TypeError(f"write_dataset overwrite must be a bool; got {overwrite!r}")
    root = _target(out_dir)
    root.parent.mkdir(parents=True, exist_ok=True)
    with _write_lock(root):
        _recover(root)
        _check_replaceable(root, overwrite)
        tmp = _new_sibling(root, _TMP_TAG, create=True)
        try:
            _write_tree(dataset, tmp, progress)
            _checkpoint("written")
            _swap_in(tmp, root)
        finally:
            if tmp.exists():  # failed before the swap: the partial copy goes, the target is untouched
                shutil.rmtree(tmp, ignore_errors=True)
    return root / INDEX_FILE


def _target(out_dir: str | os.PathLike[str]) -> Path:
    """The absolute dataset folder (symlinks followed, so temp folders land on its filesystem)."""
    root = Path(out_dir).expanduser().resolve()
    if root.parent == root:
        raise DatasetFileError(f"write_dataset out_dir must be a folder below a parent; got {str(out_dir)!r}")
    return root


def _sibling_glob(root: Path, tag: str) -> list[Path]:
    """Leftover ``.<name><tag><pid>-<random>`` folders beside ``root`` (sorted by name; the exact
    pattern, so the temp folders of a neighbour named e.g. ``<name>.old-x`` are not taken for ours)."""
    pattern = re.compile(re.escape(f".{root.name}{tag}") + r"\d+-[0-9a-f]{12}")
    try:
        return sorted(p for p in root.parent.iterdir() if pattern.fullmatch(p.name))
    except FileNotFoundError:
        return []


def _new_sibling(root: Path, tag: str, create: bool) -> Path:
    """A fresh unique ``.<name><tag><pid>-<random>`` path beside ``root``, created as a folder if asked
    (``os.mkdir`` fails rather than reuse a name; the default mode honours the umask)."""
    path = root.parent / f".{root.name}{tag}{os.getpid()}-{secrets.token_hex(6)}"
    if create:
        path.mkdir()
    return path


def _lock_path(root: Path) -> Path:
    return root.parent / f".{root.name}.lock"


@contextmanager
def _write_lock(root: Path, wait_s: float = 0.0) -> Iterator[None]:
    """Hold the exclusive ``flock`` of ``.<name>.lock`` beside ``root`` (released on exit or when the
    process dies); raise :class:`DatasetBusyError` if another process still holds it after ``wait_s``.
    The lock file itself is never deleted: removing it would let two processes lock different inodes."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    path = _lock_path(root)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except PermissionError:  # another user's lock file: flock works on a read-only descriptor too
        fd = os.open(path, os.O_RDONLY)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
                    raise DatasetBusyError(
                        f"another process (pid {holder}) is writing the dataset {root}: lock {path} is held; "
                        "wait for it to finish or write to another folder"
                    ) from None
                time.sleep(0.05)
        try:  # the holder's pid, for the message a waiting process prints
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)


def _recover(root: Path) -> None:
    """Clean up after a writer that was killed (call with the lock held, so no writer is running).

    ``.tmp`` folders are never complete-and-promoted, so they go. An ``.old`` folder is the previous
    dataset: deleted if ``root`` exists (the kill came after the swap), renamed back to ``root`` if
    the kill fell between the two renames (``root`` missing)."""
    for tmp in _sibling_glob(root, _TMP_TAG):
        shutil.rmtree(tmp, ignore_errors=True)
    olds = _sibling_glob(root, _OLD_TAG)
    if olds and (not os.path.lexists(root) or (root.is_dir() and not any(root.iterdir()))):
        if len(olds) > 1:
            raise DatasetFileError(f"{len(olds)} superseded copies of {root} are left ({[p.name for p in olds]}); "
                                   f"rename the one to keep to {root} and delete the others")
        os.rename(olds.pop(), root)
    for old in olds:
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(root.parent)


def _is_dataset_entry(path: Path) -> bool:
    """Whether ``path`` (an entry of a dataset folder) is something :func:`write_dataset` creates."""
    if path.name == INDEX_FILE:
        return path.is_file() and not path.is_symlink()
    return bool(_SEQ_DIR.fullmatch(path.name)) and path.is_dir() and not path.is_symlink()


def _check_replaceable(root: Path, overwrite: bool) -> None:
    """Refuse to write over anything but nothing, an empty folder, or (with ``overwrite``) a dataset."""
    if not os.path.lexists(root):
        return
    if not root.is_dir():
        raise DatasetFileError(f"write_dataset out_dir exists and is not a folder: {root}")
    if os.path.ismount(root):
        raise DatasetFileError(f"write_dataset out_dir {root} is a mount point, which cannot be renamed into "
                               "place; write to a folder inside it")
    entries = sorted(root.iterdir())
    if not entries:
        return
    foreign = [p.name for p in entries if not _is_dataset_entry(p)]
    if foreign:
        raise DatasetFileError(f"refusing to replace {root}: it holds files that are not part of a hydra-env "
                               f"dataset ({foreign[:5]}); choose a new or empty folder")
    if not overwrite:
        raise DatasetFileError(f"{root} already holds a dataset; pass overwrite=True (CLI: --overwrite) "
                               "to replace it whole")


def _write_tree(dataset: SyntheticDataset, tmp: Path, progress: bool) -> None:
    """Every sequence's files and then the index into the (empty, private) folder ``tmp``, synced."""
    sequences: list[dict[str, Any]] = []
    bar = tqdm(total=len(dataset), desc="frames", unit="frame", disable=not progress)
    written = 0
    try:
        for s in range(dataset.num_sequences):
            seq_dir = tmp / f"seq_{s:04d}"
            seq_dir.mkdir()
            layout = {**dataset.scenario(s).layout.to_arrays(), LAYOUT_META: np.array(s, dtype=np.int64)}
            rel = f"{seq_dir.name}/layout.npz"
            entry: dict[str, Any] = {
                "index": s,
                "scenario_seed": dataset.scenario_seed(s),
                "layout": {"sequence": s, "file": rel, "sha256": _save_npz(tmp / rel, layout)},
                "frames": [],
            }
            for t, frame in enumerate(dataset.sequence(s)):
                if (frame.sequence, frame.index) != (s, t):
                    raise DatasetFileError(f"the dataset served frame {frame.sequence}/{frame.index} for {s}/{t}")
                rel = f"{seq_dir.name}/frame_{t:04d}.npz"
                entry["frames"].append({"sequence": s, "frame": t, "file": rel,
                                        "sha256": _save_npz(tmp / rel, frame_to_arrays(frame))})
                written += 1
                bar.update(1)
                _checkpoint(f"frame:{written}")
            _fsync_dir(seq_dir)
            sequences.append(entry)
    finally:
        bar.close()
    index = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "config": dataset.config.to_json(),
             "sequences": sequences}
    _write_synced(tmp / INDEX_FILE, json.dumps(index, indent=1).encode())
    _fsync_dir(tmp)


def _swap_in(tmp: Path, root: Path) -> None:
    """Make the complete folder ``tmp`` the dataset ``root``, atomically where ``root`` is missing or
    empty (rename replaces an empty folder), else old aside -> new in -> old deleted."""
    if not os.path.lexists(root) or not any(root.iterdir()):
        os.rename(tmp, root)
        _fsync_dir(root.parent)
        _checkpoint("swapped")
        return
    aside = _new_sibling(root, _OLD_TAG, create=False)
    os.rename(root, aside)
    _fsync_dir(root.parent)
    _checkpoint("aside")
    try:
        os.rename(tmp, root)
    except BaseException:
        os.rename(aside, root)  # put the previous dataset back before reporting
        raise
    _fsync_dir(root.parent)
    _checkpoint("swapped")
    shutil.rmtree(aside, ignore_errors=True)  # a kill here leaves an .old folder: the next _recover deletes it
    _fsync_dir(root.parent)


# -- reading --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _FileRef:
    """One file of the index: where its entry is (for messages), its checked path and sha256."""

    entry: str  # e.g. "sequences[0].frames[2]"
    path: Path
    sha256: str


@dataclass(frozen=True)
class _SequenceRef:
    """One sequence of the index, validated; ``bound``: its files record their own sequence (v2)."""

    scenario_seed: int
    layout: _FileRef
    frames: tuple[_FileRef, ...]
    bound: bool


class DiskDataset(FrameSource):
    """A dataset written by :func:`write_dataset`, served lazily with the SyntheticDataset interface.

    The index is validated whole on construction (sha256 of every file mandatory, paths inside the
    folder, entries bound to their sequence and frame). The last ``cache_frames`` frame files are
    kept, their arrays decoded on first use (read-only, shared by every caller) and checked against
    their file's identity with one ``stat`` per access; each file's sha256 verification is
    remembered until the file changes, so it is hashed once however often it is read. A dataset
    replaced by :func:`write_dataset` while open fails with :class:`DatasetFileError` on the files
    that changed (the sha256 differs): open it again.
    """

    def __init__(self, root: str | os.PathLike[str], cache_frames: int = 2) -> None:
        if isinstance(cache_frames, bool) or not isinstance(cache_frames, int) or cache_frames < 0:
            raise ValueError(f"DiskDataset cache_frames must be an int >= 0; got {cache_frames!r}")
        self.root = Path(root)
        self.cache_frames = cache_frames
        self._verified: dict[Path, _FileKey] = {}
        self._frames: OrderedDict[tuple[int, int], _FrameFile] = OrderedDict()
        self.config, self._refs = _read_index(self.root)

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the frame cache (open in-memory npz files); the verifications travel."""
        state = self.__dict__.copy()
        state["_frames"] = OrderedDict()
        return state

    def scenario_seed(self, sequence: int) -> int:
        return self._entry(sequence).scenario_seed

    def layout(self, sequence: int) -> RoadLayout:
        ref = self._entry(sequence).layout
        arrays = _load_npz(ref, self._verified)
        stored = arrays.pop(LAYOUT_META, None)
        if stored is None and self._entry(sequence).bound:
            raise DatasetFileError(f"{ref.path} records no sequence ({LAYOUT_META!r}), which a version "
                                   f"{FORMAT_VERSION} index requires (index entry {ref.entry})")
        if stored is not None and int(stored) != sequence:
            raise DatasetFileError(f"{ref.path} holds the layout of sequence {int(stored)} but index entry "
                                   f"{ref.entry} binds it to sequence {sequence} (entries swapped?)")
        try:
            return RoadLayout.from_arrays(arrays)
        except (KeyError, ValueError, TypeError) as exc:
            raise DatasetFileError(f"dataset file holds no valid layout ({exc!r}): {ref.path} "
                                   f"(index entry {ref.entry})") from exc

    def frame(self, sequence: int, index: int) -> Frame:
        return self._file(sequence, index).frame()

    def truth(self, sequence: int, index: int) -> Frame:
        """The frame without its scans (what the environment keeps per frame stays small; the scans
        are served by :meth:`scan`, decoded only for the agents and domains asked for)."""
        return self._file(sequence, index).truth()

    def scan(self, sequence: int, index: int, agent: int, domain: str) -> LidarScan:
        return self._file(sequence, index).scan(agent, domain)

    def _file(self, sequence: int, index: int) -> _FrameFile:
        """The frame file of ``(sequence, index)``: from the LRU if its file is unchanged (one ``stat``),
        else read (hashed only if not verified before in this state) and remembered."""
        self._check_index(sequence, index)
        ref = self._entry(sequence).frames[index]
        cached = self._frames.get((sequence, index))
        if cached is not None:
            try:
                unchanged = _file_key(os.stat(ref.path)) == cached.key
            except OSError:
                unchanged = False  # gone or unreadable: the read below reports it
            if unchanged:
                self._frames.move_to_end((sequence, index))
                return cached
            del self._frames[(sequence, index)]
        data, key = _read_verified(ref, self._verified)
        file = _FrameFile(data, key, ref, sequence, index)
        if self.cache_frames > 0:
            self._frames[(sequence, index)] = file
            while len(self._frames) > self.cache_frames:
                self._frames.popitem(last=False)
        return file

    def _entry(self, sequence: int) -> _SequenceRef:
        self._check_sequence(sequence)
        return self._refs[sequence]


class _FrameFile:
    """One verified frame file, its arrays decoded on first use and kept (read-only): the environment
    asks for the truth and for one domain's scan per agent, so the other domains stay compressed.
    The file's own ``meta`` (sequence, frame) must match the index entry that pointed to it."""

    def __init__(self, data: bytes, key: _FileKey, ref: _FileRef, sequence: int, index: int) -> None:
        self.key = key
        self.ref = ref
        self._arrays: dict[str, np.ndarray] = {}
        self._truth: Frame | None = None
        self._frame: Frame | None = None
        try:
            self._npz = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception as exc:  # zipfile / numpy format errors
            raise self._error(f"cannot be read ({exc.__class__.__name__}: {exc})") from exc
        stored = tuple(int(v) for v in self.array("meta").reshape(-1))
        if stored != (sequence, index):
            raise DatasetFileError(f"{ref.path} holds frame {'/'.join(map(str, stored))} but index entry {ref.entry} "
                                   f"binds it to sequence {sequence}, frame {index} (entries swapped?)")
        self.sequence, self.index = sequence, index
        self.domains = tuple(str(d) for d in self.array("domains").tolist())

    def _error(self, problem: str) -> DatasetFileError:
        return DatasetFileError(f"dataset file {problem}: {self.ref.path} (index entry {self.ref.entry})")

    def array(self, name: str) -> np.ndarray:
        """Member ``name`` of the file, decoded once, read-only (it is shared by every caller)."""
        arr = self._arrays.get(name)
        if arr is None:
            try:
                arr = self._npz[name]
            except KeyError:
                raise self._error(f"holds no valid frame (no array {name!r})") from None
            except Exception as exc:  # a damaged member (the sha matched: a writer bug)
                raise self._error(f"cannot be read ({exc.__class__.__name__}: {exc})") from exc
            arr.flags.writeable = False
            self._arrays[name] = arr
        return arr

    def truth(self) -> Frame:
        """The frame without scans."""
        if self._truth is None:
            try:
                self._truth = Frame(sequence=self.sequence, index=self.index, timestamp=float(self.array("timestamp")),
                                    **{name: self.array(name) for name in _FRAME_ARRAYS})
            except (ValueError, TypeError) as exc:
                raise self._error(f"holds no valid frame ({exc})") from exc
        return self._truth

    def scan(self, agent: int, domain: str) -> LidarScan:
        """One agent's scan in one domain (the errors of :meth:`Frame.scan` for a bad agent or domain)."""
        if domain not in self.domains:
            raise KeyError(f"domain {domain!r} not scanned in this frame; available: {list(self.domains)}")
        num_agents = len(self.array("agent_ids"))
        if not 0 <= agent < num_agents:
            raise IndexError(f"agent index {agent} out of range for {num_agents} agents")
        return LidarScan(points=self.array(f"scan.{domain}.{agent}.points"),
                         hit_ids=self.array(f"scan.{domain}.{agent}.hit_ids"))

    def frame(self) -> Frame:
        """The whole frame, every domain's scans decoded."""
        if self._frame is None:
            truth = self.truth()
            scans = {d: tuple(self.scan(a, d) for a in range(truth.num_agents)) for d in self.domains}
            try:
                self._frame = replace(truth, scans=scans)
            except (ValueError, TypeError) as exc:
                raise self._error(f"holds no valid frame ({exc})") from exc
        return self._frame


# -- the index ------------------------------------------------------------------------------------
def _read_index(root: Path) -> tuple[DatasetConfig, tuple[_SequenceRef, ...]]:
    """Load and validate ``root``'s index whole (after recovering from a killed writer if needed)."""
    index_path = root / INDEX_FILE
    real = root.resolve()  # writers work beside the resolved folder
    if real.parent != real:
        _recover_for_read(real)
    try:
        index = json.loads(index_path.read_text())
    except FileNotFoundError:
        raise DatasetFileError(f"dataset index is missing: {index_path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetFileError(f"dataset index is not valid JSON ({exc}): {index_path}") from exc
    known = isinstance(index, dict) and index.get("format") == FORMAT_NAME
    if not known or isinstance(index.get("version"), bool) or index.get("version") not in READABLE_VERSIONS:
        got = (index.get("format"), index.get("version")) if isinstance(index, dict) else (type(index).__name__, None)
        raise DatasetFileError(f"{index_path} is not a {FORMAT_NAME} index of version {READABLE_VERSIONS} "
                               f"(format={got[0]!r}, version={got[1]!r})")
    try:
        config = DatasetConfig.from_json(index["config"])
        sequences = index["sequences"]
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DatasetFileError(f"dataset index is malformed ({exc!r}): {index_path}") from exc
    if not isinstance(sequences, list) or len(sequences) != config.num_sequences:
        raise DatasetFileError(f"{index_path}: sequences must list {config.num_sequences} entries (its config); "
                               f"got {len(sequences) if isinstance(sequences, list) else type(sequences).__name__}")
    checker = _IndexChecker(index_path, root, bound=index["version"] >= 2)
    refs = tuple(checker.sequence(entry, s, config.num_frames) for s, entry in enumerate(sequences))
    return config, refs


def _recover_for_read(root: Path) -> None:
    """Clean up after a killed writer before reading: if one left folders beside ``root`` and no
    writer holds the lock now, run :func:`_recover` (the previous dataset renamed back if the kill
    fell between the renames, orphaned temp copies deleted). With ``root`` missing, wait briefly for
    a live writer that may be between its renames; with ``root`` intact, never wait. Where the
    folder is read-only the leftovers are reported with a warning instead."""
    if fcntl is None or (not _sibling_glob(root, _OLD_TAG) and not _sibling_glob(root, _TMP_TAG)):
        return  # without locks a reader cannot tell a live writer's folders from a dead one's
    intact = (root / INDEX_FILE).exists()
    try:
        with _write_lock(root, wait_s=0.0 if intact else _BUSY_WAIT_S):
            _recover(root)
    except DatasetBusyError:
        if intact:
            return  # a writer is running: its temp folder is not ours to judge
        raise DatasetBusyError(f"dataset index is missing: {root / INDEX_FILE}; another process is writing "
                               f"this dataset (lock {_lock_path(root)} held): retry when it is done") from None
    except OSError as exc:
        leftovers = [p.name for p in (*_sibling_glob(root, _OLD_TAG), *_sibling_glob(root, _TMP_TAG))]
        warnings.warn(f"{root}: leftovers of an interrupted write {leftovers} could not be cleaned up ({exc})",
                      stacklevel=4)


class _IndexChecker:
    """Validates index entries; every error names the index file and the entry (``sequences[s]...``)."""

    def __init__(self, index_path: Path, root: Path, bound: bool) -> None:
        self.index_path = index_path
        self.root = root.resolve()
        self.bound = bound  # v2: entries carry their sequence / frame
        self.seen: dict[Path, str] = {}

    def fail(self, entry: str, problem: str) -> DatasetFileError:
        return DatasetFileError(f"{self.index_path}: index entry {entry} {problem}")

    def sequence(self, entry: Any, s: int, num_frames: int) -> _SequenceRef:
        name = f"sequences[{s}]"
        if not isinstance(entry, dict):
            raise self.fail(name, f"must be an object; got {entry!r:.80}")
        self.integer(entry, name, "index", s)
        seed = entry.get("scenario_seed")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise self.fail(name, f"scenario_seed must be an int; got {seed!r}")
        frames = entry.get("frames")
        if not isinstance(frames, list) or len(frames) != num_frames:
            got = len(frames) if isinstance(frames, list) else repr(frames)[:80]
            raise self.fail(name, f"frames must list {num_frames} files (the config's num_frames); got {got}")
        layout = self.file(entry.get("layout"), f"{name}.layout", s, None)
        files = tuple(self.file(f, f"{name}.frames[{t}]", s, t) for t, f in enumerate(frames))
        return _SequenceRef(seed, layout, files, self.bound)

    def integer(self, entry: dict[str, Any], name: str, key: str, expected: int) -> None:
        value = entry.get(key)
        if isinstance(value, bool) or value != expected:
            raise self.fail(name, f"{key} must be {expected} (its position); got {value!r}")

    def file(self, entry: Any, name: str, sequence: int, frame: int | None) -> _FileRef:
        if not isinstance(entry, dict):
            raise self.fail(name, f"must be an object with file and sha256; got {entry!r:.80}")
        if self.bound:
            self.integer(entry, name, "sequence", sequence)
            if frame is not None:
                self.integer(entry, name, "frame", frame)
        sha = entry.get("sha256")
        if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            raise self.fail(name, f"sha256 must be 64 lowercase hex digits (verification is mandatory); "
                                  f"got {sha!r:.80}")
        path = self.path(entry.get("file"), name)
        if path in self.seen:
            raise self.fail(name, f"file {entry['file']!r} is already the file of entry {self.seen[path]}")
        self.seen[path] = name
        return _FileRef(name, path, sha)

    def path(self, rel: Any, name: str) -> Path:
        """``rel`` as a path inside the dataset folder: relative, no ``..``, resolving inside it."""
        bad = (not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel or rel.startswith("/")
               or any(part in ("", ".", "..") for part in rel.split("/")))
        if not bad:
            resolved = (self.root / rel).resolve()
            bad = resolved == self.root or not resolved.is_relative_to(self.root)
        if bad:
            raise self.fail(name, f"file must be a relative path inside the dataset folder {self.root}; "
                                  f"got {rel!r:.120}")
        return self.root / rel
