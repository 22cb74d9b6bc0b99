"""Atomic folder writes: the write lock, the temp and superseded folders beside a dataset, and
recovery after a killed writer.

A writer holds ``.DIR.lock`` (``fcntl.flock``), so a second writer of the same folder fails at
once with :class:`DatasetBusyError` instead of interleaving files. Its work goes to
``.DIR.tmp-<id>`` and the dataset it replaces to ``.DIR.old-<id>`` (``hydra_env.data.storage.writer``);
the next write or read of ``DIR`` finds the leftovers of a killed writer (a ``.tmp`` folder is always
incomplete and deleted; an ``.old`` folder is deleted if ``DIR`` exists and renamed back to ``DIR``
if the kill fell between the two renames).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hydra_env.data.storage.errors import DatasetBusyError, DatasetFileError
from hydra_env.data.storage.index import INDEX_FILE

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: writes are not locked (documented)
    fcntl = None  # type: ignore[assignment]

__all__ = ["OLD_TAG", "TMP_TAG", "fsync_dir", "lock_path", "new_sibling", "recover", "recover_for_read", "sibling_glob",
           "write_lock", "write_synced"]

TMP_TAG, OLD_TAG = ".tmp-", ".old-"
_BUSY_WAIT_S = 5.0  # how long a reader waits for a writer that is between its two renames


def write_synced(path: Path, data: bytes) -> None:
    """Write ``data`` to a new file and fsync it (it lives in a private temp folder: no rename needed)."""
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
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


def sibling_glob(root: Path, tag: str) -> list[Path]:
    """Leftover ``.<name><tag><pid>-<random>`` folders beside ``root`` (sorted by name; the exact
    pattern, so the temp folders of a neighbour named e.g. ``<name>.old-x`` are not taken for ours)."""
    pattern = re.compile(re.escape(f".{root.name}{tag}") + r"\d+-[0-9a-f]{12}")
    try:
        return sorted(p for p in root.parent.iterdir() if pattern.fullmatch(p.name))
    except FileNotFoundError:
        return []


def new_sibling(root: Path, tag: str, create: bool) -> Path:
    """A fresh unique ``.<name><tag><pid>-<random>`` path beside ``root``, created as a folder if asked
    (``os.mkdir`` fails rather than reuse a name; the default mode honours the umask)."""
    path = root.parent / f".{root.name}{tag}{os.getpid()}-{secrets.token_hex(6)}"
    if create:
        path.mkdir()
    return path


def lock_path(root: Path) -> Path:
    return root.parent / f".{root.name}.lock"


@contextmanager
def write_lock(root: Path, wait_s: float = 0.0) -> Iterator[None]:
    """Hold the exclusive ``flock`` of ``.<name>.lock`` beside ``root`` (released on exit or when the
    process dies); raise :class:`DatasetBusyError` if another process still holds it after ``wait_s``.
    The lock file itself is never deleted: removing it would let two processes lock different inodes."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    path = lock_path(root)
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


def recover(root: Path) -> None:
    """Clean up after a writer that was killed (call with the lock held, so no writer is running).

    ``.tmp`` folders are never complete-and-promoted, so they go. An ``.old`` folder is the previous
    dataset: deleted if ``root`` exists (the kill came after the swap), renamed back to ``root`` if
    the kill fell between the two renames (``root`` missing)."""
    for tmp in sibling_glob(root, TMP_TAG):
        shutil.rmtree(tmp, ignore_errors=True)
    olds = sibling_glob(root, OLD_TAG)
    if olds and (not os.path.lexists(root) or (root.is_dir() and not any(root.iterdir()))):
        if len(olds) > 1:
            raise DatasetFileError(f"{len(olds)} superseded copies of {root} are left ({[p.name for p in olds]}); "
                                   f"rename the one to keep to {root} and delete the others")
        os.rename(olds.pop(), root)
    for old in olds:
        shutil.rmtree(old, ignore_errors=True)
    fsync_dir(root.parent)


def recover_for_read(root: Path) -> None:
    """Clean up after a killed writer before reading: if one left folders beside ``root`` and no
    writer holds the lock now, run :func:`recover` (the previous dataset renamed back if the kill
    fell between the renames, orphaned temp copies deleted). With ``root`` missing, wait briefly for
    a live writer that may be between its renames; with ``root`` intact, never wait. Where the
    folder is read-only the leftovers are reported with a warning instead."""
    if fcntl is None or (not sibling_glob(root, OLD_TAG) and not sibling_glob(root, TMP_TAG)):
        return  # without locks a reader cannot tell a live writer's folders from a dead one's
    intact = (root / INDEX_FILE).exists()
    try:
        with write_lock(root, wait_s=0.0 if intact else _BUSY_WAIT_S):
            recover(root)
    except DatasetBusyError:
        if intact:
            return  # a writer is running: its temp folder is not ours to judge
        raise DatasetBusyError(f"dataset index is missing: {root / INDEX_FILE}; another process is writing "
                               f"this dataset (lock {lock_path(root)} held): retry when it is done") from None
    except OSError as exc:
        leftovers = [p.name for p in (*sibling_glob(root, OLD_TAG), *sibling_glob(root, TMP_TAG))]
        warnings.warn(f"{root}: leftovers of an interrupted write {leftovers} could not be cleaned up ({exc})",
                      stacklevel=4)
