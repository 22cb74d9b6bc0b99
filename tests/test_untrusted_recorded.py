"""Issue 28, part A: a recorded dataset (OPV2V layout, DAIR-V2X-C) is untrusted data.

One regression test per example of the issue's families 2 (paths escaping the root), 4 (headers
that lie, nonsense values), 5 (alias bombs, deep nesting) and 6 (raw errors): each refusal is a
``DatasetFormatError`` of one line naming the file, the field and the rule. The datasets are built
by hand (a scenario of two agents and two frames; one DAIR pair), small enough to write per test.
"""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

yaml = pytest.importorskip("yaml")
pytest.importorskip("pypcd4")

from hydra_env.data.formats import DAIRV2XDataset, OPV2VDataset  # noqa: E402
from hydra_env.data.formats.errors import DatasetFormatError  # noqa: E402
from hydra_env.data.formats.geometry import boxes_to_corners  # noqa: E402
from hydra_env.data.formats.pcd import encode_pcd, read_pcd  # noqa: E402
from hydra_env.data.formats.yaml_io import load_json, load_yaml  # noqa: E402

POINTS = np.column_stack([np.linspace(-20, 20, 64), np.linspace(5, -5, 64), np.linspace(-1, 2, 64),
                          np.linspace(0, 1, 64)]).astype(np.float32)
"""A small cloud (64 returns, 16-byte rows in DAIR's ``x y z intensity`` layout)."""


def _refused(call: Callable[[], Any], path: Path, *patterns: str) -> str:
    """``call()`` raises a one-line DatasetFormatError naming ``path`` and matching every pattern."""
    with pytest.raises(DatasetFormatError) as e:
        call()
    message = str(e.value)
    assert "\n" not in message, message
    assert str(path) in message, message
    for pattern in patterns:
        assert re.search(pattern, message), (pattern, message)
    return message


# -- hand-made datasets -------------------------------------------------------------------------
def _record(**changes: Any) -> dict[str, Any]:
    """A valid OPV2V frame record (one car), with ``changes`` applied."""
    record = {"lidar_pose": [10.0, 5.0, 1.7, 0.0, 30.0, 0.0], "true_ego_pos": [10.0, 5.0, 0.0, 0.0, 30.0, 0.0],
              "vehicles": {7: {"location": [14.0, 5.0, 0.8], "center": [0.0, 0.0, 0.0], "extent": [2.0, 1.0, 0.8],
                               "angle": [0.0, 10.0, 0.0], "obj_type": "Car"}}}
    record.update(changes)
    return record


def _opv2v(tmp: Path, agents: tuple[str, ...] = ("6", "9"), frames: tuple[str, ...] = ("000000", "000001"),
           record: dict[str, Any] | None = None, protocol: str | None = None) -> Path:
    """``tmp/opv2v``: split ``test``, scenario ``scen``, ``agents`` x ``frames`` of ``record``."""
    root = tmp / "opv2v"
    for agent in agents:
        folder = root / "test" / "scen" / agent
        folder.mkdir(parents=True)
        for frame in frames:
            (folder / f"{frame}.yaml").write_text(yaml.safe_dump(record or _record()))
            (folder / f"{frame}.pcd").write_bytes(encode_pcd(POINTS))
    if protocol is not None:
        (root / "test" / "scen" / "data_protocol.yaml").write_text(protocol)
    return root


def _opv2v_frame(root: Path) -> Any:
    return OPV2VDataset(root, "test").frame(0, 0)


def _agent_yaml(root: Path, agent: str = "6", frame: str = "000000") -> Path:
    return root / "test" / "scen" / agent / f"{frame}.yaml"


I3 = np.identity(3).tolist()
BOX = np.array([[110.0, 50.0, 0.8, 4.0, 2.0, 1.6, 0.3]])


