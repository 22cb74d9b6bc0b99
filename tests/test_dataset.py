"""SyntheticDataset: determinism (also across processes), disk round trip, file errors, CLI."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_in_fresh_process

from hydra_env.data import DatasetConfig, DatasetFileError, DiskDataset, Frame, SyntheticDataset, write_dataset
from hydra_env.data.storage import frame_to_arrays

SMALL = DatasetConfig(seed=3, num_sequences=2, num_frames=3, domains=("d0", "d2"))


def frame_digest(frame: Frame) -> str:
    """sha256 over every array of a frame, in a fixed key order."""
    h = hashlib.sha256()
    for key, arr in sorted(frame_to_arrays(frame).items()):
        h.update(key.encode())
        h.update(str(arr.dtype).encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def assert_frames_equal(a: Frame, b: Frame) -> None:
    """Every field and every scan equal, dtypes included."""
    assert (a.sequence, a.index, a.timestamp, a.domains) == (b.sequence, b.index, b.timestamp, b.domains)
    for name in ("object_ids", "object_labels", "object_boxes", "clutter_ids", "clutter_boxes", "agent_ids",
                 "agent_types", "agent_poses", "agent_sensor_heights"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    for d in a.domains:
        for ag in range(a.num_agents):
            for field in ("points", "hit_ids"):
                x, y = getattr(a.scan(ag, d), field), getattr(b.scan(ag, d), field)
                assert x.dtype == y.dtype, (d, ag, field)
                np.testing.assert_array_equal(x, y, err_msg=f"{d} {ag} {field}")


@pytest.fixture(scope="module")
def dataset() -> SyntheticDataset:
    return SyntheticDataset(SMALL)


@pytest.fixture(scope="module")
def disk_root(tmp_path_factory: pytest.TempPathFactory, dataset: SyntheticDataset) -> Path:
    root = tmp_path_factory.mktemp("ds")
    write_dataset(dataset, root, progress=False)
    return root


def test_frame_contents(dataset: SyntheticDataset):
    f = dataset.frame(0, 1)
    assert f.sequence == 0 and f.index == 1 and f.timestamp == pytest.approx(0.1)
    assert f.object_boxes.shape == (f.num_objects, 7) and f.object_boxes.dtype == np.float64
    assert set(np.unique(f.object_labels)) <= {0, 1, 2}
    assert f.agent_types[0] == "cav"  # the ego is a connected vehicle
    assert f.domains == ("d0", "d2")
    for domain in f.domains:
        for a in range(f.num_agents):
            scan = f.scan(a, domain)
            assert scan.points.dtype == np.float32 and scan.points.shape[1] == 4
            assert len(scan.hit_ids) == len(scan.points) > 100
    # the sparse domain has fewer returns than the 32-beam one for the ego
    assert f.scan(0, "d2").points.shape[0] < f.scan(0, "d0").points.shape[0]
    # ground returns of the ego lie about one sensor height below it
    ground = f.scan(0, "d0").points[f.scan(0, "d0").hit_ids == -1]
    assert np.median(ground[:, 2]) == pytest.approx(-f.agent_sensor_heights[0], abs=0.1)


def test_world_points_land_on_the_objects_they_hit(dataset: SyntheticDataset):
    from hydra_env.geometry import transform_boxes, se2_inverse

    f = dataset.frame(1, 2)
    pts = f.world_points(0, "d0")
    hit = f.scan(0, "d0").hit_ids
    obj = np.flatnonzero(np.isin(f.object_ids, hit))
    assert obj.size > 5
    for k in obj[:10]:
        box = f.object_boxes[k]
        local = transform_boxes(box[None], se2_inverse(np.array([box[0], box[1], box[6]])))[0]
        p = pts[hit == f.object_ids[k]]
        c, s = np.cos(-box[6]), np.sin(-box[6])
        dx, dy = p[:, 0] - box[0], p[:, 1] - box[1]
        u, v = c * dx - s * dy, s * dx + c * dy
        assert np.all(np.abs(u) <= local[3] / 2 + 0.3) and np.all(np.abs(v) <= local[4] / 2 + 0.3)
        assert np.all(np.abs(p[:, 2] - box[2]) <= box[5] / 2 + 0.3)


def test_point_counts_match_hit_ids(dataset: SyntheticDataset):
    f = dataset.frame(0, 0)
    counts = f.object_point_counts([0, 1], "d0")
    ids = np.concatenate([f.scan(0, "d0").hit_ids, f.scan(1, "d0").hit_ids])
    expected = np.array([(ids == i).sum() for i in f.object_ids])
    np.testing.assert_array_equal(counts, expected)
    mixed = f.object_point_counts([0, 1], {0: "d0", 1: "d2"})
    ids2 = np.concatenate([f.scan(0, "d0").hit_ids, f.scan(1, "d2").hit_ids])
    np.testing.assert_array_equal(mixed, [(ids2 == i).sum() for i in f.object_ids])


def test_deterministic_and_order_independent():
    a = SyntheticDataset(SMALL)
    b = SyntheticDataset(SMALL)
    late_first = b.frame(1, 2)  # access order must not matter
    assert_frames_equal(a.frame(1, 2), late_first)
    assert_frames_equal(a.frame(0, 0), b.frame(0, 0))
    # a domain's scans do not depend on which other domains are generated
    only_d2 = SyntheticDataset(SMALL, domains=("d2",)).frame(1, 2)
    for ag in range(only_d2.num_agents):
        np.testing.assert_array_equal(only_d2.scan(ag, "d2").points, late_first.scan(ag, "d2").points)
    other = SyntheticDataset(SMALL, seed=4).frame(1, 2)
    assert frame_digest(other) != frame_digest(late_first)


def test_identical_across_processes(dataset: SyntheticDataset):
    code = ("from tests.test_dataset import SMALL, frame_digest;"
            "from hydra_env.data import SyntheticDataset;"
            "print(frame_digest(SyntheticDataset(SMALL).frame(1, 1)))")
    assert run_in_fresh_process(code, "123") == frame_digest(dataset.frame(1, 1))


def test_disk_round_trip_is_identical(dataset: SyntheticDataset, disk_root: Path):
    disk = DiskDataset(disk_root)
    assert disk.config == dataset.config
    assert (disk.num_sequences, disk.num_frames) == (2, 3)
    for s in range(2):
        for t in range(3):
            assert_frames_equal(disk.frame(s, t), dataset.frame(s, t))
    lay = disk.layout(1)
    assert type(lay) is type(dataset.layout(1))
    index = json.loads((disk_root / "index.json").read_text())
    assert index["format"] == "hydra-env-synthetic" and len(index["sequences"][0]["frames"]) == 3


def test_corrupt_and_missing_files_name_the_file(dataset: SyntheticDataset, tmp_path: Path):
    write_dataset(SyntheticDataset(SMALL, num_sequences=1, num_frames=2), tmp_path, progress=False)
    target = tmp_path / "seq_0000" / "frame_0001.npz"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    disk = DiskDataset(tmp_path)
    disk.frame(0, 0)  # untouched frames still load
    with pytest.raises(DatasetFileError, match="frame_0001.npz"):
        disk.frame(0, 1)
    (tmp_path / "seq_0000" / "frame_0000.npz").unlink()
    with pytest.raises(DatasetFileError, match="missing.*frame_0000.npz"):
        disk.frame(0, 0)
    with pytest.raises(DatasetFileError, match="index.json"):
        DiskDataset(tmp_path / "nowhere")
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(DatasetFileError, match="index.json"):
        DiskDataset(tmp_path)


def test_config_validation():
    with pytest.raises(ValueError, match="num_frames"):
        DatasetConfig(num_frames=0)
    with pytest.raises((KeyError, ValueError), match="d9"):
        DatasetConfig(domains=("d9",))
    with pytest.raises(ValueError, match="domains"):
        DatasetConfig(domains=("d0", "d0"))
    with pytest.raises(IndexError, match="sequence 5"):
        SyntheticDataset(SMALL).frame(5, 0)
    assert DatasetConfig.from_json(json.loads(json.dumps(SMALL.to_json()))) == SMALL


def test_cli_make_dataset_and_show_frame(tmp_path: Path):
    from hydra_env.cli import main

    out = tmp_path / "data"
    assert main(["make-dataset", "--out", str(out), "--sequences", "1", "--frames", "2", "--quiet"]) == 0
    png = tmp_path / "frame.png"
    assert main(["show-frame", "--data", str(out), "--frame", "1", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert main(["show-frame", "--data", str(out), "--frame", "7", "--out", str(png)]) == 2  # clear error


def test_cli_help_for_every_subcommand():
    from hydra_env.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name in sub.choices:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0


def test_lazy_scan_and_truth_match_the_full_frame():
    ds = SyntheticDataset(DatasetConfig(seed=5, num_sequences=1, num_frames=3, domains=("d0", "d2")))
    full = ds.frame(0, 2)
    truth = ds.truth(0, 2)
    assert truth.scans == {} and np.array_equal(truth.object_boxes, full.object_boxes)
    for a in reversed(range(full.num_agents)):  # any order: scans are seeded per (frame, agent, domain)
        for d in ("d2", "d0"):
            lazy = ds.scan(0, 2, a, d)
            assert np.array_equal(lazy.points, full.scan(a, d).points)
            assert np.array_equal(lazy.hit_ids, full.scan(a, d).hit_ids)
    with pytest.raises(KeyError, match="d1"):
        ds.scan(0, 2, 0, "d1")
    with pytest.raises(IndexError, match="agent index 99"):
        ds.scan(0, 2, 99, "d0")
