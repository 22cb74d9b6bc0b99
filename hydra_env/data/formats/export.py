"""Writers: a frame source (usually the synthetic world) exported in the OPV2V layout or in
DAIR-V2X-C's, so that tests and users get datasets in the real formats (``hydra-env export``).

Both are written all or nothing, with the storage layer's primitives
(:mod:`hydra_env.data.storage.atomic`): under the folder's write lock, into a temp folder beside
it, every file fsync'd, then renamed into place. ``out_dir`` may be missing or empty; a folder we
exported before is replaced only with ``overwrite=True``, and only if everything in it is ours: its
``hydra_export.json`` is the record of the overwrite manifest (:mod:`hydra_env.core.manifest`; its
``files`` list every file of the export with its sha256), so a forged marker, a user's file or a
changed file refuses the replacement (:class:`~hydra_env.data.storage.errors.FolderNotOursError`)
before anything is deleted, and only the listed files are deleted. An export of an older version
(a marker without ``files``) is refused with the advice to delete it by hand; any other non-empty
folder is never replaced.

What goes where (``docs/datasets.md``):

* OPV2V: ``<split>/seq_<k>/<folder id>/<tick:06d>.yaml|.pcd``, the tick ``2 t`` of frame ``t`` (OPV2V
  numbers CARLA's 20 Hz ticks and keeps every second one); the agents and folder ids are chosen so
  that OpenCOOD and HEAL read our ego and agents (:class:`OPV2VAgents`: at most ``max_cav``, default
  5 as their configs read; the ego the string-smallest folder; one roadside unit, negative);
  ``lidar_pose = [x, y, sensor height, 0, yaw deg, 0]`` (the synthetic ground is z = 0);
  ``true_ego_pos`` / ``predicted_ego_pos`` the pose on the ground; ``vehicles`` the objects the
  agent's scan hits (>= 1 return; an agent under its folder id), ``location`` the box centre,
  ``center`` 0, ``extent`` half sizes, ``angle [0, yaw deg, 0]``, ``speed`` (km/h) and
  ``obj_type``; the pcd holds ``x y z rgb intensity`` (rgb ``TYPE U``, as Open3D 0.20 writes it)
  and, with ``hit_ids=True``, ``hit_id``; ``data_protocol.yaml`` records the agent order, types,
  world ids and the tick period under ``hydra_env``.
* DAIR-V2X-C: per sequence the ego as vehicle side and its first roadside unit as infrastructure
  side (:func:`~hydra_env.data.formats.views.dair_pairs`); calib JSONs (vehicle: identity
  ``lidar_to_novatel`` and the pose as ``novatel_to_world``; infrastructure:
  ``virtuallidar_to_world``), single-side labels in each LiDAR frame, ``cooperative/label_world``
  with the objects either side hits (``world_8_points`` plus ``hydra_id``), the pairs in
  ``cooperative/data_info.json`` with a zero ``system_error_offset`` and a ``hydra_env`` entry
  (agent ids, ground z), sequences as ``batch_id``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from hydra_env.core.manifest import NotOursError, OwnFiles, list_own_files, own_files, read_record
from hydra_env.data.formats.classes import EXPORT_TYPES
from hydra_env.data.formats.dair import DAIR_SPLITS, INTENSITY_SCALE
from hydra_env.data.formats.errors import DatasetFormatError
from hydra_env.data.formats.geometry import boxes_to_corners, rot_z
from hydra_env.data.formats.opv2v import EXTENSION_KEY, OPV2V_TICKS_PER_FRAME, PROTOCOL_FILE, IdMap
from hydra_env.data.formats.pcd import encode_pcd
from hydra_env.data.formats.views import dair_pairs
from hydra_env.data.formats.yaml_io import dump_json, dump_yaml
from hydra_env.data.frame import Frame, FrameSource, count_hits
from hydra_env.data.storage.atomic import (TMP_TAG, Claim, claim_own, fsync_dir, new_sibling, recover, write_lock,
                                           write_synced)
from hydra_env.data.storage.writer import swap_in
from hydra_env.geometry.transforms import se2_inverse, transform_boxes

__all__ = ["EXPORT_MARKER", "EXPORT_MARKER_MAX_BYTES", "DAIR_TIMESTAMP_BASE_US", "MAX_CAV", "OPV2VAgents", "export_dair",
           "export_opv2v", "export_own_files", "opv2v_agents"]

EXPORT_MARKER = "hydra_export.json"
"""File at the root of every export: what was written, from what, and (``files``) every file of the
export with its sha256: the record by which ``overwrite=True`` may replace the folder."""

EXPORT_MARKER_MAX_BYTES = 256 * 2**20
"""The largest ``hydra_export.json`` read as the record of an export to replace (256 MiB; it lists about
120 bytes a file)."""

_EXPORT_FILES = re.compile(
    r"(train|validate|test)/seq_\d{4,}/(data_protocol\.yaml|-?\d+/\d{6,}\.(yaml|pcd))"
    r"|(vehicle|infrastructure)-side/velodyne/\d{6,}\.pcd|(vehicle|infrastructure)-side/data_info\.json"
    r"|vehicle-side/label/lidar(_backup)?/\d{6,}\.json|infrastructure-side/label/virtuallidar/\d{6,}\.json"
    r"|vehicle-side/calib/(lidar_to_novatel|novatel_to_world)/\d{6,}\.json"
    r"|infrastructure-side/calib/virtuallidar_to_world/\d{6,}\.json"
    r"|cooperative/(label_world(_backup)?/\d{6,}\.json|data_info\.json)|(train|val)\.json")
"""The files the OPV2V and DAIR writers write besides the marker: the only ones a marker may list."""

DAIR_TIMESTAMP_BASE_US = 1_626_000_000_000_000
"""Microsecond timestamp of an exported DAIR dataset's time 0 (DAIR's stamps are Unix microseconds)."""

_INFRA_FRAME_OFFSET = 50_000  # infrastructure frame ids differ from vehicle ones, as in DAIR


# -- atomic folder ------------------------------------------------------------------------------
@contextmanager
def _atomic_folder(out_dir: str | os.PathLike[str], overwrite: bool) -> Iterator[Path]:
    """A private temp folder that becomes ``out_dir`` when the block succeeds (module docstring)."""
    if not isinstance(overwrite, bool):
        raise TypeError(f"overwrite must be a bool; got {overwrite!r}")
    root = Path(out_dir).expanduser().resolve()
    if root.parent == root:
        raise DatasetFormatError(f"export out_dir must be a folder below a parent; got {str(out_dir)!r}")
    root.parent.mkdir(parents=True, exist_ok=True)
    with write_lock(root):
        recover(root, export_own_files)
        claim = _check_replaceable(root, overwrite)
        tmp = new_sibling(root, TMP_TAG, create=True)
        try:
            yield tmp
            for folder, _, _ in os.walk(tmp, topdown=False):
                fsync_dir(Path(folder))
            swap_in(tmp, root, claim)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def export_own_files(root: Path) -> OwnFiles:
    """The files of the export ``root`` that its marker (the record) lists; :class:`NotOursError` if
    the marker is missing, unreadable, of an older export (no ``files``) or lists a file no export has."""
    marker = read_record(root, EXPORT_MARKER, EXPORT_MARKER_MAX_BYTES,
                         "an export marker (export.EXPORT_MARKER_MAX_BYTES)")
    if not isinstance(marker, dict) or marker.get("tool") != "hydra-env":
        raise NotOursError(root, EXPORT_MARKER, "is not the marker hydra-env writes (no \"tool\": \"hydra-env\")")
    if "files" not in marker:
        raise NotOursError(root, EXPORT_MARKER, "is of an export by an older hydra-env, which lists no files, so "
                                                "hydra-env cannot tell its files from yours")
    files = marker["files"]
    if not isinstance(files, list) or not all(isinstance(f, dict) for f in files):
        raise NotOursError(root, EXPORT_MARKER, "has a files entry that is not a list of {path, sha256} objects")
    return own_files(root, EXPORT_MARKER, [(f.get("path"), f.get("sha256")) for f in files], _EXPORT_FILES,
                     "an export")


def _check_replaceable(root: Path, overwrite: bool) -> Claim | None:
    """Refuse to write over anything but nothing, an empty folder, or (with ``overwrite``) an export
    that is all ours (:func:`claim_own`, before anything is deleted); the claim on the folder to
    replace, None where there is none."""
    if not os.path.lexists(root):
        return None
    if not root.is_dir():
        raise DatasetFormatError(f"export out_dir exists and is not a folder: {root}", root)
    if not any(root.iterdir()):
        return None
    if not os.path.lexists(root / EXPORT_MARKER):
        raise DatasetFormatError(f"refusing to replace {root}: it is not empty and holds no {EXPORT_MARKER} (not a "
                                 "hydra-env export); choose a new or empty folder", root)
    if not overwrite:
        raise DatasetFormatError(f"{root} already holds an export; pass overwrite=True (CLI: --overwrite) to "
                                 "replace it whole", root)
    return claim_own(root, export_own_files)


def _put(root: Path, rel: str, data: bytes) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    write_synced(path, data)


# -- shared helpers -----------------------------------------------------------------------------
def _domain(source: FrameSource, domain: str | None) -> str:
    domains = tuple(source.config.domains)
    if domain is None:
        return domains[0]
    if domain not in domains:
        raise ValueError(f"export domain {domain!r} is not one the source scans {domains}")
    return domain


def _sequences(source: FrameSource, sequences: Sequence[int] | None) -> list[int]:
    chosen = list(range(source.num_sequences)) if sequences is None else [int(s) for s in sequences]
    for s in chosen:
        source._check_sequence(s)
    return chosen


def _frame_dt(source: FrameSource, sequence: int, truths: Sequence[Frame]) -> float:
    """The period that gives every frame's timestamp as ``round(index * dt, 9)`` (how the readers
    compute it), else a ValueError: exported frames are numbered, not time-stamped."""
    scenario = getattr(source, "scenario", None)
    dt = float(scenario(sequence).dt) if callable(scenario) else (
        round(truths[1].timestamp - truths[0].timestamp, 9) if len(truths) > 1 else 0.1)
    stamps = [f.timestamp for f in truths]
    if any(round(t * dt, 9) != ts for t, ts in enumerate(stamps)):
        raise ValueError(f"sequence {sequence}: timestamps {stamps[:4]}... are not round(index * {dt}, 9); "
                         "the exported layouts number frames on a regular grid")
    return dt


def _speeds(truths: Sequence[Frame], t: int, ids: np.ndarray, dt: float) -> np.ndarray:
    """km/h of objects ``ids`` at frame ``t`` by central differences of their box centres."""
    out = np.zeros(len(ids))
    lo, hi = max(t - 1, 0), min(t + 1, len(truths) - 1)
    if hi == lo or len(ids) == 0:
        return out
    def centres(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        pos = {int(i): k for k, i in enumerate(frame.object_ids)}
        idx = np.array([pos.get(int(i), -1) for i in ids])
        return frame.object_boxes[np.maximum(idx, 0), :2], idx >= 0
    (a, ok_a), (b, ok_b) = centres(truths[lo]), centres(truths[hi])
    ok = ok_a & ok_b
    out[ok] = np.hypot(*(b[ok] - a[ok]).T) / ((hi - lo) * dt) * 3.6
    return out


def _hit_mask(truth: Frame, scan_hit_ids: np.ndarray, exclude: int) -> np.ndarray:
    """Objects of ``truth`` hit by at least one return of a scan (``exclude`` never)."""
    return (count_hits(truth.object_ids, scan_hit_ids) >= 1) & (truth.object_ids != exclude)


def _write_marker(root: Path, fmt: str, source: FrameSource, domain: str, sequences: list[int], extra: dict) -> None:
    """The marker, last: what was exported from what, and every file written with its sha256 (the record)."""
    config = source.config.to_json() if hasattr(source.config, "to_json") else None
    files = [{"path": rel, "sha256": sha} for rel, sha in list_own_files(root, EXPORT_MARKER)]
    _put(root, EXPORT_MARKER, json.dumps({"tool": "hydra-env", "format": fmt, "domain": domain,
                                          "sequences": sequences, "source_config": config, **extra, "files": files},
                                         indent=1).encode())


def _progress(total: int, progress: bool) -> Any:
    return tqdm(total=total, desc="export", unit="frame", disable=not progress)


# -- OPV2V ----------------------------------------------------------------------------------------
MAX_CAV = 5
"""Agents per scenario an OPV2V export keeps by default: OpenCOOD's shipped configs and HEAL's OPV2V
loader read ``max_cav: 5`` and drop the rest of their order, the roadside unit first."""


@dataclass(frozen=True)
class OPV2VAgents:
    """Which agents of a sequence an OPV2V export writes, and their folder ids (issue 32).

    OpenCOOD's ego is the first CAV folder in *string* order after moving only the first folder to
    the end when it is negative; ``max_cav`` keeps the first of that order. So the folders are
    chosen for its rule: the agents kept are the ego, the first roadside unit, then the other
    vehicles in the generator's order, then the other roadside units, cut at ``max_cav``; vehicles
    get ids ``base, base + 1, ...`` (equal digit counts, so string order is numeric order; the ego
    ``base``), the first roadside unit ``-base`` (V2XSet's negative id), a further one ``base + k``
    after the vehicles (a second negative id would become OpenCOOD's ego). ``base`` is a power of
    ten above every id of the sequence, so no folder id is an object's. ``world_ids`` maps each
    folder id back to the world id, which the exporter records and our reader restores."""

    indices: tuple[int, ...]  # agent indices written, in the generator's order (the ego first)
    folders: tuple[int, ...]  # their folder ids
    world_ids: dict[int, int]  # folder id -> world id
    left_out: tuple[int, ...]  # world ids of the agents not written (max_cav)


def opv2v_agents(truths: Sequence[Frame], max_cav: int | None = MAX_CAV) -> OPV2VAgents:
    """The agents an OPV2V export of one sequence writes and their folder ids (:class:`OPV2VAgents`)."""
    if max_cav is not None and not (isinstance(max_cav, int) and not isinstance(max_cav, bool) and max_cav >= 1):
        raise ValueError(f"export_opv2v max_cav must be an int >= 1 or None (every agent); got {max_cav!r}")
    first = truths[0]
    types = [str(t) for t in first.agent_types]
    rsus = [a for a in range(1, len(types)) if types[a] == "rsu"]
    cavs = [a for a in range(1, len(types)) if types[a] != "rsu"]
    order = [0, *rsus[:1], *cavs, *rsus[1:]]
    kept = order if max_cav is None else order[:max_cav]
    top = max([0, *(int(abs(i)) for f in truths for i in (*f.object_ids, *f.agent_ids))])
    base = 10 ** len(str(top + len(order)))
    folders, next_id, negative_used = [], base, False
    for a in kept:
        if types[a] == "rsu" and not negative_used and a != 0:
            folders.append(-base)
            negative_used = True
        else:
            folders.append(next_id)
            next_id += 1
    world = {f: int(first.agent_ids[a]) for f, a in zip(folders, kept)}
    left = tuple(int(first.agent_ids[a]) for a in order[len(kept):])
    pairs = sorted(zip(kept, folders))  # written (and listed in agent_order) in the generator's order
    return OPV2VAgents(tuple(a for a, _ in pairs), tuple(f for _, f in pairs), world, left)


def _pose_list(pose: np.ndarray, z: float) -> list[float]:
    return [float(pose[0]), float(pose[1]), float(z), 0.0, float(np.degrees(pose[2])), 0.0]


def export_opv2v(source: FrameSource, out_dir: str | os.PathLike[str], split: str = "test", domain: str | None = None,
                 sequences: Sequence[int] | None = None, overwrite: bool = False, progress: bool = True,
                 hit_ids: bool = True, encoding: str = "binary", max_cav: int | None = MAX_CAV) -> Path:
    """Write ``sequences`` (default all) of ``source`` in the OPV2V layout under ``out_dir/split``
    (module docstring), the scans of ``domain`` (default the source's first); returns ``out_dir``.
    ``hit_ids=False`` leaves the ``hit_id`` field out (the reader then uses points in boxes);
    ``max_cav`` agents per scenario at most (:class:`OPV2VAgents`; None: every agent)."""
    if split not in ("train", "validate", "test"):
        raise ValueError(f"export_opv2v split must be train, validate or test; got {split!r}")
    domain = _domain(source, domain)
    chosen = _sequences(source, sequences)
    total = sum(source.sequence_length(s) for s in chosen)
    left_out = {}
    with _atomic_folder(out_dir, overwrite) as tmp, _progress(total, progress) as bar:
        for k, s in enumerate(chosen):
            truths = [source.truth(s, t) for t in range(source.sequence_length(s))]
            dt = _frame_dt(source, s, truths)
            first = truths[0]
            agents = opv2v_agents(truths, max_cav)
            if agents.left_out:
                left_out[str(s)] = list(agents.left_out)
            ids = IdMap({w: f for f, w in agents.world_ids.items()})
            scenario = f"{split}/seq_{k:04d}"
            protocol = {"description": f"hydra-env export of sequence {s} ({domain} scans)",
                        EXTENSION_KEY: {"version": 2, "agent_order": list(agents.folders),
                                        "agent_types": [str(first.agent_types[a]) for a in agents.indices],
                                        "world_ids": {int(f): w for f, w in agents.world_ids.items()},
                                        "frame_dt": dt / OPV2V_TICKS_PER_FRAME, "domain": domain, "sequence": s}}
            _put(tmp, f"{scenario}/{PROTOCOL_FILE}", dump_yaml(protocol))
            for t, truth in enumerate(truths):
                if truth.agent_ids.tolist() != first.agent_ids.tolist():
                    raise ValueError(f"sequence {s}: the agents change at frame {t}; OPV2V scenarios keep theirs")
                stem = f"{t * OPV2V_TICKS_PER_FRAME:06d}"
                for a, folder in zip(agents.indices, agents.folders):
                    scan = source.scan(s, t, a, domain)
                    record = _opv2v_record(truths, t, a, scan.hit_ids, dt, ids)
                    _put(tmp, f"{scenario}/{folder}/{stem}.yaml", dump_yaml(record))
                    _put(tmp, f"{scenario}/{folder}/{stem}.pcd",
                         encode_pcd(scan.points, ids(scan.hit_ids) if hit_ids else None, "opv2v", encoding))
                bar.update(1)
        _write_marker(tmp, "opv2v", source, domain, chosen, {"split": split, "hit_ids": hit_ids, "max_cav": max_cav,
                                                               "left_out": left_out})
    return Path(out_dir)


def _opv2v_record(truths: Sequence[Frame], t: int, a: int, scan_hit_ids: np.ndarray, dt: float,
                  ids_out: IdMap) -> dict[str, Any]:
    truth = truths[t]
    pose = truth.agent_poses[a]
    seen = _hit_mask(truth, scan_hit_ids, int(truth.agent_ids[a]))
    ids, boxes, labels = truth.object_ids[seen], truth.object_boxes[seen], truth.object_labels[seen]
    speeds = _speeds(truths, t, ids, dt)
    own = _speeds(truths, t, truth.agent_ids[a : a + 1], dt)[0] if truth.agent_types[a] == "cav" else 0.0
    vehicles = {int(i): {"location": [float(b[0]), float(b[1]), float(b[2])], "center": [0.0, 0.0, 0.0],
                         "extent": [float(b[3] / 2), float(b[4] / 2), float(b[5] / 2)],
                         "angle": [0.0, float(np.degrees(b[6])), 0.0], "speed": float(v),
                         "obj_type": EXPORT_TYPES[int(lbl)]}
                for i, b, lbl, v in zip(ids_out(ids), boxes, labels, speeds)}
    ground = _pose_list(pose, 0.0)
    return {"lidar_pose": _pose_list(pose, truth.agent_sensor_heights[a]), "true_ego_pos": ground,
            "predicted_ego_pos": list(ground), "ego_speed": float(own), "vehicles": vehicles}


# -- DAIR-V2X-C -----------------------------------------------------------------------------------
def _matrix_json(pose: np.ndarray, z: float) -> dict[str, Any]:
    return {"rotation": rot_z(float(pose[2])).tolist(), "translation": [[float(pose[0])], [float(pose[1])], [float(z)]]}


def _side_labels(truth: Frame, mask: np.ndarray, pose: np.ndarray, z: float) -> list[dict[str, Any]]:
    """Single-side labels: the masked objects in that LiDAR's frame (DAIR's ``label/lidar`` form)."""
    local = transform_boxes(truth.object_boxes[mask], se2_inverse(pose))
    local[:, 2] -= z
    return [{"type": EXPORT_TYPES[int(lbl)], "hydra_id": int(i),
             "3d_dimensions": {"h": float(b[5]), "w": float(b[4]), "l": float(b[3])},
             "3d_location": {"x": float(b[0]), "y": float(b[1]), "z": float(b[2])}, "rotation": float(b[6])}
            for i, lbl, b in zip(truth.object_ids[mask], truth.object_labels[mask], local)]


def export_dair(source: FrameSource, out_dir: str | os.PathLike[str], domain: str | None = None,
                sequences: Sequence[int] | None = None, overwrite: bool = False, progress: bool = True,
                hit_ids: bool = True, encoding: str = "binary",
                pairs: Callable[[FrameSource, Sequence[int]], list[tuple[int, int]]] = dair_pairs,
                split: str = "val") -> Path:
    """Write ``sequences`` (default all) of ``source`` in DAIR-V2X-C's layout (module docstring):
    per sequence the agents ``pairs`` picks (default: the ego and its first roadside unit); every
    vehicle frame listed in ``<split>.json`` (``train`` or ``val``: HEAL's split files; the other one
    written empty); returns ``out_dir``."""
    if split not in DAIR_SPLITS:
        raise ValueError(f"export_dair split must be one of {list(DAIR_SPLITS)} (HEAL's split files); got {split!r}")
    domain = _domain(source, domain)
    chosen = _sequences(source, sequences)
    chosen_pairs = pairs(source, chosen)
    total = sum(source.sequence_length(s) for s in chosen)
    coop, veh_info, inf_info = [], [], []
    frame_no = 0
    with _atomic_folder(out_dir, overwrite) as tmp, _progress(total, progress) as bar:
        for k, (s, (va, ia)) in enumerate(zip(chosen, chosen_pairs)):
            truths = [source.truth(s, t) for t in range(source.sequence_length(s))]
            dt = _frame_dt(source, s, truths)
            for t, truth in enumerate(truths):
                vid, iid = f"{frame_no:06d}", f"{frame_no + _INFRA_FRAME_OFFSET:06d}"
                frame_no += 1
                stamp = str(DAIR_TIMESTAMP_BASE_US + k * 10**9 + int(round(truth.timestamp * 1e6)))
                scans = {side: source.scan(s, t, a, domain) for side, a in (("v", va), ("i", ia))}
                masks = {side: _hit_mask(truth, scans[side].hit_ids, int(truth.agent_ids[a]))
                         for side, a in (("v", va), ("i", ia))}
                for side, a, fid, prefix, lidar in (("v", va, vid, "vehicle-side", "lidar"),
                                                    ("i", ia, iid, "infrastructure-side", "virtuallidar")):
                    pose, z = truth.agent_poses[a], float(truth.agent_sensor_heights[a])
                    scan = scans[side]
                    scaled = scan.points.astype(np.float32)  # DAIR's 0-255 intensity (INTENSITY_SCALE: exact)
                    scaled[:, 3] *= np.float32(INTENSITY_SCALE)
                    _put(tmp, f"{prefix}/velodyne/{fid}.pcd",
                         encode_pcd(scaled, scan.hit_ids if hit_ids else None, "dair", encoding))
                    labels = dump_json(_side_labels(truth, masks[side], pose, z))
                    _put(tmp, f"{prefix}/label/{lidar}/{fid}.json", labels)
                    if side == "v":  # HEAL reads both: label/lidar (all) and label/lidar_backup (front view)
                        _put(tmp, f"{prefix}/label/lidar_backup/{fid}.json", labels)
                    info = {"frame_id": fid, "pointcloud_path": f"velodyne/{fid}.pcd", "pointcloud_timestamp": stamp,
                            "image_path": f"image/{fid}.jpg", "batch_id": str(k), "label_lidar_std_path": f"label/{lidar}/{fid}.json"}
                    if side == "v":
                        _put(tmp, f"{prefix}/calib/lidar_to_novatel/{fid}.json", dump_json(
                            {"transform": {"rotation": np.identity(3).tolist(), "translation": [[0.0], [0.0], [0.0]]}}))
                        _put(tmp, f"{prefix}/calib/novatel_to_world/{fid}.json", dump_json(_matrix_json(pose, z)))
                        info |= {"calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{fid}.json",
                                 "calib_novatel_to_world_path": f"calib/novatel_to_world/{fid}.json"}
                        veh_info.append(info)
                    else:
                        _put(tmp, f"{prefix}/calib/virtuallidar_to_world/{fid}.json", dump_json(_matrix_json(pose, z)))
                        info |= {"calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{fid}.json"}
                        inf_info.append(info)
                either = masks["v"] | masks["i"]
                world = [{"type": EXPORT_TYPES[int(lbl)], "hydra_id": int(i), "world_8_points": c.tolist(),
                          "3d_dimensions": {"h": float(b[5]), "w": float(b[4]), "l": float(b[3])},
                          "3d_location": {"x": float(b[0]), "y": float(b[1]), "z": float(b[2])},
                          "rotation": float(b[6])}
                         for i, lbl, b, c in zip(truth.object_ids[either], truth.object_labels[either],
                                                 truth.object_boxes[either], boxes_to_corners(truth.object_boxes[either]))]
                _put(tmp, f"cooperative/label_world/{vid}.json", dump_json(world))
                _put(tmp, f"cooperative/label_world_backup/{vid}.json", dump_json(world))  # HEAL's vehicles_front
                coop.append({"vehicle_image_path": f"vehicle-side/image/{vid}.jpg",
                             "vehicle_pointcloud_path": f"vehicle-side/velodyne/{vid}.pcd",
                             "infrastructure_image_path": f"infrastructure-side/image/{iid}.jpg",
                             "infrastructure_pointcloud_path": f"infrastructure-side/velodyne/{iid}.pcd",
                             "cooperative_label_path": f"cooperative/label_world/{vid}.json",
                             "system_error_offset": {"delta_x": 0.0, "delta_y": 0.0},
                             EXTENSION_KEY: {"vehicle_id": int(truth.agent_ids[va]),
                                             "infrastructure_id": int(truth.agent_ids[ia]), "ground_z": 0.0,
                                             "sequence": s, "frame": t, "frame_dt": dt}})
                bar.update(1)
        _put(tmp, "cooperative/data_info.json", dump_json(coop))
        frames = [Path(c["vehicle_pointcloud_path"]).stem for c in coop]
        for name in DAIR_SPLITS:
            _put(tmp, f"{name}.json", dump_json(frames if name == split else []))
        _put(tmp, "vehicle-side/data_info.json", dump_json(veh_info))
        _put(tmp, "infrastructure-side/data_info.json", dump_json(inf_info))
        _write_marker(tmp, "dair", source, domain, chosen, {"pairs": [list(p) for p in chosen_pairs], "hit_ids": hit_ids,
                                                              "split": split})
    return Path(out_dir)