def _dair_files() -> dict[str, Any]:
    """The JSON files of a valid one-pair DAIR-V2X-C folder (path -> content)."""
    return {
        "cooperative/data_info.json": [{
            "vehicle_pointcloud_path": "vehicle-side/velodyne/000000.pcd",
            "infrastructure_pointcloud_path": "infrastructure-side/velodyne/050000.pcd",
            "cooperative_label_path": "cooperative/label_world/000000.json",
            "system_error_offset": {"delta_x": 0.0, "delta_y": 0.0}}],
        "cooperative/label_world/000000.json": [{"type": "Car", "world_8_points": boxes_to_corners(BOX)[0].tolist()}],
        "vehicle-side/data_info.json": [{"pointcloud_path": "velodyne/000000.pcd",
                                         "pointcloud_timestamp": "1626000000000000", "batch_id": "0"}],
        "vehicle-side/calib/lidar_to_novatel/000000.json": {"transform": {"rotation": I3,
                                                                          "translation": [[0.0], [0.0], [0.0]]}},
        "vehicle-side/calib/novatel_to_world/000000.json": {"rotation": I3, "translation": [[100.0], [50.0], [1.7]]},
        "infrastructure-side/calib/virtuallidar_to_world/050000.json": {"rotation": I3,
                                                                        "translation": [[120.0], [40.0], [5.5]]},
    }


def _dair(tmp: Path, edit: Callable[[dict[str, Any]], None] | None = None, raw: dict[str, str] | None = None) -> Path:
    """``tmp/a/dair`` from :func:`_dair_files` after ``edit`` (``raw``: files written as given)."""
    root = tmp / "a" / "dair"
    files = _dair_files()
    if edit is not None:
        edit(files)
    for rel, content in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(json.dumps(content))
    for rel, text in (raw or {}).items():
        (root / rel).write_text(text)
    for rel in ("vehicle-side/velodyne/000000.pcd", "infrastructure-side/velodyne/050000.pcd"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(encode_pcd(POINTS, style="dair"))
    return root


def _pair(files: dict[str, Any]) -> dict[str, Any]:
    return files["cooperative/data_info.json"][0]


COOP = "cooperative/data_info.json"


def test_the_hand_made_datasets_load(tmp_path: Path) -> None:
    """The control (passes on the old code too): the fixtures are valid."""
    frame = _opv2v_frame(_opv2v(tmp_path))
    assert frame.num_agents == 2 and frame.object_ids.tolist() == [7]
    np.testing.assert_allclose(frame.agent_sensor_heights, [1.7, 1.7])
    pair = DAIRV2XDataset(_dair(tmp_path)).frame(0, 0)
    assert pair.num_objects == 1 and pair.agent_types.tolist() == ["cav", "rsu"]


# -- family 2: paths escape their roots -----------------------------------------------------------
def test_opv2v_agent_folder_symlinked_outside_the_root_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, agents=("6",))
    outside = _opv2v(tmp_path / "elsewhere", agents=("9",)) / "test" / "scen" / "9"
    (root / "test" / "scen" / "9").symlink_to(outside, target_is_directory=True)
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen" / "9", "agent folder", "leads outside the root")


def test_opv2v_frame_file_symlinked_outside_the_root_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path)
    stolen = tmp_path / "secret.pcd"
    stolen.write_bytes(encode_pcd(POINTS))
    pcd = root / "test" / "scen" / "9" / "000000.pcd"
    pcd.unlink()
    pcd.symlink_to(stolen)
    _refused(lambda: _opv2v_frame(root), pcd, "point cloud file", "leads outside the root")


def test_dair_absolute_pointcloud_path_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.pcd"
    outside.write_bytes(encode_pcd(POINTS, style="dair"))
    root = _dair(tmp_path, lambda f: _pair(f).update(vehicle_pointcloud_path=str(outside)))
    _refused(lambda: DAIRV2XDataset(root), root / COOP, r"field '\[0\]\.vehicle_pointcloud_path'", "absolute path")


def test_dair_label_path_climbing_out_of_the_root_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.json").write_text(json.dumps([]))  # what ../../x.json reaches from tmp/a/dair
    root = _dair(tmp_path, lambda f: _pair(f).update(cooperative_label_path="../../x.json"))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / COOP, r"field '\[0\]\.cooperative_label_path'",
             "leads outside the root")


def test_dair_calibration_symlinked_outside_the_root_is_refused(tmp_path: Path) -> None:
    root = _dair(tmp_path)
    calib = root / "vehicle-side/calib/novatel_to_world/000000.json"
    (tmp_path / "calib.json").write_text(calib.read_text())
    calib.unlink()
    calib.symlink_to(tmp_path / "calib.json")
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), calib, "calibration file", "leads outside the root")


