"""``OPV2VDataset``: OPV2V, V2XSet and OPV2V-H on disk as a frame source.

Layout (OpenCOOD's ``basedataset``)::

    ROOT/{train,validate,test}/<scenario>/data_protocol.yaml
    ROOT/{train,validate,test}/<scenario>/<agent id>/<frame>.yaml   (+ <frame>.pcd, camera images)

Each ``<frame>.yaml`` holds ``lidar_pose`` ``[x, y, z, roll, yaw, pitch]`` (degrees, CARLA map
frame), ``true_ego_pos``, ``predicted_ego_pos``, ``ego_speed`` and ``vehicles``: object id ->
``location``, ``center``, ``extent`` (half sizes), ``angle`` ``[roll, yaw, pitch]``, ``speed`` and,
in OPV2V-H / V2X-Real, ``obj_type``; only objects the agent's LiDAR hits are listed. Files whose
name contains ``additional`` are skipped, as OpenCOOD does.

* **Sequences** are the scenario folders in name order; **frames** the yaml stems in numeric
  order, which must be the same for every agent of a scenario (else an error naming the file that
  is missing). A stem must be a frame number (1 to 9 ASCII digits), each number once per agent
  (``1.yaml`` and ``01.yaml`` both are refused), each agent id once per scenario (folders ``6``
  and ``06`` both are refused). A frame's timestamp is ``round(frame number x frame_dt, 9)``: ``frame_dt`` 0.05 s
  (OPV2V numbers CARLA's 20 Hz ticks and records every second one).
* **Agents**: agent folders sorted by name, every negative id (V2XSet's roadside units, type
  ``"rsu"``) moved to the end; the first is the ego. ``ego="opencood"`` takes OpenCOOD's and HEAL's
  rule instead: folders sorted as *strings*, only the first moved to the end when it is negative
  (``basedataset.py``: with two roadside units, one of them is their ego).
* **Objects** of a frame: the union of the agents' ``vehicles`` (first listing wins), sorted by id;
  labels by :mod:`~hydra_env.data.formats.classes`; boxes by
  :func:`~hydra_env.data.formats.geometry.opv2v_boxes`.
* **Poses**: SE(2) ``(x, y, yaw)``, the LiDAR's z kept; the sensor height (what the detectors'
  ground-level base frame needs) is ``lidar_pose`` z minus ``true_ego_pos`` z (CARLA's actor
  origin sits on the ground), or minus 0 without ``true_ego_pos``. Roll and pitch level the points.
* **Hit ids**: from the cloud's ``hit_id`` field when present (hydra-env's exports), else the
  points inside the boxes the agent lists (its ``vehicles`` are what its LiDAR hits).

hydra-env's exporter adds a ``hydra_env`` mapping to ``data_protocol.yaml`` (``agent_order``,
``agent_types``, ``frame_dt`` and, from version 2, ``world_ids``: folder id -> the agent's world id,
which the reader gives the agent, its listings as an object and its points' hit ids); when present
it overrides the rules above (``ego="opencood"`` ignores it and reads as OpenCOOD does), so an
exported copy reads back with the generator's agent order, ids and timestamps. Real datasets have
none: an agent's id is then its folder's (a roadside unit's negative).

Every folder and file read must stay inside ``root`` once symlinks are resolved
(:func:`~hydra_env.data.formats.recorded.inside`); positions, angles and extents must lie within
:mod:`~hydra_env.data.formats.fields`' bounds (``MAX_COORDINATE_M``, ``MAX_ANGLE_DEG``,
``MAX_BOX_SIZE_M``), object ids be integers listed once, ``frame_dt`` a period in
``(0, MAX_FRAME_DT_S)``: each refusal a :class:`DatasetFormatError` naming the file and the field.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.core.checks import INT64_MAX, is_int, show
from hydra_env.data.formats import fields
from hydra_env.data.formats.classes import label_of
from hydra_env.data.formats.errors import DatasetFormatError, format_error
from hydra_env.data.formats.geometry import opv2v_boxes, opv2v_levelling
from hydra_env.data.formats.pcd import PointCloudData, read_pcd
from hydra_env.data.formats.recorded import (ALL_DOMAINS, AgentRecord, BoxMargins, RecordedDataset, RecordedFrame,
                                             assemble_frame, inside)
from hydra_env.data.formats.yaml_io import load_yaml

__all__ = ["EGO_RULES", "EXTENSION_KEY", "IdMap", "OPV2V_FRAME_DT", "OPV2V_SPLITS", "OPV2V_TICKS_PER_FRAME",
           "OPV2VDataset", "PROTOCOL_FILE"]

OPV2V_SPLITS = ("train", "validate", "test")
PROTOCOL_FILE = "data_protocol.yaml"
EXTENSION_KEY = "hydra_env"
"""Key of hydra-env's optional mapping in ``data_protocol.yaml`` (module docstring)."""
OPV2V_FRAME_DT = 0.05
"""Seconds per frame number in OPV2V file names (CARLA's 20 Hz tick)."""
OPV2V_TICKS_PER_FRAME = 2
"""OPV2V records every second CARLA tick (10 Hz): file ``000068`` is followed by ``000070``. hydra-env's
exporter numbers its 10 Hz frames the same way (``2 t``), so the files' timestamps are right without
``data_protocol.yaml``."""
EGO_RULES = ("hydra", "opencood")
"""Agent orders of :class:`OPV2VDataset` without hydra-env's ``agent_order`` (module docstring)."""

