"""``DAIRV2XDataset``: DAIR-V2X-C (cooperative vehicle-infrastructure) on disk as a frame source.

Layout (HEAL / CoAlign's ``dairv2x`` datasets)::

    ROOT/cooperative/data_info.json            pairs: vehicle_pointcloud_path, infrastructure_pointcloud_path,
                                               cooperative_label_path, system_error_offset {delta_x, delta_y}
    ROOT/cooperative/label_world/<veh id>.json world-frame boxes: type, world_8_points (8 x 3)
    ROOT/vehicle-side/data_info.json           per frame: pointcloud_path, pointcloud_timestamp, batch_id
    ROOT/vehicle-side/velodyne/<id>.pcd        x y z intensity (0-255)
    ROOT/vehicle-side/calib/lidar_to_novatel/<id>.json     {"transform": {"rotation", "translation"}}
    ROOT/vehicle-side/calib/novatel_to_world/<id>.json     {"rotation", "translation"}
    ROOT/infrastructure-side/velodyne/<id>.pcd, calib/virtuallidar_to_world/<id>.json, data_info.json

* **Agents**: two per frame, the vehicle (the ego, type ``"cav"``, id ``VEHICLE_ID``) and the
  infrastructure LiDAR (``"rsu"``, id ``INFRASTRUCTURE_ID``).
* **Poses**: vehicle ``novatel_to_world . lidar_to_novatel`` (HEAL's
  ``veh_side_rot_and_trans_to_trasnformation_matrix``); infrastructure ``virtuallidar_to_world``
  with the pair's ``system_error_offset`` added to its x, y translation (HEAL's
  ``inf_side_rot_and_trans_to_trasnformation_matrix``); projected to SE(2) with z kept and the
  points levelled (:func:`~hydra_env.data.formats.geometry.level_matrix`).
* **Sensor heights**: LiDAR z minus the ground's z, the ground being the median bottom of the
  frame's labelled boxes (objects stand on the road), or ``DEFAULT_HEIGHTS`` without labels.
* **Objects**: ``cooperative/label_world`` (boxes from ``world_8_points``), ids their position in
  the file (DAIR-V2X-C has no track ids); labels by :mod:`~hydra_env.data.formats.classes`.
* **Sequences**: pairs grouped by the vehicle frame's ``batch_id`` (one sequence when absent),
  ordered by vehicle timestamp; timestamps relative to the sequence's first frame, in seconds.
* **Hit ids**: the cloud's ``hit_id`` field when present, else the points inside the
  cooperative boxes.
* ``split``: None for every pair, or a JSON list of vehicle frame ids (HEAL's ``train.json`` /
  ``val.json``).
* **Intensity**: the ``intensity`` field over :data:`INTENSITY_SCALE` (256), as HEAL reads it.

hydra-env's exporter adds, per pair, a ``hydra_env`` mapping (``vehicle_id``,
``infrastructure_id``, ``ground_z``, ``frame``, ``frame_dt``) and per box a ``hydra_id``; when
present they give the agents' and objects' world ids, the ground and the timestamps exactly.

Every file named (``*_path`` fields, the calibration, label and info files) must stay inside
``root`` once symlinks are resolved (:func:`~hydra_env.data.formats.recorded.inside`): an absolute
``vehicle_pointcloud_path`` or a ``cooperative_label_path`` of ``../../x.json`` is refused. Read
strictly too, each refusal a :class:`DatasetFormatError` naming the file and the field:
``pointcloud_timestamp`` an int or a string of ASCII digits (a float would be truncated), a frame
listed once per file, ``hydra_id`` and the extension's ids integers (each object id once),
``ground_z`` a number, ``frame_dt`` a period in ``(0, MAX_FRAME_DT_S)``; positions, translations,
offsets and corners within ``fields.MAX_COORDINATE_M``; calibration rotations rotations to
``geometry.ROTATION_TOLERANCE``; boxes of sizes in ``[MIN_BOX_SIZE_M, MAX_BOX_SIZE_M]``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.core.checks import INT64_MAX, is_int
from hydra_env.data.formats import fields
from hydra_env.data.formats.classes import label_of
from hydra_env.data.formats.errors import DatasetFormatError, format_error
from hydra_env.data.formats.geometry import ROTATION_TOLERANCE, corners_to_boxes, level_matrix, rotation_defect
from hydra_env.data.formats.opv2v import EXTENSION_KEY
from hydra_env.data.formats.pcd import PointCloudData, read_pcd
from hydra_env.data.formats.recorded import (ALL_DOMAINS, AgentRecord, BoxMargins, RecordedDataset, RecordedFrame,
                                             assemble_frame, inside)
from hydra_env.data.formats.yaml_io import load_json

__all__ = ["DAIRV2XDataset", "DAIR_SPLITS", "DEFAULT_HEIGHTS", "INFRASTRUCTURE_ID", "INTENSITY_SCALE", "VEHICLE_ID"]

VEHICLE_ID = -2
"""World id of the vehicle-side agent when the pair records none (not an object id: objects count from 0)."""
INFRASTRUCTURE_ID = -3
"""World id of the infrastructure-side agent when the pair records none."""
DEFAULT_HEIGHTS = {"cav": 1.7, "rsu": 5.5}
INTENSITY_SCALE = 256.0
"""DAIR-V2X's clouds hold intensity 0-255; HEAL's, CoAlign's and DAIR-V2X's own ``read_pcd`` divide it by
256 (``pc_data["intensity"] / 256.0``), and so does our reader; our exporter writes ``256 x`` the
intensity, so that it reads back exactly (a power of two)."""
DAIR_SPLITS = ("train", "val")
"""HEAL's split files, ``<root>/train.json`` and ``<root>/val.json``: lists of vehicle frame ids."""
"""Sensor heights (m) used for a frame without labelled boxes to find the ground by."""

