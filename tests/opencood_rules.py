"""OpenCOOD's and HEAL's reading rules, re-implemented from their source for the conformance tests
(issue 32), independently of hydra-env's readers and writers: what those tools would make of a folder.

Each rule names where it comes from (OpenCOOD ``31ba160``, HEAL ``96812ed``, Open3D 0.17-0.20):

* :func:`cav_order` -- ``basedataset.py`` (OpenCOOD; HEAL's ``opv2v_basedataset.py`` at test time):
  CAV folders ``sorted()`` as strings, only the first moved to the end when negative
  (``if int(cav_list[0]) < 0: cav_list = cav_list[1:] + [cav_list[0]]``), cut at ``max_cav``
  (``if j > self.max_cav - 1: break``); the first is the ego.
* :func:`timestamps` -- yaml files of a CAV folder ``sorted()`` as strings, ``additional`` skipped,
  the stem the timestamp key.
* :func:`open3d_intensity` -- ``pcd_utils.pcd_to_np``: ``o3d.io.read_point_cloud`` then
  ``colors[:, 0]``: the legacy reader sees colours only in a field named ``rgb`` / ``rgba``; in
  binary the red byte is byte 2 of the packed 4 bytes, in ascii the value is parsed by its TYPE
  (``U`` an unsigned integer, ``F`` a float whose bits are the bytes); red / 255.
* :func:`object_ids` -- ``intermediate_fusion_dataset``: the ego's listing first, then each CAV's in
  order, the first listing of an id wins (``object_id_stack.index(x)``).
* :func:`heal_dair_split` / :func:`heal_dair_paths` / :func:`pypcd_intensity` -- HEAL's and CoAlign's
  ``dairv2x_basedataset.py``: a split json that is a list of vehicle frame ids, the labels read from
  ``label_world`` and ``label_world_backup``, ``label/lidar`` and ``label/lidar_backup``, intensity
  ``pc_data["intensity"] / 256.0`` (``pcd_utils.read_pcd``, pypcd).
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

PCL_NUMPY = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
             ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4"}


def cav_order(scenario: Path, max_cav: int = 5) -> list[str]:
    """The CAV folders OpenCOOD reads, in its order; the first is its ego."""
    cav_list = sorted(x for x in os.listdir(scenario) if (scenario / x).is_dir())
    if int(cav_list[0]) < 0:
        cav_list = cav_list[1:] + [cav_list[0]]
    return cav_list[:max_cav]


def timestamps(cav: Path) -> list[str]:
    """The timestamp keys of a CAV folder, in OpenCOOD's order."""
    return [x.removesuffix(".yaml") for x in sorted(os.listdir(cav)) if x.endswith(".yaml") and "additional" not in x]


def _header(raw: bytes) -> tuple[dict[str, list[str]], int]:
    entries, pos = {}, 0
    while True:
        end = raw.index(b"\n", pos)
        line = raw[pos:end].decode("ascii").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            return entries, pos


def open3d_intensity(path: Path) -> np.ndarray | None:
    """``colors[:, 0]`` of Open3D's legacy reader (None when it finds no colour field)."""
    raw = path.read_bytes()
    h, body = _header(raw)
    names, types, sizes = h["FIELDS"], [t.upper() for t in h["TYPE"]], [int(s) for s in h["SIZE"]]
    colour = next((i for i, n in enumerate(names) if n in ("rgb", "rgba")), None)
    if colour is None:
        return None
    n = int(h["POINTS"][0])
    if h["DATA"][0] == "binary":
        row = sum(sizes)
        offset = sum(sizes[:colour])
        red = np.frombuffer(raw, np.uint8, count=n * row, offset=body).reshape(n, row)[:, offset + 2]
        return red.astype(np.float64) / 255.0
    if h["DATA"][0] != "ascii":
        raise NotImplementedError(h["DATA"][0])
    reds = []
    for line in raw[body:].decode("ascii").splitlines():
        if not line.strip():
            continue
        token = line.split()[colour]
        if types[colour] == "U":
            packed = int(token)
        elif types[colour] == "F":
            packed = struct.unpack("<I", struct.pack("<f", float(token)))[0]
        else:
            packed = int(token) & 0xFFFFFFFF
        reds.append((packed >> 16) & 255)
    return np.array(reds, dtype=np.float64) / 255.0


def pypcd_intensity(path: Path) -> np.ndarray:
    """HEAL's ``read_pcd(...)[:, 3]``: the field named ``intensity`` over 256 (binary or ascii)."""
    raw = path.read_bytes()
    h, body = _header(raw)
    names = h["FIELDS"]
    dtype = np.dtype([(nm, PCL_NUMPY[(t.upper(), int(s))]) for nm, t, s in zip(names, h["TYPE"], h["SIZE"])])
    n = int(h["POINTS"][0])
    if h["DATA"][0] == "binary":
        rows = np.frombuffer(raw, dtype, count=n, offset=body)
    else:
        rows = np.loadtxt(raw[body:].decode("ascii").splitlines(), dtype=dtype, delimiter=" ", ndmin=1)
    return rows["intensity"].astype(np.float32) / np.float32(256.0)


def _vehicle_ids(yaml_path: Path) -> list[int]:
    import yaml

    record = yaml.safe_load(yaml_path.read_text())
    return [int(k) for k in (record.get("vehicles") or {})]


def object_ids(scenario: Path, stem: str, max_cav: int = 5) -> list[int]:
    """The frame's object ids in OpenCOOD's stacking order (ego first, first listing wins)."""
    stack: list[int] = []
    for cav in cav_order(scenario, max_cav):
        stack += _vehicle_ids(scenario / cav / f"{stem}.yaml")
    return [stack[i] for i in sorted({stack.index(x) for x in set(stack)})]


def heal_dair_split(root: Path, name: str) -> list[str]:
    """HEAL's ``split_info = read_json(split_dir)``, indexed by position: vehicle frame ids."""
    info = json.loads((root / name).read_text())
    assert isinstance(info, list) and all(isinstance(v, str) for v in info), "HEAL indexes a list of frame ids"
    return info


def heal_dair_paths(root: Path, veh_frame_id: str) -> list[Path]:
    """The files HEAL's ``retrieve_base_data`` opens for one vehicle frame (labels, calibration, clouds)."""
    infos = {Path(p["vehicle_image_path"]).name.replace(".jpg", ""): p
             for p in json.loads((root / "cooperative" / "data_info.json").read_text())}
    frame = infos[veh_frame_id]
    inf_id = Path(frame["infrastructure_image_path"]).name.replace(".jpg", "")
    return [root / "vehicle-side/calib/lidar_to_novatel" / f"{veh_frame_id}.json",
            root / "vehicle-side/calib/novatel_to_world" / f"{veh_frame_id}.json",
            root / "infrastructure-side/calib/virtuallidar_to_world" / f"{inf_id}.json",
            root / frame["cooperative_label_path"].replace("label_world", "label_world_backup"),
            root / frame["cooperative_label_path"],
            root / "vehicle-side/label/lidar_backup" / f"{veh_frame_id}.json",
            root / "vehicle-side/label/lidar" / f"{veh_frame_id}.json",
            root / "infrastructure-side/label/virtuallidar" / f"{inf_id}.json",
            root / frame["vehicle_pointcloud_path"], root / frame["infrastructure_pointcloud_path"]]
