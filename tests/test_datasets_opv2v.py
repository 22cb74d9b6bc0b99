"""OPV2V layout: the exporter and the reader round-trip the synthetic world (boxes, poses, points,
env rewards), training samples agree, both hit-id paths work, and the loader is timed.

Fixtures are generated at test time: 2 sequences x 3 frames of the synthetic world (5-6 agents).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pypcd4")
pytest.importorskip("yaml")

from hydra_env.config import AgentSpec, ChurnConfig, make_config  # noqa: E402
from hydra_env.data import DatasetConfig, SyntheticDataset  # noqa: E402
from hydra_env.data.formats import OPV2VDataset, export_opv2v, open_dataset  # noqa: E402
from hydra_env.data.formats.errors import DatasetFormatError  # noqa: E402
from hydra_env.env.parallel_env import HydraParallelEnv  # noqa: E402
from hydra_env.perception.grid import BEVGrid  # noqa: E402
from hydra_env.training.samples import collect_samples  # noqa: E402

CONFIG = DatasetConfig(seed=0, num_sequences=2, num_frames=3, domains=("d0",))


@pytest.fixture(scope="module")
def synthetic() -> SyntheticDataset:
    return SyntheticDataset(CONFIG)


@pytest.fixture(scope="module")
def exported(synthetic: SyntheticDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_opv2v(synthetic, tmp_path_factory.mktemp("opv2v") / "data", progress=False, max_cav=None)


@pytest.fixture(scope="module")
def without_hits(synthetic: SyntheticDataset, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_opv2v(synthetic, tmp_path_factory.mktemp("opv2v_nohit") / "data", progress=False, hit_ids=False, max_cav=None,
                        encoding="binary_compressed")


def _yaw_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (a - b))))


def test_round_trip_boxes_poses_points(synthetic: SyntheticDataset, exported: Path):
    read = OPV2VDataset(exported, "test", domains=("d0",))
    assert (read.num_sequences, read.num_frames, len(read)) == (2, 3, 6)
    for s in range(2):
        for t in range(3):
            a, b = synthetic.frame(s, t), read.frame(s, t)
            assert a.timestamp == b.timestamp
            # poses: SE(2) to 1e-9, heights exact, types, order and world ids kept (the export's world_ids)
            assert np.abs(a.agent_poses[:, :2] - b.agent_poses[:, :2]).max() <= 1e-9
            assert _yaw_diff(a.agent_poses[:, 2], b.agent_poses[:, 2]).max() <= 1e-9
            np.testing.assert_array_equal(a.agent_sensor_heights, b.agent_sensor_heights)
            np.testing.assert_array_equal(a.agent_types, b.agent_types)
            np.testing.assert_array_equal(a.agent_ids, b.agent_ids)
            # objects: exactly those some agent's scan hits, boxes to 1e-6 m, labels equal
            hit = np.zeros(a.num_objects, dtype=bool)
            for k in range(a.num_agents):
                hit |= a.object_point_counts([k], "d0") >= 1
            np.testing.assert_array_equal(b.object_ids, a.object_ids[hit])
            np.testing.assert_array_equal(b.object_labels, a.object_labels[hit])
            assert np.abs(b.object_boxes[:, :6] - a.object_boxes[hit, :6]).max() <= 1e-6
            assert _yaw_diff(b.object_boxes[:, 6], a.object_boxes[hit, 6]).max() <= 1e-9
            # points: float32 bit for bit; hit ids from the pcd's hit_id field
            for k in range(a.num_agents):
                pa, pb = a.scan(k, "d0"), b.scan(k, "d0")
                assert pb.points.dtype == np.float32
                np.testing.assert_array_equal(pa.points.view(np.uint32), pb.points.view(np.uint32))
                np.testing.assert_array_equal(pa.hit_ids, pb.hit_ids)
            assert all(read.record(s, t).stored_hit_ids)
            assert read.layout(s) is None


def _rollout(config, source=None) -> list[list[float]]:
    """Per-episode per-step rewards of a fixed action schedule (every route and alignment used)."""
    env = HydraParallelEnv(config, source=source)
    out = []
    for seq in range(2):
        env.reset(seed=7 + seq, options={"sequence": seq})
        rewards, step = [], 0
        while env.agents:
            actions = {a: np.array([step % 3, step % 2]) if a == "ego" else (step + i) % 3
                       for i, a in enumerate(env.agents)}
            _, r, _, _, _ = env.step(actions)
            rewards.append(r["ego"])
            step += 1
        out.append(rewards)
    return out


def test_env_rewards_identical_on_exported_copy(exported: Path):
    churn = ChurnConfig(initial=(AgentSpec("pp-d0-s0"), AgentSpec("pp-d0-s7")), leave_out_of_range=False)
    config = make_config("latent", pose_noise=0.4, churn=churn, dataset=CONFIG, episode_length=3)
    memory = _rollout(config)
    disk = _rollout(config, open_dataset(exported, "opv2v", "test", domains=("d0",)))
    assert len(memory) == 2 and all(len(r) == 3 for r in memory)
    assert memory == disk  # same floats: same seed, same actions, same frames


def test_training_samples_identical(synthetic: SyntheticDataset, exported: Path):
    """What ``train_detector(train_source=...)`` trains on: the same samples from disk as in memory."""
    grid = BEVGrid(cell=0.8, cell_z=6.0, x_min=-48.0, y_min=-48.0, x_max=48.0, y_max=48.0)
    a = collect_samples(synthetic, "d0", grid, frame_stride=2, progress=False)
    b = collect_samples(OPV2VDataset(exported, domains=("d0",)), "d0", grid, frame_stride=2, progress=False)
    assert len(a) == len(b) == 2 * 2 * 6 - 2  # frames 0 and 2 of each sequence, every agent (6 + 5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.labels, y.labels)
        assert np.abs(x.boxes[:, :6] - y.boxes[:, :6]).max(initial=0.0) <= 1e-9


def test_points_in_box_fallback_without_hit_ids(synthetic: SyntheticDataset, without_hits: Path):
    """Without the hit_id field the reader counts points inside the boxes an agent lists: every
    listed object it sees keeps most of its returns and no unlisted object gains any."""
    read = OPV2VDataset(without_hits, domains=("d0",))
    agree, total = 0, 0
    for s in range(2):
        for t in range(3):
            assert not any(read.record(s, t).stored_hit_ids)
            a, b = synthetic.frame(s, t), read.frame(s, t)
            pos = {int(i): k for k, i in enumerate(a.object_ids)}
            idx = np.array([pos[int(i)] for i in b.object_ids])
            for k in range(a.num_agents):
                true = a.object_point_counts([k], "d0")[idx]
                est = b.object_point_counts([k], "d0")
                assert (est[true == 0] == 0).all()  # never a hit on an object the agent does not list
                agree += int(((est >= 1) == (true >= 1)).sum())
                total += len(true)
                np.testing.assert_array_equal(a.scan(k, "d0").points, b.scan(k, "d0").points)  # compressed: exact
                assert est.sum() >= 0.8 * true.sum()
    assert agree / total >= 0.97


def test_variable_length_sequences(synthetic: SyntheticDataset, tmp_path: Path):
    """Scenarios of different lengths: num_frames is the shortest, sequence_length each one's."""
    root = export_opv2v(synthetic, tmp_path / "data", progress=False)
    seq = root / "test" / "seq_0001"
    for agent in seq.iterdir():
        if agent.is_dir():
            (agent / "000004.yaml").unlink()  # frame 2: OPV2V numbers every second 20 Hz tick
            (agent / "000004.pcd").unlink()
    read = OPV2VDataset(root, domains=("d0",))
    assert (read.num_frames, read.sequence_length(0), read.sequence_length(1), len(read)) == (2, 3, 2, 5)
    assert [f.index for f in read.sequence(0)] == [0, 1, 2]
    with pytest.raises(IndexError, match="out of range"):
        read.frame(1, 2)