_ASCII_DIGITS = re.compile(r"[0-9]+")


@dataclass(frozen=True)
class _Pair:
    """One cooperative frame: the vehicle's and the infrastructure's files, the labels and what the
    pair's ``hydra_env`` extension gives (agent ids, ground, timestamp), all checked."""

    entry: int
    vehicle_id: str
    infra_id: str
    vehicle_pcd: Path
    infra_pcd: Path
    label: Path
    offset: tuple[float, float]
    timestamp_us: int
    batch: str
    agent_ids: tuple[int, int]
    ground_z: float | None
    timestamp: float | None


def _stem(path: str) -> str:
    return Path(path).name.rsplit(".", 1)[0]


def _batch_key(batch: str) -> tuple[int, int, str, str]:
    """Numeric batch ids in numeric order (compared as digit strings: no ``int`` of a 5000-digit id),
    then the others by name."""
    if _ASCII_DIGITS.fullmatch(batch):
        digits = batch.lstrip("0")
        return (0, len(digits), digits, batch)
    return (1, 0, "", batch)


class DAIRV2XDataset(RecordedDataset):
    """Frames of a DAIR-V2X-C folder (module docstring); errors name the file, field and value."""

    format_name = "dair"

    def __init__(self, root: str | os.PathLike[str], split: str | os.PathLike[str] | None = None,
                 domains: tuple[str, ...] = ALL_DOMAINS, cache_frames: int = 8,
                 margins: BoxMargins = BoxMargins()) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetFormatError(f"{self.root}: DAIR-V2X-C root is not a folder", self.root)
        coop_info = self.root / "cooperative" / "data_info.json"
        if not coop_info.exists():  # present but not a regular file: load_json names what it is
            raise DatasetFormatError(f"{coop_info}: file is missing (is {self.root} a DAIR-V2X-C cooperative "
                                     "folder? it needs cooperative/, vehicle-side/ and infrastructure-side/)", coop_info)
        self.margins = margins
        wanted = None if split is None else self._split(Path(split))
        vehicle_info = self._side_info("vehicle-side")
        pairs = []
        entries = load_json(inside(self.root, "cooperative/data_info.json", "cooperative info file"))
        if not isinstance(entries, list):
            raise format_error(coop_info, "must hold a list of frame pairs", None, type(entries).__name__)
        seen: dict[str, int] = {}
        for k, e in enumerate(entries):
            pair = self._pair(k, e, coop_info, vehicle_info)
            if pair.vehicle_id in seen:
                raise format_error(coop_info, f"pairs vehicle frame {pair.vehicle_id!r} a second time (first in "
                                              f"[{seen[pair.vehicle_id]}]): each frame once", f"[{k}].vehicle_pointcloud_path")
            seen[pair.vehicle_id] = k
            if wanted is None or pair.vehicle_id in wanted:
                pairs.append(pair)
        if not pairs:
            raise DatasetFormatError(f"{coop_info}: no frame pairs" + ("" if wanted is None else f" in split {split}"),
                                     coop_info)
        groups: dict[str, list[_Pair]] = {}
        for p in pairs:
            groups.setdefault(p.batch, []).append(p)
        order = sorted(groups, key=_batch_key)
        self.sequences = tuple(tuple(sorted(groups[b], key=lambda p: (p.timestamp_us, p.vehicle_id))) for b in order)
        self._init_source([len(s) for s in self.sequences], order, domains, cache_frames)

    # -- index --------------------------------------------------------------------------------
    @staticmethod
    def _split(path: Path) -> set[str]:
        ids = load_json(path)
        if not isinstance(ids, list) or not all(isinstance(i, str) or (is_int(i) and abs(i) <= INT64_MAX) for i in ids):
            raise format_error(path, "must hold a list of vehicle frame ids (strings or ints)", None, ids)
        return {str(i) for i in ids}

    def _side_info(self, side: str) -> dict[str, Mapping[str, Any]]:
        """``frame id -> entry`` of a side's ``data_info.json`` ({} when the file is absent); each
        frame listed once."""
        path = self.root / side / "data_info.json"
        if not path.exists():  # a FIFO or directory there is reported by load_json, not skipped
            return {}
        entries = load_json(inside(self.root, f"{side}/data_info.json", "side info file"))
        if not isinstance(entries, list):
            raise format_error(path, "must hold a list of frames", None, type(entries).__name__)
        out: dict[str, Mapping[str, Any]] = {}
        for k, e in enumerate(entries):
            pcd = fields.string(fields.require(e, "pointcloud_path", path, f"[{k}].pointcloud_path"), path,
                                f"[{k}].pointcloud_path")
            if _stem(pcd) in out:
                raise format_error(path, f"lists frame {_stem(pcd)!r} a second time: each frame once",
                                   f"[{k}].pointcloud_path", pcd)
            out[_stem(pcd)] = e
        return out

    def _path_field(self, e: Mapping[str, Any], key: str, default: str | None, path: Path, name: str,
                    what: str) -> tuple[str, Path]:
        """A pair's ``*_path`` field (``default`` when absent, if given): a string naming a file inside
        the root; ``(as written, the path)``."""
        field = f"{name}.{key}"
        value = fields.string(fields.require(e, key, path, field, default=default or fields.MISSING), path, field)
        return value, inside(self.root, value, what, path, field)

    def _pair(self, k: int, e: Any, path: Path, vehicle_info: Mapping[str, Mapping[str, Any]]) -> _Pair:
        name = f"[{k}]"
        fields.mapping(e, path, name)
        vpath, vehicle_pcd = self._path_field(e, "vehicle_pointcloud_path", None, path, name, "vehicle point cloud")
        ipath, infra_pcd = self._path_field(e, "infrastructure_pointcloud_path", None, path, name,
                                            "infrastructure point cloud")
        vid = _stem(vpath)
        _, label = self._path_field(e, "cooperative_label_path", f"cooperative/label_world/{vid}.json", path, name,
                                    "label file")
        off = fields.mapping(e.get("system_error_offset") or {"delta_x": 0.0, "delta_y": 0.0}, path,
                             f"{name}.system_error_offset")
        offset = tuple(fields.number(off.get(key, 0.0), path, f"{name}.system_error_offset.{key}",
                                     fields.MAX_COORDINATE_M, "MAX_COORDINATE_M") for key in ("delta_x", "delta_y"))
        info = vehicle_info.get(vid, {})
        side_info = self.root / "vehicle-side" / "data_info.json"
        stamp_us = fields.integer(info.get("pointcloud_timestamp", 0), side_info,
                                  f"{vid}.pointcloud_timestamp (microseconds)", 0, INT64_MAX, strings=True)
        batch = info.get("batch_id", "0")
        if is_int(batch):
            batch = str(fields.integer(batch, side_info, f"{vid}.batch_id"))
        batch = fields.string(batch, side_info, f"{vid}.batch_id")
        agent_ids, ground_z, timestamp = self._extension(e, path, name)
        for p in (vehicle_pcd, infra_pcd):
            try:
                problem = None if p.is_file() else "is missing" if not p.exists() else "is not a regular file"
            except OSError as exc:  # a folder on the way that cannot be read
                problem = f"cannot be checked ({exc.strerror or exc})"
            if problem is not None:
                raise DatasetFormatError(f"{p}: point cloud file {problem} (listed in {path} {name})", p)
        return _Pair(k, vid, _stem(ipath), vehicle_pcd, infra_pcd, label, (offset[0], offset[1]), stamp_us, batch,
                     agent_ids, ground_z, timestamp)

    @staticmethod
    def _extension(e: Mapping[str, Any], path: Path, name: str) -> tuple[tuple[int, int], float | None, float | None]:
        """A pair's ``hydra_env`` mapping, checked: ``((vehicle id, infrastructure id), ground z or None,
        timestamp or None)`` (the timestamp ``round(frame x frame_dt, 9)`` when both are given)."""
        where = f"{name}.{EXTENSION_KEY}"
        ext = fields.mapping(e.get(EXTENSION_KEY) or {}, path, where)
        ids = (fields.integer(ext.get("vehicle_id", VEHICLE_ID), path, f"{where}.vehicle_id"),
               fields.integer(ext.get("infrastructure_id", INFRASTRUCTURE_ID), path, f"{where}.infrastructure_id"))
        ground = ext.get("ground_z")
        ground_z = None if ground is None else fields.number(ground, path, f"{where}.ground_z",
                                                             fields.MAX_COORDINATE_M, "MAX_COORDINATE_M")
        timestamp = None
        if "frame" in ext and "frame_dt" in ext:
            frame = fields.integer(ext["frame"], path, f"{where}.frame", 0, fields.MAX_FRAME_NUMBER)
            timestamp = round(frame * fields.frame_dt(ext["frame_dt"], path, f"{where}.frame_dt"), 9)
        return ids, ground_z, timestamp

    # -- frames -------------------------------------------------------------------------------
    def _read_frame(self, sequence: int, index: int) -> RecordedFrame:
        pair = self.sequences[sequence][index]
        first = self.sequences[sequence][0]
        ids, labels, boxes = self._labels(pair.label)
        ground = pair.ground_z
        if ground is None and len(boxes):
            ground = float(np.median(boxes[:, 2] - boxes[:, 5] / 2))
        vehicle = self._vehicle_matrix(pair.vehicle_id)
        infra = self._infra_matrix(pair.infra_id, pair.offset)
        agents = []
        for matrix, pcd, agent_type, agent_id in ((vehicle, pair.vehicle_pcd, "cav", pair.agent_ids[0]),
                                                  (infra, pair.infra_pcd, "rsu", pair.agent_ids[1])):
            pose, z, level = level_matrix(matrix)
            g = z - DEFAULT_HEIGHTS[agent_type] if ground is None else float(ground)
            agents.append(AgentRecord(agent_id, agent_type, pose, z, g, level, _normalised(read_pcd(pcd)), None))
        if pair.timestamp is not None:
            timestamp = pair.timestamp
        else:
            timestamp = (pair.timestamp_us - first.timestamp_us) / 1e6
        return assemble_frame(sequence, index, timestamp, agents, ids, labels, boxes, self.margins)

    def _labels(self, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids, labels, world boxes)`` of a ``label_world`` file (ignored types dropped); each id
        once, every box of sizes within the bounds."""
        objects = load_json(path)
        if not isinstance(objects, list):
            raise format_error(path, "must hold a list of objects", None, type(objects).__name__)
        ids, labels, corners, positions = [], [], [], []
        seen: dict[int, int] = {}
        for k, o in enumerate(objects):
            name = f"[{k}]"
            fields.mapping(o, path, name)
            try:
                label = label_of(fields.require(o, "type", path, f"{name}.type"))
            except (KeyError, TypeError):
                raise format_error(path, "is not a known object type (see hydra_env.data.formats.classes)",
                                   f"{name}.type", o.get("type")) from None
            if label is None:
                continue
            corners.append(fields.numbers(fields.require(o, "world_8_points", path, f"{name}.world_8_points"), (8, 3),
                                          path, f"{name}.world_8_points", fields.MAX_COORDINATE_M, "MAX_COORDINATE_M"))
            oid = fields.integer(o.get("hydra_id", k), path, f"{name}.hydra_id")
            if oid in seen:
                raise format_error(path, f"gives object id {oid} a second time (first in [{seen[oid]}]): each id once",
                                   f"{name}.hydra_id")
            seen[oid] = k
            ids.append(oid)
            labels.append(label)
            positions.append(k)
        if not ids:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 7))
        order = np.argsort(np.array(ids), kind="stable")
        boxes = corners_to_boxes(np.array(corners))
        _check_box_sizes(boxes, positions, path)
        return np.array(ids, dtype=np.int64)[order], np.array(labels, dtype=np.int64)[order], boxes[order]

    def _calib(self, rel: str) -> tuple[Mapping[str, Any], Path]:
        """A calibration file's mapping and its path (inside the root)."""
        path = inside(self.root, rel, "calibration file")
        return fields.mapping(load_json(path), path, "calib"), path

    @staticmethod
    def _rt(record: Mapping[str, Any], path: Path, where: str) -> tuple[np.ndarray, np.ndarray]:
        """A calibration's ``rotation`` (a rotation matrix) and ``translation`` (within the bound)."""
        r = fields.numbers(fields.require(record, "rotation", path, f"{where}rotation"), (3, 3), path, f"{where}rotation")
        defect = rotation_defect(r)
        if defect > ROTATION_TOLERANCE:
            raise format_error(path, f"must be a rotation matrix (orthonormal, determinant +1, to "
                                     f"geometry.ROTATION_TOLERANCE = {ROTATION_TOLERANCE:g}); it is off by {defect:.3g}",
                               f"{where}rotation", r.tolist())
        raw = fields.require(record, "translation", path, f"{where}translation")
        try:
            t = list(np.asarray(raw, dtype=object).reshape(-1))
        except (ValueError, TypeError):
            t = raw
        return r, fields.numbers(t, 3, path, f"{where}translation", fields.MAX_COORDINATE_M, "MAX_COORDINATE_M")

    def _vehicle_matrix(self, vid: str) -> np.ndarray:
        """novatel_to_world . lidar_to_novatel."""
        a, path_a = self._calib(f"vehicle-side/calib/lidar_to_novatel/{vid}.json")
        ra, ta = self._rt(fields.mapping(fields.require(a, "transform", path_a), path_a, "transform"), path_a,
                          "transform.")
        b, path_b = self._calib(f"vehicle-side/calib/novatel_to_world/{vid}.json")
        rb, tb = self._rt(b, path_b, "")
        m = np.identity(4)
        m[:3, :3] = rb @ ra
        m[:3, 3] = rb @ ta + tb
        return m

    def _infra_matrix(self, iid: str, offset: tuple[float, float]) -> np.ndarray:
        """virtuallidar_to_world, its x, y shifted by the pair's system_error_offset."""
        record, path = self._calib(f"infrastructure-side/calib/virtuallidar_to_world/{iid}.json")
        r, t = self._rt(record, path, "")
        m = np.identity(4)
        m[:3, :3] = r
        m[:3, 3] = t + np.array([offset[0], offset[1], 0.0])
        return m


def _normalised(cloud: PointCloudData) -> PointCloudData:
    """A DAIR cloud with its ``intensity`` (0-255 in DAIR-V2X's files) over :data:`INTENSITY_SCALE`, as
    HEAL's, CoAlign's and DAIR-V2X's ``read_pcd`` divide it."""
    points = cloud.points.copy()
    points[:, 3] /= np.float32(INTENSITY_SCALE)
    return PointCloudData(points, cloud.hit_ids)


def _check_box_sizes(boxes: np.ndarray, positions: list[int], path: Path) -> None:
    """Refuse the first box (by its position in the file) of sizes outside the bounds (degenerate or huge)."""
    sizes = boxes[:, 3:6]
    ok = ((sizes >= fields.MIN_BOX_SIZE_M) & (sizes <= fields.MAX_BOX_SIZE_M)).all(axis=1)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        fields.box_sizes(sizes[k], path, f"[{positions[k]}].world_8_points")
