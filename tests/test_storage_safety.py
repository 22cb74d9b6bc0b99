"""Dataset storage safety (issue 13, item 4): all-or-nothing writes, locking, index integrity, read cache.

Writers run in subprocesses that a hook (``storage.writer._checkpoint``) pauses or kills with SIGKILL at
a chosen step of the write; datasets are tiny (16-beam d2 scans, 1-2 sequences x 2-3 frames).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from hydra_env.data import DatasetConfig, DatasetFileError, DiskDataset, SyntheticDataset, storage, write_dataset
from hydra_env.data.storage import DatasetBusyError, frame_to_arrays

A = DatasetConfig(seed=3, num_sequences=1, num_frames=2, domains=("d2",))
B = DatasetConfig(seed=4, num_sequences=2, num_frames=3, domains=("d2",))

WRITER = r"""
import json, os, signal, sys, time
from pathlib import Path
from hydra_env.data import DatasetConfig, SyntheticDataset, storage

spec = json.loads(sys.argv[1])

def hook(point):
    if point == spec.get("kill_at"):
        os.kill(os.getpid(), signal.SIGKILL)
    if point == spec.get("pause_at"):
        Path(spec["paused"]).touch()
        deadline = time.monotonic() + 60
        while not Path(spec["release"]).exists() and time.monotonic() < deadline:
            time.sleep(0.02)

storage.writer._checkpoint = hook
config = DatasetConfig(seed=spec["seed"], num_sequences=spec["sequences"], num_frames=spec["frames"], domains=("d2",))
try:
    storage.write_dataset(SyntheticDataset(config), spec["out"], progress=False, overwrite=spec["overwrite"])
except storage.DatasetFileError as exc:
    print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
    sys.exit(3)