def test_contained_refuses_escapes_and_keeps_links_within(tmp_path: Path) -> None:
    from hydra_env.core.paths import PathEscapeError, contained

    root = tmp_path.resolve() / "contained"
    (root / "a").mkdir(parents=True)
    link = root / "b"
    link.symlink_to(root / "a", target_is_directory=True)
    assert contained(root, "b/x.json", "file") == root / "b/x.json"  # a link inside the root is fine
    assert contained(root, Path("a") / ".." / "a" / "y", "file") == root / "a/../a/y"
    for rel, rule in (("/etc/passwd", "absolute"), ("../x", "outside"), ("a/../../x", "outside"), ("", "usable"),
                      ("a\x00b", "usable"), (7, "not a path")):
        with pytest.raises(PathEscapeError, match=rule) as e:
            contained(root, rel, "file")  # type: ignore[arg-type]
        assert "\n" not in str(e.value)


# -- family 4: pcd headers that lie ------------------------------------------------------------------
def _pcd(tmp: Path, data: bytes) -> Path:
    path = tmp / "cloud.pcd"
    path.write_bytes(data)
    return path


def _header_set(data: bytes, key: bytes, value: bytes) -> bytes:
    """``data`` with its header line ``KEY ...`` replaced by ``KEY value``."""
    return re.sub(rb"^" + key + rb" [^\n]*$", key + b" " + value, data, count=1, flags=re.M)


@pytest.mark.parametrize("points", [128, 32, 10**8], ids=["doubled", "halved", "1e8"])
def test_pcd_points_that_lie_about_the_body_are_refused(tmp_path: Path, points: int) -> None:
    data = encode_pcd(POINTS, style="dair")  # 64 points, a 1 KiB body
    data = _header_set(_header_set(data, b"WIDTH", str(points).encode()), b"POINTS", str(points).encode())
    path = _pcd(tmp_path, data)
    if points > 2**24:  # refused from the header alone, before the body is looked at
        _refused(lambda: read_pcd(path), path, "header field WIDTH", "at most 16777216 \\(pcd.PCD_MAX_POINTS\\)")
    else:
        _refused(lambda: read_pcd(path), path, "binary body is 1024 bytes", f"POINTS {points}")


def test_pcd_width_times_height_not_points_is_refused(tmp_path: Path) -> None:
    path = _pcd(tmp_path, _header_set(encode_pcd(POINTS, style="dair"), b"HEIGHT", b"2"))
    _refused(lambda: read_pcd(path), path, r"WIDTH 64 x HEIGHT 2 = 128 points but POINTS 64")


def test_pcd_truncated_by_whole_rows_is_refused(tmp_path: Path) -> None:
    path = _pcd(tmp_path, encode_pcd(POINTS, style="dair")[:-5 * 16])
    _refused(lambda: read_pcd(path), path, "binary body is 944 bytes", "POINTS 64")


def test_pcd_ascii_rows_fewer_than_points_are_refused(tmp_path: Path) -> None:
    data = encode_pcd(POINTS[:5], style="dair", encoding="ascii")
    path = _pcd(tmp_path, _header_set(_header_set(data, b"WIDTH", b"10"), b"POINTS", b"10"))
    _refused(lambda: read_pcd(path), path, "ascii body has 5 rows but the header's POINTS is 10")


def test_pcd_integer_coordinates_are_refused(tmp_path: Path) -> None:
    path = _pcd(tmp_path, b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE I I I\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
                          b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3\n4 5 6\n")
    _refused(lambda: read_pcd(path), path, "field 'x' must be a float", "integer coordinates are refused")


def test_pcd_compressed_size_that_lies_is_refused(tmp_path: Path) -> None:
    data = encode_pcd(POINTS, style="dair", encoding="binary_compressed")
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    size, full = np.frombuffer(data[at:at + 8], "<u4")
    lying = data[:at] + np.array([size + 100, full], "<u4").tobytes() + data[at + 8:]
    path = _pcd(tmp_path, lying)
    _refused(lambda: read_pcd(path), path, f"says {size + 100} compressed bytes but {size} follow")


def test_pcd_compressed_claim_beyond_lzf_is_refused_before_decompressing(tmp_path: Path) -> None:
    """The old code refused this too, but only after allocating what the header claimed."""
    data = encode_pcd(POINTS, style="dair", encoding="binary_compressed")
    at = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    n = 10**6
    data = _header_set(_header_set(data[:at], b"WIDTH", str(n).encode()), b"POINTS", str(n).encode())
    path = _pcd(tmp_path, data + np.array([4, 16 * n], "<u4").tobytes() + b"\x00\x00\x00\x00")
    _refused(lambda: read_pcd(path), path, "PCD_LZF_MAX_RATIO")


# -- family 4: YAML / JSON and names that are ambiguous ------------------------------------------------
def test_yaml_duplicate_keys_are_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path)
    path = _agent_yaml(root)
    path.write_text("lidar_pose: [0.0, 0.0, 1.7, 0.0, 0.0, 0.0]\n" + path.read_text())  # lidar_pose twice
    _refused(lambda: _opv2v_frame(root), path, "key 'lidar_pose' appears twice", "duplicate keys are refused")