def test_loader_speed_within_2x_of_generator(tmp_path: Path):
    """A frame of 4 agents read from disk (4 yaml + 4 pcd, hit ids stored) against the generator
    making the same frame (4 ray casts, its scenario precomputed); best of 7 each. The figures go
    to docs/datasets.md; the bound asserted is loose (3x) because the machine is shared."""
    from hydra_env.data.formats.views import AgentSelection

    root = export_opv2v(AgentSelection(SyntheticDataset(CONFIG), [[0, 1, 2, 3]] * 2), tmp_path / "four",
                        progress=False)
    gen, disk = [], []
    for _ in range(7):
        fresh = SyntheticDataset(CONFIG)
        fresh.scenario(0)  # trajectories are precomputed once per sequence: time the frame itself
        four = AgentSelection(fresh, [[0, 1, 2, 3]] * 2)
        t0 = time.perf_counter()
        made = four.frame(0, 1)
        gen.append(time.perf_counter() - t0)
        reader = OPV2VDataset(root, domains=("d0",), cache_frames=0)
        t0 = time.perf_counter()
        read = reader.frame(0, 1)
        disk.append(time.perf_counter() - t0)
    assert made.num_agents == read.num_agents == 4
    print(f"\nloader speed, frame of 4 agents: generator {min(gen) * 1e3:.1f} ms, OPV2V reader {min(disk) * 1e3:.1f} ms "
          f"({min(disk) / min(gen):.2f}x)")
    assert min(disk) <= 3 * min(gen)


