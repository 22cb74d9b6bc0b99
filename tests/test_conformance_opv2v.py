"""Our OPV2V exports as OpenCOOD and HEAL read them, and their files as we read them (issue 32).

The reference is never our own writer: ``tests/opencood_rules.py`` re-implements OpenCOOD's /
HEAL's reading rules from their source (ego and agent order, ``max_cav``, timestamps, Open3D's
colour channel), and the fixtures in ``tests/data/`` are written by hand from the published
conventions (each file's header says which).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pypcd4")
yaml = pytest.importorskip("yaml")

from opencood_rules import cav_order, object_ids, open3d_intensity, timestamps  # noqa: E402

from hydra_env.data import DatasetConfig, SyntheticDataset  # noqa: E402
from hydra_env.data.formats import OPV2VDataset, export_opv2v  # noqa: E402
from hydra_env.data.formats.pcd import read_pcd  # noqa: E402

DATA = Path(__file__).parent / "data"
WORLD = DatasetConfig(seed=4242, num_sequences=2, num_frames=3, domains=("d0",))  # 6 and 5 agents, 2 RSUs each


@pytest.fixture(scope="module")
def world() -> SyntheticDataset:
    return SyntheticDataset(WORLD)


@pytest.fixture(scope="module")
def export(world: SyntheticDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_opv2v(world, tmp_path_factory.mktemp("binary") / "x", progress=False)


def _lidar_pose(path: Path) -> list[float]:
    return yaml.safe_load(path.read_text())["lidar_pose"]


def test_opencood_takes_our_ego_and_keeps_the_roadside_unit(world: SyntheticDataset, export: Path) -> None:
    """Items 2-4: OpenCOOD's ego (the first CAV folder in string order, one negative folder moved
    to the end) is the generator's ego; its max_cav = 5 keeps every agent we wrote, a roadside
    unit among them, and every agent it keeps is one of the world's at its pose."""
    for s in range(2):
        scenario = export / "test" / f"seq_{s:04d}"
        truth = world.truth(s, 0)
        written = sorted(p.name for p in scenario.iterdir() if p.is_dir())
        kept = cav_order(scenario, max_cav=5)
        assert sorted(kept) == written and len(written) == min(5, len(truth.agent_ids))
        poses = np.array([_lidar_pose(scenario / cav / f"{timestamps(scenario / cav)[0]}.yaml") for cav in kept])
        ego = truth.agent_poses[0]
        np.testing.assert_allclose(poses[0, [0, 1]], ego[:2], atol=1e-9)
        assert poses[0, 4] == pytest.approx(np.degrees(ego[2]), abs=1e-9)
        rsus = [c for c in kept if int(c) < 0]
        assert len(rsus) == 1 and kept[-1] == rsus[0]  # the roadside unit is in, as OpenCOOD's last
        world_xy = {tuple(np.round(p[:2], 6)) for p in truth.agent_poses}
        assert {tuple(np.round(p[:2], 6)) for p in poses} <= world_xy


def test_max_cav_none_writes_every_agent_and_still_gives_opencood_our_ego(world: SyntheticDataset,
                                                                          tmp_path: Path) -> None:
    root = export_opv2v(world, tmp_path / "all", progress=False, max_cav=None, sequences=[0])
    scenario = root / "test" / "seq_0000"
    truth = world.truth(0, 0)
    assert len([p for p in scenario.iterdir() if p.is_dir()]) == len(truth.agent_ids) == 6
    order = cav_order(scenario, max_cav=10)
    np.testing.assert_allclose(_lidar_pose(scenario / order[0] / "000000.yaml")[:2], truth.agent_poses[0, :2], atol=1e-9)
    assert sum(int(c) < 0 for c in order) == 1  # a second negative folder would be OpenCOOD's ego
    read = OPV2VDataset(root, domains=("d0",))
    np.testing.assert_array_equal(read.truth(0, 0).agent_ids, truth.agent_ids)  # world ids restored (item 9)
    np.testing.assert_array_equal(read.truth(0, 0).agent_types, truth.agent_types)
    with pytest.raises(ValueError, match="max_cav must be an int >= 1 or None"):
        export_opv2v(world, tmp_path / "bad", progress=False, max_cav=0)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_opencood_reads_our_intensity_in_ascii_and_binary(world: SyntheticDataset, tmp_path: Path,
                                                          encoding: str) -> None:
    """Items 1 and 5: Open3D's legacy reader's red channel (what OpenCOOD takes as intensity) is our
    intensity to 8 bits, in ascii too (a TYPE F rgb printed 0.0000000000 there)."""
    from hydra_env.data.formats.views import AgentSelection

    two = AgentSelection(world, [[0, 1]] * 2)  # the ego and one collaborator: ascii is slow to write
    root = export_opv2v(two, tmp_path / "x", progress=False, encoding=encoding, sequences=[0])
    read = OPV2VDataset(root, domains=("d0",))
    for agent in range(2):
        path = read.frame_file(0, 1, agent, ".pcd")
        intensity = two.scan(0, 1, agent, "d0").points[:, 3].astype(np.float64)
        got = open3d_intensity(path)
        np.testing.assert_allclose(got, np.rint(np.clip(intensity, 0, 1) * 255) / 255, atol=1e-12)
        assert got.max() > 0.1