def test_json_duplicate_keys_are_refused(tmp_path: Path) -> None:
    calib = "vehicle-side/calib/novatel_to_world/000000.json"
    root = _dair(tmp_path, raw={calib: '{"rotation": [[2, 0, 0], [0, 2, 0], [0, 0, 2]], "rotation": '
                                       f'{json.dumps(I3)}, "translation": [[100.0], [50.0], [1.7]]}}'})
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / calib, "key 'rotation' appears twice")


def test_vehicle_ids_0_and_string_0_both_are_refused(tmp_path: Path) -> None:
    car = _record()["vehicles"][7]
    root = _opv2v(tmp_path, record=_record(vehicles={0: car, "0": copy.deepcopy(car)}))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), "field 'vehicles' lists object 0 twice")


def test_agent_folders_6_and_06_both_are_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, agents=("6", "06"))
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen", "agent folders '06' and '6' are both agent 6")


def test_agent_folder_of_non_ascii_digits_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, agents=("6", "\u0669"))  # Arabic-Indic nine: int() reads 9
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen" / "\u0669", "not an agent folder")


def test_frames_1_and_01_both_are_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, frames=("1", "01"))
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen", "frame files '01' and '1' are both frame 1")


def test_non_numeric_frame_stems_are_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, frames=("000000", "abc"))
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen", "abc.yaml: a frame file's name must be its "
             "frame number")


def test_dair_frame_paired_twice_is_refused(tmp_path: Path) -> None:
    root = _dair(tmp_path, lambda f: f[COOP].append(dict(_pair(f))))
    _refused(lambda: DAIRV2XDataset(root), root / COOP, r"pairs vehicle frame '000000' a second time")


def test_dair_object_id_given_twice_is_refused(tmp_path: Path) -> None:
    label = "cooperative/label_world/000000.json"

    def twice(files: dict[str, Any]) -> None:
        box = dict(files[label][0], hydra_id=3)
        files[label] = [box, dict(box)]

    root = _dair(tmp_path, twice)
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / label, r"field '\[1\]\.hydra_id' gives object id 3")


def test_dair_fractional_hydra_id_is_refused_not_truncated(tmp_path: Path) -> None:
    label = "cooperative/label_world/000000.json"
    root = _dair(tmp_path, lambda f: f[label][0].update(hydra_id=1.5))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / label, r"'\[0\]\.hydra_id' must be an int")


# -- family 4: nonsense values ----------------------------------------------------------------------
def test_pose_of_1e308_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, record=_record(lidar_pose=[1e308, 5.0, 1.7, 0.0, 30.0, 0.0]))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), "field 'lidar_pose x, y, z'", "MAX_COORDINATE_M")


def test_extent_of_1e300_is_refused(tmp_path: Path) -> None:
    car = dict(_record()["vehicles"][7], extent=[1e300, 1.0, 0.8])
    root = _opv2v(tmp_path, record=_record(vehicles={7: car}))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), r"field 'vehicles\[7\]\.extent", "MAX_BOX_SIZE_M")


def test_infinite_sensor_height_is_refused(tmp_path: Path) -> None:
    """lidar z -1e308 over a ground of 1e308: the old height was -inf."""
    root = _opv2v(tmp_path, record=_record(lidar_pose=[10.0, 5.0, -1e308, 0.0, 30.0, 0.0],
                                           true_ego_pos=[10.0, 5.0, 1e308, 0.0, 30.0, 0.0]))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), "MAX_COORDINATE_M")


@pytest.mark.parametrize("ground", [float("nan"), float("inf")])
def test_dair_non_finite_ground_is_refused(tmp_path: Path, ground: float) -> None:
    root = _dair(tmp_path, lambda f: _pair(f).update(hydra_env={"ground_z": ground}))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / COOP, r"'\[0\]\.hydra_env\.ground_z' must be a finite")