"""


def start_writer(out: Path, config: DatasetConfig, overwrite: bool = True, **hooks: str) -> subprocess.Popen:
    """A subprocess writing ``config`` to ``out``; ``kill_at`` / ``pause_at`` (+ ``paused``, ``release``
    file paths) name a checkpoint of the write."""
    spec = {"out": str(out), "seed": config.seed, "sequences": config.num_sequences, "frames": config.num_frames,
            "overwrite": overwrite, **hooks}
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-c", WRITER, json.dumps(spec)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Wait until ``path`` exists (the writer reached its pause point)."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"writer exited early ({proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("writer never reached its pause point")
        time.sleep(0.02)


def digest(frame) -> str:  # noqa: ANN001
    h = hashlib.sha256()
    for key, arr in sorted(frame_to_arrays(frame).items()):
        h.update(key.encode() + np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def assert_complete(root: Path, config: DatasetConfig) -> None:
    """``root`` is the whole dataset of ``config``: every file verifies and equals the generator's frames,
    no file is there that the index does not list, and no leftovers of a write sit beside it."""
    disk = DiskDataset(root)
    assert disk.config == config
    gen = SyntheticDataset(config)
    for s in range(config.num_sequences):
        disk.layout(s)
        for t in range(config.num_frames):
            assert digest(disk.frame(s, t)) == digest(gen.frame(s, t)), (s, t)
    index = json.loads((root / "index.json").read_text())
    listed = {"index.json"} | {e["layout"]["file"] for e in index["sequences"]} | {
        f["file"] for e in index["sequences"] for f in e["frames"]}
    on_disk = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    assert on_disk == listed
    assert leftovers(root) == []


def leftovers(root: Path) -> list[str]:
    return sorted(p.name for p in root.parent.iterdir() if p.name.startswith(f".{root.name}.") and p.is_dir())


@pytest.fixture()
def written_a(tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    write_dataset(SyntheticDataset(A), root, progress=False)
    return root


def edit_index(root: Path, edit) -> None:  # noqa: ANN001
    index = json.loads((root / "index.json").read_text())
    edit(index)
    (root / "index.json").write_text(json.dumps(index))


# -- concurrency ----------------------------------------------------------------------------------
def test_second_writer_fails_clearly_while_the_first_holds_the_lock(tmp_path: Path):
    root = tmp_path / "ds"
    paused, release = tmp_path / "paused", tmp_path / "release"
    first = start_writer(root, B, pause_at="frame:2", paused=str(paused), release=str(release))
    wait_for(paused, first)
    with pytest.raises(DatasetBusyError, match=r"another process \(pid \d+\) is writing .*lock"):
        write_dataset(SyntheticDataset(A), root, progress=False, overwrite=True)
    second = start_writer(root, A)
    assert second.wait(60) == 3 and "DatasetBusyError" in second.stderr.read()
    release.touch()
    assert first.wait(60) == 0, first.stderr.read()
    assert_complete(root, B)


@pytest.mark.parametrize("configs", [(A, B), (A, A)], ids=["different", "identical"])
def test_concurrent_writers_end_with_one_complete_dataset(tmp_path: Path, configs):  # noqa: ANN001
    root = tmp_path / "ds"
    procs = [start_writer(root, c) for c in configs]
    codes = [p.wait(120) for p in procs]
    errors = [p.stderr.read() for p in procs]
    for code, err in zip(codes, errors):
        assert code == 0 or (code == 3 and "DatasetBusyError" in err), err  # success or the clear error
    assert 0 in codes
    final = DiskDataset(root).config
    assert final in configs
    assert_complete(root, final)


# -- kill -9 at every point of a write -----------------------------------------------------------
@pytest.mark.parametrize("point", ["frame:1", "frame:4", "written", "aside", "swapped"])
def test_kill_during_overwrite_leaves_old_or_new_complete(written_a: Path, point: str):
    proc = start_writer(written_a, B, kill_at=point)
    assert proc.wait(60) == -signal.SIGKILL, proc.stderr.read()
    if point in ("frame:1", "frame:4", "written", "aside"):
        assert leftovers(written_a)  # the killed writer left its temp (and aside) folders
    expected = B if point == "swapped" else A
    assert_complete(written_a, expected)  # reading recovers: old renamed back / leftovers deleted
    write_dataset(SyntheticDataset(B), written_a, progress=False, overwrite=True)  # and writing works again
    assert_complete(written_a, B)


@pytest.mark.parametrize("point", ["frame:1", "written"])
def test_kill_during_first_write_leaves_no_dataset(tmp_path: Path, point: str):
    root = tmp_path / "fresh"
    proc = start_writer(root, A, kill_at=point)
    assert proc.wait(60) == -signal.SIGKILL
    assert not root.exists()
    with pytest.raises(DatasetFileError, match="index is missing"):
        DiskDataset(root)
    assert leftovers(root) == []  # the reader cleaned the orphaned temp folder
    write_dataset(SyntheticDataset(A), root, progress=False)
    assert_complete(root, A)


def test_reader_between_the_renames_waits_then_reports_busy(written_a: Path, monkeypatch: pytest.MonkeyPatch):
    paused, release = written_a.parent / "paused", written_a.parent / "release"
    proc = start_writer(written_a, B, pause_at="aside", paused=str(paused), release=str(release))
    wait_for(paused, proc)
    monkeypatch.setattr(storage.atomic, "_BUSY_WAIT_S", 0.2)
    with pytest.raises(DatasetBusyError, match="another process is writing"):
        DiskDataset(written_a)
    release.touch()
    assert proc.wait(60) == 0
    assert_complete(written_a, B)


# -- overwrite ------------------------------------------------------------------------------------
def test_overwrite_replaces_the_whole_dataset_or_refuses(written_a: Path):
    write_dataset(SyntheticDataset(B), written_a, progress=False, overwrite=True)
    assert_complete(written_a, B)
    with pytest.raises(DatasetFileError, match="already holds a dataset.*overwrite=True"):
        write_dataset(SyntheticDataset(A), written_a, progress=False)
    write_dataset(SyntheticDataset(A), written_a, progress=False, overwrite=True)  # smaller over larger
    assert_complete(written_a, A)  # no stale seq_0001 or frame_0002 left


def test_foreign_folders_are_never_replaced(tmp_path: Path):
    root = tmp_path / "mine"
    root.mkdir()
    (root / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetFileError, match=r"not part of a hydra-env dataset \(\['notes.txt'\]\)"):
        write_dataset(SyntheticDataset(A), root, progress=False, overwrite=True)
    assert (root / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty"
    empty.mkdir()
    write_dataset(SyntheticDataset(A), empty, progress=False)  # an empty folder is fine
    assert_complete(empty, A)


def test_cli_refuses_an_existing_dataset_without_overwrite(written_a: Path, capsys: pytest.CaptureFixture[str]):
    from hydra_env.cli import main

    args = ["make-dataset", "--out", str(written_a), "--sequences", "1", "--frames", "2", "--domains", "d2",
            "--seed", "3", "--quiet"]
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite"]) == 0
    assert_complete(written_a, A)


# -- the index ------------------------------------------------------------------------------------
def test_swapped_entries_are_refused(tmp_path: Path):
    root = tmp_path / "ds"
    write_dataset(SyntheticDataset(B), root, progress=False)

    def swap_whole(index):  # noqa: ANN001, ANN202
        f = index["sequences"][0]["frames"]
        f[0], f[1] = f[1], f[0]

    def swap_files(index):  # noqa: ANN001, ANN202
        f = index["sequences"][0]["frames"]
        for key in ("file", "sha256"):
            f[0][key], f[1][key] = f[1][key], f[0][key]

    def swap_layouts(index):  # noqa: ANN001, ANN202
        s = index["sequences"]
        for key in ("file", "sha256"):
            s[0]["layout"][key], s[1]["layout"][key] = s[1]["layout"][key], s[0]["layout"][key]

    original = (root / "index.json").read_text()
    edit_index(root, swap_whole)
    with pytest.raises(DatasetFileError, match=r"sequences\[0\].frames\[0\] frame must be 0 .*got 1"):
        DiskDataset(root)
    (root / "index.json").write_text(original)
    edit_index(root, swap_files)
    disk = DiskDataset(root)
    with pytest.raises(DatasetFileError, match=r"holds frame 0/1 but index entry sequences\[0\].frames\[0\]"):
        disk.frame(0, 0)
    (root / "index.json").write_text(original)
    edit_index(root, swap_layouts)
    with pytest.raises(DatasetFileError, match=r"layout of sequence 1 but index entry sequences\[0\].layout"):
        DiskDataset(root).layout(0)


def test_version_1_index_still_reads_and_catches_swaps(written_a: Path):
    def to_v1(index):  # noqa: ANN001, ANN202
        index["version"] = 1
        for seq in index["sequences"]:
            seq["layout"].pop("sequence")
            for f in seq["frames"]:
                del f["sequence"], f["frame"]

    edit_index(written_a, to_v1)
    assert_complete(written_a, A)
    edit_index(written_a, lambda index: index["sequences"][0]["frames"].reverse())
    with pytest.raises(DatasetFileError, match=r"holds frame 0/1 but index entry sequences\[0\].frames\[0\]"):
        DiskDataset(written_a).frame(0, 0)


@pytest.mark.parametrize("sha", [None, "", "abc", 123, "G" * 64, "A" * 64])
def test_sha256_is_mandatory(written_a: Path, sha):  # noqa: ANN001
    edit_index(written_a, lambda index: index["sequences"][0]["frames"][1].update(sha256=sha))
    with pytest.raises(DatasetFileError, match=r"entry sequences\[0\].frames\[1\] sha256 must be 64 .*mandatory"):
        DiskDataset(written_a)
    edit_index(written_a, lambda index: index["sequences"][0]["layout"].pop("sha256"))
    with pytest.raises(DatasetFileError, match=r"entry sequences\[0\].layout sha256"):
        DiskDataset(written_a)


@pytest.mark.parametrize("file", ["../../x", "/etc/passwd", "seq_0000/../../ds2/x.npz", "seq_0000/./frame_0001.npz",
                                  "", None, "seq_0000\\frame_0001.npz", ".", "escape/frame.npz"])
def test_paths_are_confined_to_the_dataset_folder(written_a: Path, file):  # noqa: ANN001
    outside = written_a.parent / "outside.npz"
    outside.write_bytes((written_a / "seq_0000" / "frame_0001.npz").read_bytes())
    (written_a / "escape").symlink_to(written_a.parent)  # a symlink inside that leads out
    (written_a.parent / "frame.npz").write_bytes(outside.read_bytes())
    edit_index(written_a, lambda index: index["sequences"][0]["frames"][1].update(file=file))
    with pytest.raises(DatasetFileError, match=r"entry sequences\[0\].frames\[1\] file must be a relative path inside"):
        DiskDataset(written_a)


def test_one_file_cannot_serve_two_entries(written_a: Path):
    edit_index(written_a, lambda index: index["sequences"][0]["frames"][1].update(
        file=index["sequences"][0]["frames"][0]["file"], sha256=index["sequences"][0]["frames"][0]["sha256"]))
    with pytest.raises(DatasetFileError, match=r"frames\[1\] file .* is already the file of entry sequences\[0\]"):
        DiskDataset(written_a)


# -- the read cache -------------------------------------------------------------------------------
@pytest.fixture()
def hash_counter(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    real = storage.reader.file_sha256

    def counted(data: bytes) -> str:
        calls[0] += 1
        return real(data)

    monkeypatch.setattr(storage.reader, "file_sha256", counted)
    return calls


def test_each_file_is_hashed_once(written_a: Path, hash_counter: list[int]):
    for cache_frames in (0, 4):  # with no decoded frames kept, every read re-reads but does not re-hash
        hash_counter[0] = 0
        disk = DiskDataset(written_a, cache_frames=cache_frames)
        for _ in range(5):
            for t in range(2):
                disk.frame(0, t)
                disk.truth(0, t)
                disk.scan(0, t, 1, "d2")
            disk.layout(0)
        assert hash_counter[0] == 3  # two frames and one layout, once each


def test_decoded_frames_are_cached_and_read_only(written_a: Path, monkeypatch: pytest.MonkeyPatch):
    reads = [0]
    real = storage.reader._read_file
    monkeypatch.setattr(storage.reader, "_read_file", lambda p: (reads.__setitem__(0, reads[0] + 1), real(p))[1])
    disk = DiskDataset(written_a)
    for _ in range(3):
        for a in range(disk.frame(0, 0).num_agents):
            disk.scan(0, 0, a, "d2")
    assert reads[0] == 1
    with pytest.raises(ValueError, match="read-only"):
        disk.frame(0, 0).scan(0, "d2").points[0, 0] = 1.0  # a caller cannot corrupt the cached frame
    with pytest.raises(ValueError, match="cache_frames"):
        DiskDataset(written_a, cache_frames=-1)


@pytest.mark.parametrize("cache_frames", [0, 4])
def test_a_file_tampered_after_verification_is_detected(written_a: Path, cache_frames: int):
    disk = DiskDataset(written_a, cache_frames=cache_frames)
    disk.frame(0, 1)  # verified (and, with a cache, kept decoded)
    path = written_a / "seq_0000" / "frame_0001.npz"
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))  # same size, new mtime
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    with pytest.raises(DatasetFileError, match=r"sha256 mismatch with index entry sequences\[0\].frames\[1\]"):
        disk.frame(0, 1)
    path.unlink()
    with pytest.raises(DatasetFileError, match=r"missing.*frame_0001.npz \(index entry sequences\[0\].frames\[1\]\)"):
        disk.frame(0, 1)


def test_env_reads_a_disk_dataset_like_the_generator(tmp_path: Path):
    import hydra_env

    config = DatasetConfig(seed=3, num_sequences=1, num_frames=1, domains=("d0", "d1", "d2"))
    write_dataset(SyntheticDataset(config), tmp_path / "ds", progress=False)
    rewards = []
    for source in (None, DiskDataset(tmp_path / "ds")):
        env = hydra_env.parallel_env("latent", dataset=config, source=source)
        env.reset(seed=0)
        got = []
        while env.agents:
            _, rew, *_ = env.step({a: np.array([0, 0]) if a == "ego" else 2 for a in env.agents})
            got.append(rew["ego"])
        rewards.append(got)
    assert rewards[0] == rewards[1]


def test_a_mount_point_is_refused_and_a_dataset_pickles(written_a: Path, monkeypatch: pytest.MonkeyPatch):
    import pickle

    disk = DiskDataset(written_a)
    disk.frame(0, 1)
    clone = pickle.loads(pickle.dumps(disk))  # the frame cache stays behind, the rest travels
    assert digest(clone.frame(0, 1)) == digest(disk.frame(0, 1))
    monkeypatch.setattr(os.path, "ismount", lambda p: Path(p) == written_a)
    with pytest.raises(DatasetFileError, match="is a mount point"):
        write_dataset(SyntheticDataset(A), written_a, progress=False, overwrite=True)
