"""V2X-Real read as its own loader reads it (issue 32): the hand-written scenario of
``tests/data/v2xreal`` (``tests/data/README.md``) at its stated values, in each ``dataset_mode``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("yaml")

from hydra_env.data.formats import DatasetFormatError, V2XRealDataset, open_dataset  # noqa: E402
from hydra_env.data.formats.v2xreal import read_bin  # noqa: E402

ROOT = Path(__file__).parent / "data" / "v2xreal"


@pytest.mark.parametrize("mode, ids", [("vc", [1, 2, -1]), ("ic", [-1, 1, 2]), ("v2v", [1, 2]), ("i2i", [-1])])
def test_dataset_modes_choose_and_order_the_agents_as_v2x_real(mode: str, ids: list[int]) -> None:
    read = V2XRealDataset(ROOT, dataset_mode=mode, domains=("d0",))
    truth = read.truth(0, 1)
    assert truth.agent_ids.tolist() == ids
    assert truth.agent_types.tolist() == ["rsu" if i < 0 else "cav" for i in ids]
    assert truth.timestamp == pytest.approx(0.1)  # frame 1 at 10 Hz
    poses = {1: (0.5, 0.0, 0.0), 2: (25.5, -3.0, np.pi), -1: (10.5, 15.0, -np.pi / 2)}
    for i, pose in zip(ids, truth.agent_poses):
        np.testing.assert_allclose(pose[:2], poses[i][:2], atol=1e-9)
        assert np.isclose(np.cos(pose[2] - poses[i][2]), 1.0)
    np.testing.assert_allclose(truth.agent_sensor_heights, [{1: 1.9, 2: 1.8, -1: 5.0}[i] for i in ids], atol=1e-9)


def test_classes_boxes_and_clouds_as_v2x_real_reads_them() -> None:
    read = open_dataset(ROOT, "v2xreal", domains=("d0",))
    assert isinstance(read, V2XRealDataset)
    truth = read.truth(0, 0)
    assert truth.object_ids.tolist() == [7, 8, 9] and truth.object_labels.tolist() == [0, 1, 2]  # Car, MotorcyleRider, ConcreteTruck
    np.testing.assert_allclose(truth.object_boxes[0], [12.0, 2.0, 0.8, 4.0, 2.0, 1.6, 0.0], atol=1e-9)
    np.testing.assert_allclose(truth.object_boxes[2, [3, 4, 5, 6]], [10.0, 3.0, 3.2, np.pi / 4], atol=1e-9)
    scan = read.scan(0, 0, 0, "d0")
    np.testing.assert_array_equal(scan.points, [[5.0, 1.0, -1.5, 0.0], [11.5, 2.0, -1.0, 0.0], [-3.0, 4.0, 0.5, 0.0]])
    kept = V2XRealDataset(ROOT, domains=("d0",), zero_intensity=False).scan(0, 0, 0, "d0")
    np.testing.assert_array_equal(kept.points[:, 3], [0.25, 0.75, 1.0])


def test_v2x_real_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="dataset_mode must be one of"):
        V2XRealDataset(ROOT, dataset_mode="v2i")
    with pytest.raises(ValueError, match="cloud must be 'bin' or 'pcd'"):
        V2XRealDataset(ROOT, cloud="las")
    bad = tmp_path / "x.bin"
    bad.write_bytes(b"\0" * 20)
    with pytest.raises(DatasetFormatError, match="rows of 4 float32"):
        read_bin(bad)
    with pytest.raises(DatasetFormatError, match="point cloud file is missing"):
        V2XRealDataset(ROOT, cloud="pcd")  # this sample ships .bin clouds only


def test_bench_plays_a_v2x_real_folder(tmp_path: Path) -> None:
    import json

    from hydra_env.cli import main

    assert main(["bench", "--data", str(ROOT), "--format", "v2xreal", "--preset", "latent", "--noise", "0",
                 "--frames", "2", "--seeds", "1", "--workers", "1", "--bootstrap", "20", "--quiet",
                 "--out", str(tmp_path / "o")]) == 0
    summary = json.loads((tmp_path / "o" / "results.json").read_text())
    assert summary["data"] == [[str(ROOT.resolve()), "v2xreal", "test"]]
    assert "sequence(s) of the recorded v2xreal dataset" in (tmp_path / "o" / "report.md").read_text()