@pytest.mark.parametrize("dt", [0.0, -0.05])
def test_frame_dt_not_positive_is_refused(tmp_path: Path, dt: float) -> None:
    root = _opv2v(tmp_path, protocol=f"hydra_env:\n  frame_dt: {dt}\n")
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen" / "data_protocol.yaml",
             "field 'hydra_env.frame_dt' must be a period in \\(0, 10\\) seconds")


def test_dair_frame_dt_not_positive_is_refused(tmp_path: Path) -> None:
    root = _dair(tmp_path, lambda f: _pair(f).update(hydra_env={"frame": 1, "frame_dt": -0.1}))
    _refused(lambda: DAIRV2XDataset(root), root / COOP, r"'\[0\]\.hydra_env\.frame_dt' must be a period")


@pytest.mark.parametrize("rotation", [(2 * np.identity(3)).tolist(), np.diag([1.0, 1.0, -1.0]).tolist()],
                         ids=["scaled", "mirror"])
def test_non_orthonormal_calibration_rotation_is_refused(tmp_path: Path, rotation: list) -> None:
    calib = "vehicle-side/calib/novatel_to_world/000000.json"
    root = _dair(tmp_path, lambda f: f[calib].update(rotation=rotation))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / calib, "field 'rotation' must be a rotation matrix",
             "ROTATION_TOLERANCE")


@pytest.mark.parametrize("shape", ["collapsed", "upside_down"])
def test_degenerate_box_is_refused(tmp_path: Path, shape: str) -> None:
    label = "cooperative/label_world/000000.json"
    corners = boxes_to_corners(BOX)[0]
    corners = np.repeat(corners[:1], 8, axis=0) if shape == "collapsed" else corners[[4, 5, 6, 7, 0, 1, 2, 3]]
    root = _dair(tmp_path, lambda f: f[label][0].update(world_8_points=corners.tolist()))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / label, r"'\[0\]\.world_8_points' must give box sizes",
             "MIN_BOX_SIZE_M")


def test_float_microsecond_timestamp_is_refused_not_truncated(tmp_path: Path) -> None:
    info = "vehicle-side/data_info.json"
    root = _dair(tmp_path, lambda f: f[info][0].update(pointcloud_timestamp=1626000000000000.5))
    _refused(lambda: DAIRV2XDataset(root), root / info, "pointcloud_timestamp", "an int or a string of ASCII digits")


def test_dair_batch_id_of_non_ascii_digits_is_a_name(tmp_path: Path) -> None:
    """``'²'.isdigit()`` is True and ``int('²')`` raised; now a batch id is numeric only in ASCII
    digits, any other string a name (documented: sequences are ordered numeric ids first)."""
    root = _dair(tmp_path, lambda f: f["vehicle-side/data_info.json"][0].update(batch_id="\u00b2"))
    assert DAIRV2XDataset(root).sequence_names == ("\u00b2",)


# -- family 5: alias bombs and deep nesting -----------------------------------------------------------
def test_yaml_alias_in_a_pose_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path)
    path = _agent_yaml(root)
    text = path.read_text()
    path.write_text("lidar_pose: &p [10.0, 5.0, 1.7, 0.0, 30.0, 0.0]\ntrue_ego_pos: *p\n"
                    + "\n".join(line for line in text.splitlines() if not line.startswith(("lidar_pose", "true_ego_pos"))
                                and not line.startswith("- ")))
    _refused(lambda: _opv2v_frame(root), path, "anchor '&p' at line 1", "anchors and aliases are refused")


def test_yaml_alias_bomb_in_an_extent_is_refused(tmp_path: Path) -> None:
    """Kept small (240 numbers), which the old code refused as not 3 numbers; a real bomb (10 levels)
    would have been expanded by its array conversion first."""
    root = _opv2v(tmp_path)
    path = _agent_yaml(root)
    bomb = "a: &a [1.0, 1.0, 1.0]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\nc: &c [*b, *b, *b, *b, *b, *b, *b, *b]\n"
    record = yaml.safe_dump(_record()).replace("extent:\n    - 2.0\n    - 1.0\n    - 0.8", "extent: *c")
    assert "extent: *c" in record
    path.write_text(bomb + record)
    _refused(lambda: _opv2v_frame(root), path, "YAML anchors and aliases are refused")


