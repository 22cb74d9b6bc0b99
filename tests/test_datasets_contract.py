"""The frame-source contract, generalised for recorded data: sequences of different lengths, no
road layout, hit ids from boxes, 6-DoF poses levelled to SE(2), the class map; the synthetic and
on-disk sources behave as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hydra_env.data import DatasetConfig, DiskDataset, Frame, FrameSource, SyntheticDataset, write_dataset
from hydra_env.data.formats import FORMATS, AgentSelection, label_of, open_dataset
from hydra_env.data.formats.geometry import (boxes_to_corners, carla_matrix, corners_to_boxes, level_matrix,
                                             level_points, opv2v_boxes, opv2v_levelling, points_in_boxes_ids, rot_z)
from hydra_env.world.layout import RoadLayout
from hydra_env.world.lidar import GROUND_ID, LidarScan

CONFIG = DatasetConfig(seed=0, num_sequences=2, num_frames=3, domains=("d0",))


class _Trimmed(FrameSource):
    """The synthetic world with sequences cut to the given lengths."""

    def __init__(self, lengths: tuple[int, ...]) -> None:
        self.inner = SyntheticDataset(DatasetConfig(seed=0, num_sequences=len(lengths), num_frames=max(lengths),
                                                    domains=("d0",)))
        self.lengths = lengths
        self.config = DatasetConfig(seed=0, num_sequences=len(lengths), num_frames=min(lengths), domains=("d0",))

    def sequence_length(self, sequence: int) -> int:
        self._check_sequence(sequence)
        return self.lengths[sequence]

    def layout(self, sequence: int) -> RoadLayout | None:
        return None

    def frame(self, sequence: int, index: int) -> Frame:
        self._check_index(sequence, index)
        return self.inner.frame(sequence, index)

    def truth(self, sequence: int, index: int) -> Frame:
        self._check_index(sequence, index)
        return self.inner.truth(sequence, index)

    def scan(self, sequence: int, index: int, agent: int, domain: str) -> LidarScan:
        self._check_index(sequence, index)
        return self.inner.scan(sequence, index, agent, domain)


def test_equal_length_sources_unchanged(tmp_path: Path):
    ds = SyntheticDataset(CONFIG)
    assert (len(ds), ds.num_frames, ds.sequence_length(1)) == (6, 3, 3)
    assert len(SyntheticDataset(DatasetConfig(num_sequences=10**6, num_frames=50))) == 5 * 10**7  # no walk
    with pytest.raises(IndexError, match=r"frame index 3 out of range \[0, 3\) of sequence 1"):
        ds.frame(1, 3)
    with pytest.raises(IndexError, match=r"sequence 2 out of range"):
        ds.sequence_length(2)
    disk = DiskDataset(write_dataset(ds, tmp_path / "d", progress=False).parent)
    assert (len(disk), disk.sequence_length(0)) == (6, 3)
    assert [f.index for f in disk.sequence(1)] == [0, 1, 2]


def test_variable_lengths_iteration_and_env_start():
    from hydra_env.config import AgentSpec, ChurnConfig, make_config
    from hydra_env.env.parallel_env import HydraParallelEnv

    src = _Trimmed((2, 4))
    assert (src.num_frames, len(src), [f.index for f in src.sequence(1)]) == (2, 6, [0, 1, 2, 3])
    with pytest.raises(IndexError, match=r"\[0, 2\) of sequence 0"):
        src.truth(0, 2)
    churn = ChurnConfig(initial=(AgentSpec("pp-d0-s0"),), leave_out_of_range=False)
    env = HydraParallelEnv(make_config("latent", churn=churn, dataset=src.config, episode_length=2), source=src)
    starts = set()
    for seed in range(12):
        env.reset(seed=seed, options={"sequence": 1})
        starts.add(env.frame_index)
    assert starts == {0, 1, 2}  # an episode may start anywhere its 2 frames fit in the longer sequence
    for seed in range(4):
        env.reset(seed=seed, options={"sequence": 0})
        assert env.frame_index == 0


def test_render_without_road_layout(tmp_path: Path):
    from hydra_env.data.render import render_frame

    src = AgentSelection(SyntheticDataset(CONFIG), [[0, 1], [0, 1]])
    out = render_frame(src.frame(0, 1), None, tmp_path / "f.png")
    assert out.stat().st_size > 10_000


def test_opv2v_levelling_matches_x_to_world():
    for pose in ([1.0, 2.0, 3.0, 5.0, 30.0, -7.0], [4.0, 5.0, 6.0, -3.0, 177.0, 2.0]):
        m = carla_matrix(pose)
        np.testing.assert_allclose(m[:3, :3], rot_z(np.radians(pose[4])) @ opv2v_levelling(pose[3], pose[5]),
                                   atol=1e-15)
        se2, z, level = level_matrix(m)
        np.testing.assert_allclose(se2, [pose[0], pose[1], np.radians(pose[4])], atol=1e-12)
        assert z == pose[2]
        pts = np.array([[10.0, -2.0, 1.0, 0.5], [-3.0, 7.0, -1.5, 0.1]], dtype=np.float32)
        levelled = level_points(pts, level).astype(np.float64)
        world = (m[:3, :3] @ pts[:, :3].T.astype(np.float64)).T + m[:3, 3]
        np.testing.assert_allclose((rot_z(se2[2]) @ levelled[:, :3].T).T + [pose[0], pose[1], z], world, atol=1e-5)
    assert opv2v_levelling(0.0, 0.0) is None
    assert level_matrix(carla_matrix([1, 2, 3, 0, 40, 0]))[2] is None


def test_box_conversions():
    boxes = opv2v_boxes(np.array([[10.0, 5.0, 0.0]]), np.array([[0.2, -0.1, 0.8]]), np.array([[2.2, 0.9, 0.8]]),
                        np.array([[1.0, 90.0, 2.0]]))
    np.testing.assert_allclose(boxes, [[10.2, 4.9, 0.8, 4.4, 1.8, 1.6, np.pi / 2]])
    b = np.array([[1.0, 2.0, 0.8, 4.0, 2.0, 1.6, 0.3], [5.0, -1.0, 1.5, 8.0, 3.0, 3.0, -2.5]])
    corners = boxes_to_corners(b)
    np.testing.assert_allclose(corners[0, 0], [1 + 2 * np.cos(0.3) + np.sin(0.3), 2 + 2 * np.sin(0.3) - np.cos(0.3), 0.0])
    np.testing.assert_allclose(corners_to_boxes(corners), b, atol=1e-12)


def test_points_in_boxes_ids():
    boxes = np.array([[0.0, 0.0, 0.8, 4.0, 2.0, 1.6, np.pi / 2], [10.0, 0.0, 0.9, 1.0, 1.0, 1.8, 0.0]])
    pts = np.array([[0.0, 1.9, 0.5], [1.05, 0.0, 1.0], [0.0, 0.0, 0.01], [10.0, 0.0, 1.85], [20.0, 0.0, 1.0],
                    [0.0, 2.05, 1.0]])
    np.testing.assert_array_equal(points_in_boxes_ids(pts, boxes, np.array([7, 8]), margin=0.1),
                                  [7, 7, GROUND_ID, 8, GROUND_ID, 7])
    np.testing.assert_array_equal(points_in_boxes_ids(pts, boxes, np.array([7, 8]), margin=0.0),
                                  [7, GROUND_ID, GROUND_ID, GROUND_ID, GROUND_ID, GROUND_ID])
    many = np.random.default_rng(0).uniform(-5, 5, size=(40_000, 3))
    chunked = points_in_boxes_ids(many, boxes, np.array([7, 8]), chunk=1000)
    np.testing.assert_array_equal(chunked, points_in_boxes_ids(many, boxes, np.array([7, 8])))


def test_class_map():
    assert [label_of(t) for t in ("Car", "van", "Bus", "Pedestrian", "Cyclist", "Motorcyclist", "Truck", None)] == \
        [0, 2, 2, 1, 1, 1, 2, 0]
    assert label_of("TrafficCone") is None
    with pytest.raises(KeyError):
        label_of("Zeppelin")


def test_open_dataset_formats(tmp_path: Path):
    assert FORMATS == ("opv2v", "v2xset", "opv2v-h", "v2xreal", "dair", "hydra")
    with pytest.raises(ValueError, match="unknown dataset format 'kitti'"):
        open_dataset(tmp_path, "kitti")
    root = write_dataset(SyntheticDataset(DatasetConfig(num_sequences=1, num_frames=1)), tmp_path / "h",
                         progress=False).parent
    assert isinstance(open_dataset(root, "hydra"), DiskDataset)


def test_recorded_source_serves_every_domain_name(tmp_path: Path):
    """One LiDAR, served under each registered domain (default): zoo models of any domain run on it."""
    pytest.importorskip("pypcd4")
    from hydra_env.data.formats import ALL_DOMAINS, OPV2VDataset, export_opv2v

    root = export_opv2v(SyntheticDataset(DatasetConfig(num_sequences=1, num_frames=1)), tmp_path / "o",
                        progress=False)
    read = OPV2VDataset(root)
    assert read.config.domains == ALL_DOMAINS == ("d0", "d1", "d2")
    frame = read.frame(0, 0)
    assert frame.scan(1, "d0") is frame.scan(1, "d2")
    with pytest.raises(KeyError, match="'d9' is not served"):
        read.scan(0, 0, 0, "d9")


def test_sequence_selection():
    from hydra_env.data.formats import SequenceSelection

    src = _Trimmed((2, 4, 3))
    sub = SequenceSelection(src, [2, 1])
    assert (sub.num_sequences, sub.num_frames, sub.sequence_length(0), sub.sequence_length(1), len(sub)) == (2, 3, 3, 4, 7)
    f = sub.frame(1, 3)
    assert f.sequence == 1 and f.index == 3
    np.testing.assert_array_equal(f.object_boxes, src.frame(1, 3).object_boxes)
    np.testing.assert_array_equal(sub.scan(0, 2, 1, "d0").points, src.scan(2, 2, 1, "d0").points)
    both = AgentSelection(sub, [[0], [1, 0]])
    assert both.truth(1, 0).agent_ids.tolist() == src.truth(1, 0).agent_ids[[1, 0]].tolist()
    with pytest.raises(IndexError):
        SequenceSelection(src, [3])


def test_group_samples_from_any_frame_source():
    """The collaborative model's samples can come from a frame source (a recorded dataset) too."""
    from hydra_env.perception.grid import BEVGrid
    from hydra_env.training.samples import group_samples

    grid = BEVGrid(cell=0.8, cell_z=6.0, x_min=-48.0, y_min=-48.0, x_max=48.0, y_max=48.0)
    a = group_samples(CONFIG, "d0", grid, 2, np.random.default_rng(0), progress=False)
    b = group_samples(SyntheticDataset(CONFIG), "d0", grid, 2, np.random.default_rng(0), progress=False)
    c = group_samples(_Trimmed((3, 1)), "d0", grid, 2, np.random.default_rng(0), progress=False)
    assert len(a) == len(b) > 0 and len(c) < len(a)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.boxes, y.boxes)
        np.testing.assert_array_equal(x.rel_poses, y.rel_poses)