def test_opencood_timestamps_are_the_frames_without_our_protocol(world: SyntheticDataset, export: Path,
                                                                 tmp_path: Path) -> None:
    """Item 8: OPV2V numbers 20 Hz ticks and keeps every second one; so do our files, so that a
    reader without data_protocol.yaml (OpenCOOD, or ours on a copy without it) times them right."""
    scenario = export / "test" / "seq_0000"
    stems = timestamps(scenario / cav_order(scenario)[0])
    assert stems == ["000000", "000002", "000004"]
    assert [int(s) * 0.05 for s in stems] == pytest.approx([world.truth(0, t).timestamp for t in range(3)])
    import shutil

    bare = tmp_path / "bare"
    shutil.copytree(export, bare)
    for protocol in bare.rglob("data_protocol.yaml"):
        protocol.unlink()
    read = OPV2VDataset(bare, domains=("d0",))
    assert [read.truth(0, t).timestamp for t in range(3)] == [world.truth(0, t).timestamp for t in range(3)]


def test_opencood_object_ids_are_the_worlds_but_for_the_agents(world: SyntheticDataset, export: Path) -> None:
    """Item 9: OpenCOOD stacks object ids ego first, the first listing winning; on our export those
    are the objects the kept agents' scans hit, under their world ids (an agent under its folder id),
    and our reader gives back exactly the world's ids."""
    scenario = export / "test" / "seq_0000"
    read = OPV2VDataset(export, domains=("d0",))
    truth = world.truth(0, 1)
    folders = {int(p.name) for p in scenario.iterdir() if p.is_dir()}
    ids = object_ids(scenario, "000002")
    agents = set(truth.agent_ids.tolist())
    assert set(ids) <= set(truth.object_ids.tolist()) | folders
    assert not (set(ids) & agents - folders)  # no agent under its world id
    assert set(read.truth(0, 1).object_ids.tolist()) <= set(truth.object_ids.tolist())


# -- their files in our reader --------------------------------------------------------------------
def test_open3d_0_20_uint32_rgb_reads_as_opencood_reads_it() -> None:
    """Item 1: a cloud as Open3D 0.20 writes it (``TYPE U`` rgb, R = intensity; values from
    open3d-cpu 0.20.0 for intensities 0.1234, 0.5, 1.0) and as Open3D <= 0.19 wrote it (``TYPE F``,
    the same bytes as a float): our reader gives OpenCOOD's ``colors[:, 0]``, R / 255."""
    for name in ("open3d_020_rgb_uint32.pcd", "open3d_019_rgb_float.pcd"):
        cloud = read_pcd(DATA / name)
        np.testing.assert_allclose(cloud.points[:, 3], [31 / 255, 128 / 255, 1.0], atol=1e-6)
        np.testing.assert_allclose(open3d_intensity(DATA / name), [31 / 255, 128 / 255, 1.0], atol=1e-12)
        np.testing.assert_array_equal(cloud.points[:, :3], [[1, 2, 3], [4, 5, 6], [-7.5, 8.25, 0.5]])


def test_our_reader_takes_opencoods_ego_rule_as_an_option() -> None:
    """Items 3 and 9 on a hand-written V2XSet-style scenario with two roadside units (folders -1 and
    -2 and vehicles 1045 and 641, per OpenCOOD's basedataset.py): OpenCOOD's ego is -2; ours by
    default the first vehicle in name order, every roadside unit last; with ego="opencood" OpenCOOD's."""
    root = DATA / "opv2v_two_rsus"
    scenario = root / "test" / "2021_08_23_12_00_00"
    assert cav_order(scenario) == ["-2", "1045", "641", "-1"]
    ours = OPV2VDataset(root, domains=("d0",))
    theirs = OPV2VDataset(root, domains=("d0",), ego="opencood")
    assert ours.truth(0, 0).agent_ids.tolist() == [1045, 641, -1, -2]
    assert theirs.truth(0, 0).agent_ids.tolist() == [-2, 1045, 641, -1]
    assert theirs.truth(0, 0).agent_types.tolist() == ["rsu", "cav", "cav", "rsu"]
    assert [theirs.truth(0, t).timestamp for t in range(2)] == pytest.approx([68 * 0.05, 70 * 0.05])
    with pytest.raises(ValueError, match="ego must be one of"):
        OPV2VDataset(root, ego="first")


def test_the_hand_written_scenario_reads_at_its_stated_values() -> None:
    """The V2XSet-style fixture: poses from ``lidar_pose`` (degrees), sensor heights ``lidar_pose z -
    true_ego_pos z``, the box ``location + center`` with twice the half ``extent`` and ``angle``'s
    yaw, intensities R / 255 of the Open3D 0.20 rgb."""
    read = OPV2VDataset(DATA / "opv2v_two_rsus", domains=("d0",))
    truth = read.truth(0, 1)  # frame 000070: every x one metre on
    poses = {1045: (11.0, 5.0, 90.0), 641: (-19.0, 3.0, 0.0), -1: (1.0, 12.0, 180.0), -2: (31.0, -8.0, -90.0)}
    for agent_id, pose in zip(truth.agent_ids.tolist(), truth.agent_poses):
        x, y, yaw = poses[agent_id]
        np.testing.assert_allclose(pose[:2], (x, y), atol=1e-9)
        assert np.cos(pose[2] - np.radians(yaw)) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(truth.agent_sensor_heights, [1.9, 1.8, 5.4, 4.9], atol=1e-9)
    assert truth.object_ids.tolist() == [2210] and truth.object_labels.tolist() == [0]  # untyped: a vehicle
    np.testing.assert_allclose(truth.object_boxes[0], [15.0, 5.0, 0.8, 4.4, 1.8, 1.6, np.radians(30.0)], atol=1e-9)
    points = read.scan(0, 1, 0, "d0").points
    np.testing.assert_allclose(points[:, 3], [128 / 255, 31 / 255], atol=1e-6)
    np.testing.assert_array_equal(points[:, :3], [[5.0, 0.0, -1.5], [12.0, 3.0, -1.0]])