def test_billion_laughs_in_the_protocol_file_is_refused(tmp_path: Path) -> None:
    levels = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    levels += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    root = _opv2v(tmp_path, protocol="lol:\n" + "".join(f"  {line}\n" for line in levels))
    _refused(lambda: OPV2VDataset(root, "test"), root / "test" / "scen" / "data_protocol.yaml", "anchor '&a0'")


def test_yaml_nested_deeper_than_the_bound_is_refused(tmp_path: Path) -> None:
    root = _opv2v(tmp_path)
    path = _agent_yaml(root)
    path.write_text(path.read_text() + "junk: " + "[" * 40 + "1" + "]" * 40 + "\n")
    _refused(lambda: _opv2v_frame(root), path, "nested more than 32 deep", "METADATA_MAX_DEPTH")


@pytest.mark.parametrize("depth", [40, 100_000])
def test_json_nested_deeper_than_the_bound_is_refused(tmp_path: Path, depth: int) -> None:
    """40 levels were accepted; 100000 were a raw RecursionError."""
    text = json.dumps(_dair_files()[COOP])[:-2] + ', "junk": ' + "[" * depth + "]" * depth + "}]"
    root = _dair(tmp_path, raw={COOP: text})
    _refused(lambda: DAIRV2XDataset(root), root / COOP, "nested more than 32 deep", "METADATA_MAX_DEPTH")


# -- family 6: raw errors where a clear one is documented --------------------------------------------
def test_dair_ground_z_low_is_a_clear_error(tmp_path: Path) -> None:
    root = _dair(tmp_path, lambda f: _pair(f).update(hydra_env={"ground_z": "low"}))
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / COOP, r"'\[0\]\.hydra_env\.ground_z' must be a finite",
             "'low'")


def test_yaml_integer_too_large_for_a_float_is_a_clear_error(tmp_path: Path) -> None:
    root = _opv2v(tmp_path, record=_record(lidar_pose=[10**400, 5.0, 1.7, 0.0, 30.0, 0.0]))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), "field 'lidar_pose' must be finite",
             "no integer too large for a float")


def test_yaml_integer_too_long_to_parse_is_a_clear_error(tmp_path: Path) -> None:
    root = _opv2v(tmp_path)
    path = _agent_yaml(root)
    path.write_text(path.read_text() + "junk: " + "7" * 5000 + "\n")
    _refused(lambda: _opv2v_frame(root), path, "not a readable yaml file", "4300 digits")


def test_yaml_object_id_beyond_int64_is_a_clear_error(tmp_path: Path) -> None:
    """2**64 is a float exactly, so the old check passed it on to an int64 array: an OverflowError."""
    root = _opv2v(tmp_path, record=_record(vehicles={2**64: _record()["vehicles"][7]}))
    _refused(lambda: _opv2v_frame(root), _agent_yaml(root), "field 'vehicles \\(an object id\\)' must be an int")


def test_json_integer_too_large_for_a_float_is_a_clear_error(tmp_path: Path) -> None:
    label = "cooperative/label_world/000000.json"

    def huge(files: dict[str, Any]) -> None:
        files[label][0]["world_8_points"][0][0] = 10**400

    root = _dair(tmp_path, huge)
    _refused(lambda: DAIRV2XDataset(root).frame(0, 0), root / label, r"'\[0\]\.world_8_points' must be finite")
    root2 = _dair(tmp_path / "2", lambda f: _pair(f)["system_error_offset"].update(delta_x=10**400))
    _refused(lambda: DAIRV2XDataset(root2), root2 / COOP, r"system_error_offset\.delta_x' must be a finite number")


def test_loaders_read_valid_files_as_before(tmp_path: Path) -> None:
    """The control (passes on the old code too): floats, exponents, nested lists, unicode keys."""
    path = tmp_path / "ok.yaml"
    path.write_text("a: 1e-5\nb: [2E3, .5, -3.0e+2]\nc: {x: [1, 2], y: ok}\n")
    assert load_yaml(path) == {"a": 1e-5, "b": [2000.0, 0.5, -300.0], "c": {"x": [1, 2], "y": "ok"}}
    path = tmp_path / "ok.json"
    path.write_text(json.dumps({"a": [[1.5, 2], {"b": None}], "\u00e9": 1}))
    assert load_json(path) == {"a": [[1.5, 2], {"b": None}], "\u00e9": 1}