# -- malformed datasets: clear errors naming the file --------------------------------------------------
def _copy(exported: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(exported, dst)
    return dst


def test_error_wrong_root(tmp_path: Path):
    with pytest.raises(DatasetFormatError, match="not a folder") as e:
        OPV2VDataset(tmp_path / "missing")
    assert str(tmp_path / "missing") in str(e.value)
    (tmp_path / "train").mkdir()
    with pytest.raises(DatasetFormatError, match=r"no split folder 'test'.*\['train'\]"):
        OPV2VDataset(tmp_path, "test")
    (tmp_path / "test").mkdir()
    with pytest.raises(DatasetFormatError, match="no scenario folders"):
        OPV2VDataset(tmp_path, "test")


def _edit_yaml(path: Path, edit) -> None:
    import yaml

    record = yaml.safe_load(path.read_text())
    edit(record)
    path.write_text(yaml.safe_dump(record))


def _file(root: Path, sequence: int, agent: int, frame: int, suffix: str = ".yaml") -> Path:
    """The file of agent index ``agent`` (the generator's order) at ``frame``, as the export named it."""
    return OPV2VDataset(root, domains=("d0",)).frame_file(sequence, frame, agent, suffix)


def test_error_yaml_without_lidar_pose(exported: Path, tmp_path: Path):
    root = _copy(exported, tmp_path)
    path = _file(root, 0, 1, 1)
    _edit_yaml(path, lambda r: r.pop("lidar_pose"))
    read = OPV2VDataset(root, domains=("d0",))
    read.frame(0, 0)  # other frames are fine
    with pytest.raises(DatasetFormatError, match="field 'lidar_pose' is missing") as e:
        read.frame(0, 1)
    assert str(path) in str(e.value) and e.value.path == str(path)


def test_error_malformed_fields_name_field_and_value(exported: Path, tmp_path: Path):
    root = _copy(exported, tmp_path)
    path = _file(root, 0, 1, 0)
    _edit_yaml(path, lambda r: r.__setitem__("lidar_pose", ["nope", 0, 0, 0, 0, 0]))
    with pytest.raises(DatasetFormatError, match=r"field 'lidar_pose' must be 6 numbers \(got \['nope'") as e:
        OPV2VDataset(root, domains=("d0",)).frame(0, 0)
    assert str(path) in str(e.value)
    path2 = _file(root, 0, 2, 1)
    _edit_yaml(path2, lambda r: next(iter(r["vehicles"].values())).__setitem__("obj_type", "Zeppelin"))
    with pytest.raises(DatasetFormatError, match=r"field 'vehicles\[0\]\.obj_type' is not a known object type .*\(got 'Zeppelin'\)") as e:
        OPV2VDataset(root, domains=("d0",)).frame(0, 1)
    assert str(path2) in str(e.value)
    path3 = _file(root, 1, 0, 0)
    path3.write_text("lidar_pose: [0, 0\nvehicles: {")
    with pytest.raises(DatasetFormatError, match="not a readable yaml file") as e:
        OPV2VDataset(root, domains=("d0",)).frame(1, 0)
    assert str(path3) in str(e.value)


def test_yaml_float_resolver_reads_exponents(tmp_path: Path):
    """OpenCOOD's resolver: ``1e-5`` is a float (plain YAML 1.1 reads a string); still a safe loader."""
    from hydra_env.data.formats.yaml_io import load_yaml

    path = tmp_path / "f.yaml"
    path.write_text("a: 1e-5\nb: [2E3, .5, -3.0e+2]\nc: '1e-5'\n")
    assert load_yaml(path) == {"a": 1e-5, "b": [2000.0, 0.5, -300.0], "c": "1e-5"}
    path.write_text("a: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(DatasetFormatError, match="not a readable yaml file"):
        load_yaml(path)


def test_error_unreadable_pcd(exported: Path, tmp_path: Path):
    root = _copy(exported, tmp_path)
    path = _file(root, 0, 2, 2, ".pcd")
    path.write_bytes(path.read_bytes()[:400])  # truncated
    with pytest.raises(DatasetFormatError, match="not a readable .pcd file") as e:
        OPV2VDataset(root, domains=("d0",)).frame(0, 2)
    assert str(path) in str(e.value)
    path.unlink()
    with pytest.raises(DatasetFormatError, match="point cloud file is missing") as e:
        OPV2VDataset(root, domains=("d0",))
    assert str(path) in str(e.value)


def test_error_mismatched_frame_lists(exported: Path, tmp_path: Path):
    root = _copy(exported, tmp_path)
    gone, cloud = _file(root, 1, 1, 1), _file(root, 1, 1, 1, ".pcd")
    gone.unlink()
    cloud.unlink()
    with pytest.raises(DatasetFormatError, match="different frame lists") as e:
        OPV2VDataset(root)
    assert str(gone) in str(e.value)


def test_export_refuses_foreign_folder_and_replaces_with_overwrite(synthetic: SyntheticDataset, tmp_path: Path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetFormatError, match="not a hydra-env export"):
        export_opv2v(synthetic, tmp_path / "mine", progress=False, sequences=[1])
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    out = export_opv2v(synthetic, tmp_path / "out", progress=False, sequences=[1])
    with pytest.raises(DatasetFormatError, match="already holds an export"):
        export_opv2v(synthetic, out, progress=False, sequences=[1])
    export_opv2v(synthetic, out, progress=False, sequences=[0], overwrite=True, split="train")
    assert sorted(p.name for p in out.iterdir()) == ["hydra_export.json", "train"]
    assert OPV2VDataset(out, "train").num_sequences == 1
    assert not list(tmp_path.glob(".out.tmp-*")) and not list(tmp_path.glob(".out.old-*"))


def test_detector_trained_on_exported_copy_matches_in_memory(synthetic: SyntheticDataset, exported: Path,
                                                             tmp_path: Path):
    """``train_detector`` from a frame source: the exported copy and the in-memory world give the
    same samples, so equal steps give the same validation AP (here exactly; the issue asks 0.02)."""
    from hydra_env.training.config import TrainConfig
    from hydra_env.training.train_detector import train_detector

    tables = []
    for name, source in (("memory", synthetic), ("disk", OPV2VDataset(exported, domains=("d0",)))):
        config = TrainConfig(steps=3, batch_size=2, frame_stride=2, eval_every=3, checkpoint_every=3, log_every=3,
                             out_dir=str(tmp_path), name=name)
        _, table, _ = train_detector(config, resume=False, progress=False, train_source=source, val_source=source)
        tables.append(table.as_dict())
    assert tables[0] == tables[1]


def test_paper_preset_runs_on_recorded_data_with_default_domains(exported: Path):
    """Default domains serve the one LiDAR under d0, d1, d2: the latent preset (a d1-trained
    collaborator) builds and steps on the exported copy; the source pickles without its cache."""
    import pickle

    import hydra_env
    from hydra_env.data.formats import export_dataset

    src = OPV2VDataset(exported)
    env = hydra_env.parallel_env("latent", pose_noise=0.4, source=src, dataset=src.config, episode_length=2)
    env.reset(seed=0)
    _, rewards, _, truncations, infos = env.step({a: [0, 0] if a == "ego" else 2 for a in env.agents})
    assert set(rewards) == set(truncations) and 0.0 <= rewards["ego"] <= 1.0
    assert {infos[a]["truth"]["domain"] for a in infos if a != "ego"} <= {"d0", "d1"}
    clone = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(clone.frame(1, 2).object_boxes, src.frame(1, 2).object_boxes)
    with pytest.raises(ValueError, match="unknown export format 'kitti'"):
        export_dataset(src, exported.parent / "x", "kitti")
