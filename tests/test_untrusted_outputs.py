"""Issue 28 (8, output side): our outputs never destroy a user's files.

``export --overwrite`` and ``make-dataset --overwrite`` replace a folder only if everything in it is a
file the folder's record (``hydra_export.json``'s ``files``, the dataset's ``index.json``) lists with
its sha256 (:mod:`hydra_env.core.manifest`), and delete only those; a refused bench run changes nothing
in ``--out`` (nor creates it), and a ``manifest.json`` that is not a bench manifest is one error line.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import warnings
from pathlib import Path

import pytest

pytest.importorskip("pypcd4")
pytest.importorskip("yaml")

from hydra_env.cli import main  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.data.formats import export_opv2v  # noqa: E402
from hydra_env.data.storage import DatasetFileError, DiskDataset, write_dataset  # noqa: E402
from hydra_env.data.synthetic import SyntheticDataset  # noqa: E402

SMALL = DatasetConfig(seed=5, num_sequences=1, num_frames=2, domains=("d0",))
MARKER = "hydra_export.json"


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under ``root`` (symlinks not followed): kind, bytes of regular files, link targets, mtimes."""
    out: dict[str, tuple] = {}
    if not os.path.lexists(root):
        return out
    for folder, dirs, files in os.walk(root):
        for name in sorted(dirs + files):
            path = Path(folder) / name
            st = path.lstat()
            if stat.S_ISREG(st.st_mode):
                body: object = path.read_bytes()
            elif stat.S_ISLNK(st.st_mode):
                body = os.readlink(path)
            else:
                body = stat.S_IFMT(st.st_mode)
            out[str(path.relative_to(root))] = (body, st.st_mtime_ns, st.st_mode)
    return out


