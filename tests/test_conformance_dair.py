"""Our DAIR-V2X-C exports as HEAL and CoAlign read them, and DAIR-V2X's files as we read them
(issue 32, items 6 and 7). The reference is ``tests/opencood_rules.py`` (HEAL's loader re-implemented
from its source) and the hand-written pair in ``tests/data/dair_v2x_c`` (``tests/data/README.md``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pypcd4")

from opencood_rules import heal_dair_paths, heal_dair_split, pypcd_intensity  # noqa: E402

from hydra_env.data import DatasetConfig, SyntheticDataset  # noqa: E402
from hydra_env.data.formats import DAIRV2XDataset, export_dair  # noqa: E402

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def world() -> SyntheticDataset:
    config = DatasetConfig(seed=4242, num_sequences=1, num_frames=2, domains=("d0",))
    return SyntheticDataset(replace(config, scenario=replace(config.scenario, layout_kind="intersection",
                                                             num_rsus=(1, 2))))


@pytest.fixture(scope="module")
def export(world: SyntheticDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_dair(world, tmp_path_factory.mktemp("dair") / "x", progress=False)


def test_heal_finds_every_file_it_opens_in_our_export(export: Path) -> None:
    """Item 6: HEAL's and CoAlign's loader indexes ``val.json`` (a list of vehicle frame ids) and
    opens label_world and label_world_backup, label/lidar and label/lidar_backup, the calibration
    and both clouds: all there."""
    frames = heal_dair_split(export, "val.json")
    assert frames == ["000000", "000001"] and heal_dair_split(export, "train.json") == []
    for frame in frames:
        for path in heal_dair_paths(export, frame):
            assert path.is_file(), path
    read = DAIRV2XDataset(export, export / "val.json", domains=("d0",))
    assert len(read) == 2


def test_heal_reads_our_intensity_and_we_read_dairs_scale(world: SyntheticDataset, export: Path) -> None:
    """Item 7: HEAL's ``read_pcd`` divides the ``intensity`` field by 256; on our export that gives
    our intensity exactly, and our reader does the same division (the round trip stays exact)."""
    read = DAIRV2XDataset(export, domains=("d0",))
    for agent, side, frame in ((0, "vehicle-side", "000000"), (1, "infrastructure-side", "050000")):
        heal = pypcd_intensity(export / side / "velodyne" / f"{frame}.pcd")
        np.testing.assert_array_equal(heal, read.scan(0, 0, agent, "d0").points[:, 3])
        assert heal.max() <= 1.0 and heal.max() > 0.1
    pair = (0, int(np.flatnonzero(world.truth(0, 0).agent_types == "rsu")[0]))  # the ego and its first RSU
    for agent, source_agent in enumerate(pair):
        np.testing.assert_array_equal(read.scan(0, 0, agent, "d0").points, world.scan(0, 0, source_agent, "d0").points)
    with pytest.raises(ValueError, match="split must be one of"):
        export_dair(world, export.parent / "bad", progress=False, split="test")


def test_a_hand_written_dair_pair_reads_at_its_stated_values() -> None:
    """The pair of ``tests/data/dair_v2x_c``: poses from the calibration (vehicle: novatel_to_world
    after lidar_to_novatel; infrastructure: virtuallidar_to_world plus the system error offset, as
    HEAL composes them), the box from its 8 corners, intensities 0, 128, 255 over 256."""
    read = DAIRV2XDataset(DATA / "dair_v2x_c", domains=("d0",))
    truth = read.truth(0, 0)
    assert truth.agent_types.tolist() == ["cav", "rsu"] and truth.timestamp == 0.0
    np.testing.assert_allclose(truth.agent_poses, [[100.0, 200.0, np.pi / 2], [120.5, 189.75, 0.0]], atol=1e-9)
    np.testing.assert_allclose(truth.agent_sensor_heights, [2.7, 6.7], atol=1e-9)  # ground: the box bottom, -1 m
    box = truth.object_boxes[0]
    np.testing.assert_allclose(box[:6], [10.0, 2.0, -0.25, 4.0, 2.0, 1.5], atol=1e-9)
    assert np.isclose(np.cos(box[6]) ** 2, 1.0)  # heading along x (0 or pi: corners do not tell)
    for agent in range(2):
        np.testing.assert_allclose(read.scan(0, 0, agent, "d0").points[:, 3], [0.0, 0.5, 255 / 256], atol=1e-7)
    np.testing.assert_allclose(pypcd_intensity(DATA / "dair_v2x_c/vehicle-side/velodyne/000010.pcd"),
                               [0.0, 0.5, 255 / 256], atol=1e-7)