_AGENT_DIR = re.compile(r"-?[0-9]{1,18}")
"""An agent folder's name: an int64 id in ASCII digits (``\\d`` would take ``'٦'``), negative for RSUs."""
_FRAME_STEM = re.compile(r"[0-9]{1,9}")
"""A frame file's stem: a frame number of at most 9 ASCII digits (fields.MAX_FRAME_NUMBER)."""


@dataclass(frozen=True)
class _Scenario:
    """One indexed scenario folder: agents in order (id, type, folder) and its frame stems."""

    name: str
    path: Path
    agent_ids: tuple[int, ...]
    agent_types: tuple[str, ...]
    agent_dirs: tuple[Path, ...]
    frames: tuple[str, ...]
    timestamps: tuple[float, ...]
    world_ids: tuple[tuple[int, int], ...] = ()  # (folder id, world id) of an export's agents


def _frame_key(stem: str) -> int:
    """The frame number of a checked stem (its sort key)."""
    return int(stem)


class OPV2VDataset(RecordedDataset):
    """Frames of one split of an OPV2V-layout dataset (module docstring).

    ``split`` is one of ``train``, ``validate``, ``test`` (a folder of ``root``), or None when
    ``root`` is the split folder itself. ``domains``: the names its one LiDAR is served under.
    ``margins``: the points-in-box fallback. ``ego``: the agent order (:data:`EGO_RULES`). A wrong root, an empty split, mismatched frame lists,
    a yaml without ``lidar_pose`` or an unreadable pcd raise :class:`DatasetFormatError` naming
    the file (the files of a frame are read when it is first asked for)."""

    format_name = "opv2v"

    def __init__(self, root: str | os.PathLike[str], split: str | None = "test",
                 domains: tuple[str, ...] = ALL_DOMAINS, cache_frames: int = 8,
                 margins: BoxMargins = BoxMargins(), frame_dt: float = OPV2V_FRAME_DT, ego: str = "hydra") -> None:
        self.root = Path(root)
        if ego not in EGO_RULES:
            raise ValueError(f"OPV2VDataset ego must be one of {list(EGO_RULES)}; got {ego!r}")
        self.ego = ego
        if not self.root.is_dir():
            raise DatasetFormatError(f"{self.root}: OPV2V dataset root is not a folder", self.root)
        if split is not None and (not isinstance(split, str) or "/" in split or split in ("", ".", "..")):
            raise ValueError(f"OPV2VDataset split must be a folder name such as 'test', or None; got {split!r}")
        self.split = split
        self.split_dir = inside(self.root, split, "split folder") if split is not None else self.root
        if not self.split_dir.is_dir():
            present = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise DatasetFormatError(f"{self.split_dir}: no split folder {split!r} in the OPV2V root {self.root} "
                                     f"(folders there: {present}; OPV2V has {list(OPV2V_SPLITS)})", self.split_dir)
        self.margins = margins
        if isinstance(frame_dt, bool) or not isinstance(frame_dt, (int, float)) or not 0 < frame_dt < 10:
            raise ValueError(f"OPV2VDataset frame_dt must be a number of seconds in (0, 10); got {frame_dt!r}")
        self.frame_dt = float(frame_dt)
        folders = sorted(p for p in self.split_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
        for p in folders:
            inside(self.root, p.relative_to(self.root), "scenario folder")
        if not folders:
            raise DatasetFormatError(f"{self.split_dir}: no scenario folders (expected <scenario>/<agent id>/"
                                     "<frame>.yaml)", self.split_dir)
        self.scenarios = tuple(sc for sc in (self._index(p) for p in folders) if sc is not None)
        if not self.scenarios:
            raise DatasetFormatError(f"{self.split_dir}: no scenario has agents to read ({self._no_agents_reason()})",
                                     self.split_dir)
        self._init_source([len(s.frames) for s in self.scenarios], [s.name for s in self.scenarios], domains,
                          cache_frames)

    cloud_suffix = ".pcd"
    """File suffix of an agent's point cloud (V2X-Real: ``.bin``)."""

    def _read_cloud(self, path: Path) -> PointCloudData:
        """An agent's cloud file (a ``.pcd``; V2X-Real overrides)."""
        return read_pcd(path)

    def _agent_order(self, names: list[str], ext: Mapping[str, Any], path: Path) -> list[str]:
        """The scenario's agent folders in order (the ones read; V2X-Real's modes keep some)."""
        return self._order(names, ext, path, self.ego)

    def _no_agents_reason(self) -> str:
        return "every scenario was skipped"

    # -- index --------------------------------------------------------------------------------
    def _index(self, path: Path) -> _Scenario | None:
        """Agents, their order and the common frame list of one scenario folder."""
        dirs = [p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")]
        bad = [p.name for p in dirs if not _AGENT_DIR.fullmatch(p.name)]
        if bad:
            raise DatasetFormatError(f"{path / bad[0]}: not an agent folder (agent folders of a scenario are "
                                     f"integer ids, negative for roadside units)", path / bad[0])
        if not dirs:
            raise DatasetFormatError(f"{path}: scenario has no agent folders", path)
        _once_each(sorted(p.name for p in dirs), path, "agent folders", "agent")
        for d in dirs:
            inside(self.root, d.relative_to(self.root), "agent folder")
        ext = {} if self.ego == "opencood" else self._extension(path)  # "opencood": read as OpenCOOD does
        frames: dict[str, list[str]] = {}
        for d in dirs:
            names = {p.name for p in d.iterdir()}
            stems = _frame_stems(names, d)
            cloud = self.cloud_suffix
            missing = [s for s in stems if f"{s}{cloud}" not in names]
            if missing:
                raise DatasetFormatError(f"{d / (missing[0] + cloud)}: point cloud file is missing (its yaml "
                                         f"{missing[0]}.yaml exists)", d / (missing[0] + cloud))
            frames[d.name] = stems
        order = self._agent_order([d.name for d in dirs], ext, path)
        if not order:
            return None
        first = order[0]
        for name in order[1:]:
            a, b = set(frames[first]), set(frames[name])
            if a != b:
                stem, owner = (sorted(a - b, key=_frame_key)[0], name) if a - b else (sorted(b - a, key=_frame_key)[0], first)
                raise DatasetFormatError(
                    f"{path / owner / (stem + '.yaml')}: file is missing: agents {first} and {name} of scenario "
                    f"{path.name} have different frame lists ({len(frames[first])} vs {len(frames[name])} frames); "
                    "every agent of a scenario must have the same frames", path / owner / (stem + ".yaml"))
        stems = frames[first]
        dt = fields.frame_dt(ext.get("frame_dt", self.frame_dt), path / PROTOCOL_FILE, f"{EXTENSION_KEY}.frame_dt")
        numbers = [_frame_key(s) for s in stems]
        types = ext.get("agent_types")
        ids = [int(n) for n in order]
        if types is None:
            types = ["rsu" if i < 0 else "cav" for i in ids]
        elif not (isinstance(types, list) and len(types) == len(ids) and all(t in ("cav", "rsu") for t in types)):
            raise format_error(path / PROTOCOL_FILE, f"must list 'cav' or 'rsu' for each of {len(ids)} agents",
                               f"{EXTENSION_KEY}.agent_types", types)
        world = self._world_ids(ext, ids, path)
        return _Scenario(path.name, path, tuple(world.get(i, i) for i in ids), tuple(types), tuple(path / n for n in order),
                         tuple(stems), tuple(round(n * dt, 9) for n in numbers), tuple(sorted(world.items())))

    @staticmethod
    def _world_ids(ext: Mapping[str, Any], folders: list[int], path: Path) -> dict[int, int]:
        """The extension's ``world_ids`` (folder id -> world id; {} without): one int per agent folder,
        no two alike."""
        raw = ext.get("world_ids")
        if raw is None:
            return {}
        where = path / PROTOCOL_FILE
        table = fields.mapping(raw, where, f"{EXTENSION_KEY}.world_ids")
        out = {fields.integer(k, where, f"{EXTENSION_KEY}.world_ids (a folder id)", strings=True):
               fields.integer(v, where, f"{EXTENSION_KEY}.world_ids[{show(k)}]") for k, v in table.items()}
        if sorted(out) != sorted(folders) or len(set(out.values())) != len(out):
            raise format_error(where, f"must map each of the agent folders {sorted(folders)} to a distinct world id",
                               f"{EXTENSION_KEY}.world_ids", raw)
        return out

    def _extension(self, path: Path) -> Mapping[str, Any]:
        """hydra-env's mapping in ``data_protocol.yaml`` ({} when the file or the key is absent)."""
        protocol = path / PROTOCOL_FILE
        if not protocol.exists():  # a FIFO or directory there is reported by load_yaml, not skipped
            return {}
        data = load_yaml(inside(self.root, protocol.relative_to(self.root), "protocol file"))
        if not isinstance(data, Mapping) or data.get(EXTENSION_KEY) is None:
            return {}
        return fields.mapping(data[EXTENSION_KEY], protocol, EXTENSION_KEY)

    @staticmethod
    def _order(names: list[str], ext: Mapping[str, Any], path: Path, ego: str = "hydra") -> list[str]:
        """Agent folders in order: the extension's ``agent_order``, else the ``ego`` rule (module docstring)."""
        if "agent_order" in ext:
            raw = ext["agent_order"]
            named = isinstance(raw, list) and all(isinstance(v, str) or (is_int(v) and abs(v) <= INT64_MAX) for v in raw)
            order = [str(v) for v in raw] if named else None
            if order is None or sorted(order) != sorted(names):
                raise format_error(path / PROTOCOL_FILE, f"must list the agent folders {sorted(names)} once each",
                                   f"{EXTENSION_KEY}.agent_order", ext["agent_order"])
            return order
        ordered = sorted(names)
        if ego == "opencood":  # basedataset.py: one negative folder moved to the end, string order otherwise
            return ordered[1:] + ordered[:1] if int(ordered[0]) < 0 else ordered
        return [n for n in ordered if int(n) >= 0] + [n for n in ordered if int(n) < 0]

    # -- frames -------------------------------------------------------------------------------
    def _read_frame(self, sequence: int, index: int) -> RecordedFrame:
        sc = self.scenarios[sequence]
        stem = sc.frames[index]
        agents: list[AgentRecord] = []
        objects: dict[int, tuple[int, np.ndarray]] = {}
        to_world = IdMap(dict(sc.world_ids))
        for agent_id, agent_type, folder in zip(sc.agent_ids, sc.agent_types, sc.agent_dirs):
            rel = folder.relative_to(self.root)
            path = inside(self.root, rel / f"{stem}.yaml", "frame file")
            record = load_yaml(path)
            if not isinstance(record, Mapping):
                raise format_error(path, "does not hold a mapping of fields", None, record)
            pose = _pose(fields.require(record, "lidar_pose", path), path, "lidar_pose")
            true_pos = record.get("true_ego_pos")
            ground = 0.0 if true_pos is None else float(_pose(true_pos, path, "true_ego_pos")[2])
            ids, labels, boxes = _vehicles(record.get("vehicles") or {}, path)
            ids = to_world(ids)
            for i, lbl, box in zip(ids.tolist(), labels.tolist(), boxes):
                objects.setdefault(i, (lbl, box))
            cloud = to_world.cloud(self._read_cloud(inside(self.root, rel / f"{stem}{self.cloud_suffix}",
                                                           "point cloud file")))
            agents.append(AgentRecord(agent_id, agent_type, np.array([pose[0], pose[1], np.radians(pose[4])]),
                                      float(pose[2]), ground, opv2v_levelling(pose[3], pose[5]), cloud, ids))
        order = sorted(objects)
        labels = np.array([objects[i][0] for i in order], dtype=np.int64)
        boxes = np.array([objects[i][1] for i in order]).reshape(-1, 7)
        return assemble_frame(sequence, index, sc.timestamps[index], agents, np.array(order, dtype=np.int64), labels,
                              boxes, self.margins)

    def frame_file(self, sequence: int, index: int, agent: int, suffix: str = ".yaml") -> Path:
        """Path of agent index ``agent``'s file of a frame (``.yaml`` or ``.pcd``)."""
        self._check_index(sequence, index)
        sc = self.scenarios[sequence]
        return sc.agent_dirs[agent] / f"{sc.frames[index]}{suffix}"


class IdMap:
    """A vectorised id mapping (ids not in it kept): an export's world ids to folder ids, and back."""

    def __init__(self, mapping: dict[int, int]) -> None:
        self.keys = np.array(sorted(mapping), dtype=np.int64)
        self.values = np.array([mapping[k] for k in sorted(mapping)], dtype=np.int64)

    def __call__(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        if not len(self.keys) or not ids.size:
            return ids
        pos = np.clip(np.searchsorted(self.keys, ids), 0, len(self.keys) - 1)
        return np.where(self.keys[pos] == ids, self.values[pos], ids)

    def cloud(self, cloud: PointCloudData) -> PointCloudData:
        if cloud.hit_ids is None or not len(self.keys):
            return cloud
        return PointCloudData(cloud.points, self(cloud.hit_ids))


def _once_each(names: list[str], where: Path, what: str, noun: str) -> None:
    """Refuse two of ``names`` (ASCII digit strings) that spell one number, such as ``6`` and ``06``."""
    seen: dict[int, str] = {}
    for name in names:
        number = int(name)
        if number in seen:
            raise DatasetFormatError(f"{where}: {what} {seen[number]!r} and {name!r} are both {noun} {number} "
                                     f"(each {noun} once)", where)
        seen[number] = name


def _frame_stems(names: set[str], folder: Path) -> list[str]:
    """The frame stems of an agent folder's file ``names``, in numeric order: each ``<frame>.yaml``
    (``additional`` ones skipped) must be named by a frame number, each number once."""
    stems = [n[:-5] for n in names if n.endswith(".yaml") and "additional" not in n]
    if not stems:
        raise DatasetFormatError(f"{folder}: agent folder holds no <frame>.yaml", folder)
    bad = sorted(s for s in stems if not _FRAME_STEM.fullmatch(s))
    if bad:
        raise DatasetFormatError(f"{folder / (bad[0] + '.yaml')}: a frame file's name must be its frame number, 1 to "
                                 "9 ASCII digits (fields.MAX_FRAME_NUMBER), as in 000068.yaml", folder / (bad[0] + ".yaml"))
    stems.sort(key=lambda s: (_frame_key(s), s))
    _once_each(stems, folder, "frame files", "frame")
    return stems


def _pose(value: Any, path: Path, field: str) -> np.ndarray:
    """An OPV2V pose ``[x, y, z, roll, yaw, pitch]``: 6 finite numbers, positions within
    ``MAX_COORDINATE_M`` and angles within ``MAX_ANGLE_DEG``."""
    pose = fields.numbers(value, 6, path, field)
    fields.bounded(pose[:3], fields.MAX_COORDINATE_M, "MAX_COORDINATE_M", path, f"{field} x, y, z")
    fields.bounded(pose[3:], fields.MAX_ANGLE_DEG, "MAX_ANGLE_DEG", path, f"{field} roll, yaw, pitch")
    return pose


def _vehicles(vehicles: Any, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(ids, labels, world boxes)`` of a yaml's ``vehicles`` (ignored types dropped); ids are ints
    or strings of ASCII digits, each listed once (``0`` and ``'0'`` both are refused)."""
    vehicles = fields.mapping(vehicles, path, "vehicles")
    ids, labels, loc, cen, ext, ang = [], [], [], [], [], []
    seen: dict[int, Any] = {}
    for key, v in vehicles.items():
        name = f"vehicles[{show(key)}]"
        oid = fields.integer(key, path, "vehicles (an object id)", strings=True)
        if oid in seen:
            raise format_error(path, f"lists object {oid} twice (as {show(seen[oid])} and {show(key)})", "vehicles")
        seen[oid] = key
        v = fields.mapping(v, path, name)
        try:
            label = label_of(v.get("obj_type"))
        except (KeyError, TypeError):
            raise format_error(path, "is not a known object type (see hydra_env.data.formats.classes)",
                               f"{name}.obj_type", v.get("obj_type")) from None
        if label is None:
            continue
        ids.append(oid)
        labels.append(label)
        loc.append(_vector(v, "location", path, name, fields.MAX_COORDINATE_M, "MAX_COORDINATE_M"))
        cen.append(_vector(v, "center", path, name, fields.MAX_COORDINATE_M, "MAX_COORDINATE_M"))
        ext.append(_vector(v, "extent", path, name, None, ""))
        ang.append(_vector(v, "angle", path, name, fields.MAX_ANGLE_DEG, "MAX_ANGLE_DEG"))
        if (ext[-1] <= 0).any():
            raise format_error(path, "must be positive half sizes", f"{name}.extent", ext[-1].tolist())
        fields.box_sizes(2.0 * ext[-1], path, f"{name}.extent (half sizes)")
    if not ids:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 7))
    boxes = opv2v_boxes(np.array(loc), np.array(cen), np.array(ext), np.array(ang))
    return np.array(ids, dtype=np.int64), np.array(labels, dtype=np.int64), boxes


def _vector(record: Mapping[Any, Any], key: str, path: Path, name: str, limit: float | None,
            bound: str) -> np.ndarray:
    """An object's required 3-vector ``key``, within ``limit`` when given."""
    return fields.numbers(fields.require(record, key, path, f"{name}.{key}"), 3, path, f"{name}.{key}", limit, bound)