def _one_line(err: str, *parts: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for part in parts:
        assert part in lines[0], (part, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def synthetic() -> SyntheticDataset:
    return SyntheticDataset(SMALL)


# -- export --overwrite ---------------------------------------------------------------------------
def _not_ours() -> type[Exception]:
    from hydra_env.core.manifest import NotOursError  # new in issue 28 (B): imported here, so old code fails the test

    return NotOursError


def test_a_forged_marker_and_a_users_file_are_refused_and_kept(synthetic: SyntheticDataset, tmp_path: Path) -> None:
    root = tmp_path / "mine"
    root.mkdir()
    (root / "notes.txt").write_text("keep me")
    sha = hashlib.sha256(b"keep me").hexdigest()
    for forged in ({"tool": "hydra-env", "format": "opv2v", "files": []},
                   {"tool": "hydra-env", "format": "opv2v", "files": [{"path": "notes.txt", "sha256": sha}]}):
        (root / MARKER).write_text(json.dumps(forged))
        with pytest.raises(_not_ours(), match=r"refusing to replace .*mine: (notes\.txt is not a file hydra-env wrote|"
                                              r"hydra_export\.json lists 'notes\.txt')") as exc:
            export_opv2v(synthetic, root, progress=False, overwrite=True)
        assert "\n" not in str(exc.value) and "nothing was deleted" in str(exc.value)
        assert sorted(p.name for p in root.iterdir()) == [MARKER, "notes.txt"]
        assert (root / "notes.txt").read_text() == "keep me"
    assert not list(tmp_path.glob(".mine.*-*")) and not list(tmp_path.glob("mine.kept-*"))


def test_a_marker_of_the_old_format_is_refused_with_advice(synthetic: SyntheticDataset, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    root = export_opv2v(synthetic, tmp_path / "old", progress=False)
    marker = json.loads((root / MARKER).read_text())
    del marker["files"]  # what every export before issue 28 wrote
    (root / MARKER).write_text(json.dumps(marker))
    before = _snapshot(root)
    assert main(["export", "--quiet", "--format", "opv2v", "--sequences", "1", "--frames", "2", "--out", str(root),
                 "--overwrite"]) == 2
    _one_line(capsys.readouterr().err, str(root), "older hydra-env", "lists no files", "delete the folder yourself")
    assert _snapshot(root) == before


def test_a_users_file_in_an_export_is_refused(synthetic: SyntheticDataset, tmp_path: Path) -> None:
    root = export_opv2v(synthetic, tmp_path / "e", progress=False)
    (root / "test" / "seq_0000" / "mine.txt").write_text("keep me")
    before = _snapshot(root)
    with pytest.raises(_not_ours(), match=r"test/seq_0000/mine\.txt is not a file hydra-env wrote"):
        export_opv2v(synthetic, root, progress=False, overwrite=True)
    assert _snapshot(root) == before


def test_a_changed_file_of_an_export_is_refused(synthetic: SyntheticDataset, tmp_path: Path) -> None:
    root = export_opv2v(synthetic, tmp_path / "e", progress=False)
    pcd = sorted(root.rglob("*.pcd"))[0]
    pcd.write_bytes(pcd.read_bytes() + b"my edit")
    before = _snapshot(root)
    with pytest.raises(_not_ours(), match=rf"{pcd.relative_to(root)} was changed since hydra-env wrote it"):
        export_opv2v(synthetic, root, progress=False, overwrite=True)
    assert _snapshot(root) == before


def _listed(root: Path) -> dict[str, str]:
    return {f["path"]: f["sha256"] for f in json.loads((root / MARKER).read_text())["files"]}


def _tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != MARKER}


@pytest.mark.parametrize("fmt", ["opv2v", "dair"])
def test_a_valid_export_lists_its_files_and_is_replaced(tmp_path: Path, fmt: str) -> None:
    args = ["export", "--quiet", "--format", fmt, "--sequences", "1", "--out", str(tmp_path / "e")]
    assert main([*args, "--frames", "3"]) == 0
    root = tmp_path / "e"
    assert _listed(root) == _tree(root) and len(_tree(root)) > 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main([*args, "--frames", "2", "--overwrite"]) == 0  # fewer frames: no stale file left
    assert _listed(root) == _tree(root)
    last = "000004" if fmt == "opv2v" else "000002"  # the third frame's files (OPV2V numbers 20 Hz ticks)
    assert not any(last in p for p in _tree(root))
    assert sorted(p.name for p in tmp_path.iterdir()) == [".e.lock", "e"]


def test_user_files_put_in_while_an_export_runs_are_kept(synthetic: SyntheticDataset, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from hydra_env.data.formats import export as export_module

    root = export_opv2v(synthetic, tmp_path / "e", progress=False)
    real = export_module._write_marker

    def late_user_file(tmp, *args):  # noqa: ANN001, ANN002, ANN202 - after the check, before the swap
        (root / "test" / "late.txt").write_text("keep me")
        return real(tmp, *args)

    monkeypatch.setattr(export_module, "_write_marker", late_user_file)
    with pytest.warns(UserWarning, match=r"did not write \(\['test/late\.txt'\]\); kept in .*e\.kept-"):
        export_opv2v(synthetic, root, progress=False, overwrite=True)
    kept, = tmp_path.glob("e.kept-*")
    assert (kept / "test" / "late.txt").read_text() == "keep me"
    assert sorted(str(p.relative_to(kept)) for p in kept.rglob("*")) == ["test", "test/late.txt"]  # the marker went too


# -- make-dataset --overwrite ---------------------------------------------------------------------
def _make(out: Path, *extra: str) -> list[str]:
    return ["make-dataset", "--out", str(out), "--sequences", "1", "--frames", "2", "--domains", "d0", "--seed", "3",
            "--quiet", *extra]


def test_make_dataset_overwrite_refuses_a_users_file_in_a_dataset(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "ds"
    assert main(_make(root)) == 0
    (root / "seq_0000" / "my_labels.json").write_text("keep me")
    before = _snapshot(root)
    assert main(_make(root, "--overwrite")) == 2
    _one_line(capsys.readouterr().err, str(root), "seq_0000/my_labels.json is not a file hydra-env wrote",
              "not listed in index.json", "nothing was deleted")
    assert _snapshot(root) == before


def test_make_dataset_overwrite_refuses_a_changed_frame_and_a_forged_index(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write_dataset(SyntheticDataset(SMALL), root, progress=False)
    frame = root / "seq_0000" / "frame_0001.npz"
    frame.write_bytes(b"my own frame")
    before = _snapshot(root)
    with pytest.raises(DatasetFileError, match=r"seq_0000/frame_0001\.npz was changed since hydra-env wrote it"):
        write_dataset(SyntheticDataset(SMALL), root, progress=False, overwrite=True)
    assert _snapshot(root) == before
    mine = tmp_path / "mine"  # a folder of someone else's, shaped as a dataset, with a forged index
    (mine / "seq_0000").mkdir(parents=True)
    (mine / "seq_0000" / "frame_0000.npz").write_bytes(b"my data")
    (mine / "index.json").write_text(json.dumps({"sequences": [{"layout": {"file": "seq_0000/layout.npz",
                                                                           "sha256": "0" * 64}, "frames": []}]}))
    before = _snapshot(mine)
    with pytest.raises(_not_ours(), match=r"seq_0000/frame_0000\.npz is not a file hydra-env wrote"):
        write_dataset(SyntheticDataset(SMALL), mine, progress=False, overwrite=True)
    assert _snapshot(mine) == before


def test_a_valid_dataset_is_replaced_as_before(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    write_dataset(SyntheticDataset(DatasetConfig(seed=1, num_sequences=2, num_frames=3, domains=("d0",))), root,
                  progress=False)
    write_dataset(SyntheticDataset(SMALL), root, progress=False, overwrite=True)
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == [
        "index.json", "seq_0000", "seq_0000/frame_0000.npz", "seq_0000/frame_0001.npz", "seq_0000/layout.npz"]
    assert DiskDataset(root).config == SMALL
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ds.lock", "ds"]


def test_a_killed_writers_superseded_copy_keeps_a_users_file(tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "ds"
    write_dataset(SyntheticDataset(SMALL), root, progress=False)
    old = tmp_path / f".ds.old-{os.getpid()}-0123456789ab"  # as a writer killed after its swap leaves it
    shutil.copytree(root, old)
    (old / "seq_0000" / "mine.txt").write_text("keep me")
    with pytest.warns(UserWarning, match=r"seq_0000/mine\.txt.*kept in .*ds\.kept-"):
        DiskDataset(root)  # opening cleans up after the killed writer
    assert not old.exists()
    kept, = tmp_path.glob("ds.kept-*")
    assert sorted(str(p.relative_to(kept)) for p in kept.rglob("*")) == ["seq_0000", "seq_0000/mine.txt"]


# -- a refused bench run changes nothing ----------------------------------------------------------
BENCH = ["bench", "--quiet", "--preset", "latent", "--policies", "late", "--noise", "0", "--worlds", "1", "--seeds",
         "1", "--frames", "2", "--workers", "1", "--bootstrap", "20"]


def _manifest(out: Path) -> None:
    """``out`` as an earlier run leaves it (a bench manifest, a job file and a report)."""
    from hydra_env.bench.store import MANIFEST_SCHEMA

    (out / "jobs").mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps({"schema": MANIFEST_SCHEMA, "jobs": []}))
    (out / "jobs" / ("a" * 24 + ".json")).write_text("{}")
    (out / "report.md").write_text("an earlier report")


REFUSED = {
    "bad policy string": (["--policies", "late(tau=True)"], None, "late"),
    "unknown policy": (["--policies", "nobody"], None, "nobody"),
    "bad sweep": (["--sweep", "{tmp}/sweep.toml"], None, "allow_modules"),
    "bad option": (["--data", "{tmp}/nowhere"], None, "nowhere"),
    "another sweep's out, bad policy": (["--policies", "late(tau=True)"], _manifest, "late"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_refused_bench_run_leaves_out_untouched(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    extra, prepare, expected = REFUSED[case]
    (tmp_path / "sweep.toml").write_text('presets = ["latent"]\npolicies = ["late"]\nallow_modules = ["os"]\n')
    out = tmp_path / "out"
    if prepare:
        prepare(out)
    before = _snapshot(tmp_path)
    assert main([*BENCH, *[a.format(tmp=tmp_path) for a in extra], "--out", str(out)]) == 2
    _one_line(capsys.readouterr().err, expected)
    assert _snapshot(tmp_path) == before  # --out not created, nothing beside it (no lock file) either


def _fifo(path: Path) -> None:
    os.mkfifo(path)


def _dev_zero(path: Path) -> None:
    path.symlink_to("/dev/zero")


def _directory(path: Path) -> None:
    path.mkdir()
    (path / "keep.txt").write_text("mine")


def _someone_elses(path: Path) -> None:
    path.write_text(json.dumps({"name": "my web app", "version": 1}))


NOT_A_MANIFEST = {
    "a directory": (_directory, "manifest.json is a directory, not the regular file a bench manifest is"),
    "a FIFO": (_fifo, "manifest.json is a FIFO, not the regular file"),
    "a symlink to /dev/zero": (_dev_zero, "manifest.json is a symlink, not the regular file"),
    "someone else's manifest.json": (_someone_elses, "manifest.json is not a bench manifest hydra-env wrote"),
}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", sorted(NOT_A_MANIFEST))
def test_a_manifest_that_is_not_a_bench_manifest_is_one_error_line(case: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    make, expected = NOT_A_MANIFEST[case]
    out = tmp_path / "out"
    out.mkdir()
    make(out / "manifest.json")
    before = _snapshot(tmp_path)
    assert main([*BENCH, "--out", str(out)]) == 2
    _one_line(capsys.readouterr().err, str(out / "manifest.json"), expected, "refusing to run")
    assert _snapshot(tmp_path) == before


def _jobs_file(out: Path) -> None:
    out.mkdir()
    (out / "jobs").write_text("my jobs list")


def _out_file(out: Path) -> None:
    out.write_text("a file of mine")


def _users_report(out: Path) -> None:
    out.mkdir()
    (out / "report.md").write_text("my own report")


def _results_fifo(out: Path) -> None:
    _manifest(out)
    os.mkfifo(out / "results.json")


def _jobs_outside(out: Path) -> None:
    elsewhere = out.parent / "elsewhere"
    elsewhere.mkdir()
    out.mkdir()
    (out / "jobs").symlink_to(elsewhere)


BAD_OUT = {
    "jobs/ is a file": (_jobs_file, "out/jobs is a regular file, not the folder of job files"),
    "--out is a file": (_out_file, "out is a regular file, not a folder"),
    "a user's report.md, no manifest": (_users_report, "out/report.md is in a folder with no manifest.json"),
    "results.json is a FIFO": (_results_fifo, "out/results.json is a FIFO: a bench run writes results.json as a "
                                              "regular file"),
    "jobs/ leads outside": (_jobs_outside, "out/jobs is a symlink to"),
}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", sorted(BAD_OUT))
def test_an_out_folder_a_run_must_not_write_is_refused_untouched(case: str, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    prepare, expected = BAD_OUT[case]
    out = tmp_path / "out"
    prepare(out)
    before = _snapshot(tmp_path)
    assert main([*BENCH, "--out", str(out)]) == 2
    _one_line(capsys.readouterr().err, expected, "refusing to run")
    assert _snapshot(tmp_path) == before  # also: no lock file beside --out


def test_the_out_files_list_names_every_file_a_run_writes(tmp_path: Path) -> None:
    from hydra_env.bench.report import write_outputs
    from hydra_env.bench.store import MANIFEST_FILE, OUT_FILES

    assert main([*BENCH, "--out", str(tmp_path / "out")]) == 0
    written = {p.name for p in (tmp_path / "out").iterdir()} - {MANIFEST_FILE, "jobs"}
    assert written <= set(OUT_FILES)
    assert callable(write_outputs)
    assert main([*BENCH, "--out", str(tmp_path / "out")]) == 0  # an earlier run's --out is written again
