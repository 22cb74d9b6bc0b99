"""On-disk synthetic datasets: one compressed ``.npz`` per frame plus a JSON index.

Layout of a dataset folder::

    index.json                      format, version, DatasetConfig, per sequence its files + sha256
    seq_0000/layout.npz             the sequence's road layout (for rendering)
    seq_0000/frame_0000.npz         one Frame: world truth + every agent's scan per domain

Every file is verified against the sha256 in the index when read, so a truncated or corrupt file
raises :class:`DatasetFileError` naming it instead of serving wrong data.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from hydra_env.data.frame import Frame, FrameSource
from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset
from hydra_env.world.lidar import LidarScan
from hydra_env.world.roads import RoadLayout

__all__ = ["DatasetFileError", "DiskDataset", "write_dataset", "FORMAT_NAME", "FORMAT_VERSION"]

FORMAT_NAME = "hydra-env-synthetic"
FORMAT_VERSION = 1
INDEX_FILE = "index.json"

_FRAME_ARRAYS = (
    "object_ids",
    "object_labels",
    "object_boxes",
    "clutter_ids",
    "clutter_boxes",
    "agent_ids",
    "agent_types",
    "agent_poses",
    "agent_sensor_heights",
)


class DatasetFileError(RuntimeError):
    """A dataset file is missing, corrupt or inconsistent with its index; the message names it."""


# -- frames <-> arrays ----------------------------------------------------------------------------
def frame_to_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Flatten a Frame into named arrays (``scan.<domain>.<agent>.points`` / ``.hit_ids`` for scans)."""
    out: dict[str, np.ndarray] = {
        "meta": np.array([frame.sequence, frame.index], dtype=np.int64),
        "timestamp": np.array(frame.timestamp, dtype=np.float64),
        "domains": np.array(frame.domains, dtype=str),
    }
    out.update({name: np.asarray(getattr(frame, name)) for name in _FRAME_ARRAYS})
    for domain, scans in frame.scans.items():
        for a, scan in enumerate(scans):
            out[f"scan.{domain}.{a}.points"] = scan.points
            out[f"scan.{domain}.{a}.hit_ids"] = scan.hit_ids
    return out


def frame_from_arrays(arrays: dict[str, np.ndarray]) -> Frame:
    """Inverse of :func:`frame_to_arrays`."""
    num_agents = len(arrays["agent_ids"])
    scans = {
        str(d): tuple(
            LidarScan(points=arrays[f"scan.{d}.{a}.points"], hit_ids=arrays[f"scan.{d}.{a}.hit_ids"])
            for a in range(num_agents)
        )
        for d in arrays["domains"].tolist()
    }
    sequence, index = (int(v) for v in arrays["meta"])
    return Frame(
        sequence=sequence,
        index=index,
        timestamp=float(arrays["timestamp"]),
        scans=scans,
        **{name: arrays[name] for name in _FRAME_ARRAYS},
    )


# -- files ----------------------------------------------------------------------------------------
def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write a compressed npz atomically (temp file + rename); return its sha256."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return hashlib.sha256(data).hexdigest()


def _load_npz(path: Path, sha256: str | None) -> dict[str, np.ndarray]:
    """Read and verify an npz, raising DatasetFileError that names the file on any problem."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetFileError(f"dataset file is missing: {path}") from None
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise DatasetFileError(f"dataset file is corrupt (sha256 mismatch with index): {path}")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except Exception as exc:  # zipfile / numpy format errors
        raise DatasetFileError(f"dataset file cannot be read ({exc.__class__.__name__}: {exc}): {path}") from exc


def write_dataset(dataset: SyntheticDataset, out_dir: str | os.PathLike[str], progress: bool = True) -> Path:
    """Generate every frame of ``dataset`` and write it under ``out_dir``; returns the index path."""
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    sequences: list[dict[str, Any]] = []
    bar = tqdm(total=len(dataset), desc="frames", unit="frame", disable=not progress)
    for s in range(dataset.num_sequences):
        seq_dir = root / f"seq_{s:04d}"
        seq_dir.mkdir(exist_ok=True)
        layout_file = seq_dir / "layout.npz"
        entry: dict[str, Any] = {
            "index": s,
            "scenario_seed": dataset.scenario_seed(s),
            "layout": {"file": layout_file.relative_to(root).as_posix(),
                       "sha256": _save_npz(layout_file, dataset.scenario(s).layout.to_arrays())},
            "frames": [],
        }
        for frame in dataset.sequence(s):
            path = seq_dir / f"frame_{frame.index:04d}.npz"
            entry["frames"].append({"file": path.relative_to(root).as_posix(),
                                    "sha256": _save_npz(path, frame_to_arrays(frame))})
            bar.update(1)
        sequences.append(entry)
    bar.close()
    index = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "config": dataset.config.to_json(),
        "sequences": sequences,
    }
    index_path = root / INDEX_FILE
    index_path.write_text(json.dumps(index, indent=1))
    return index_path


class DiskDataset(FrameSource):
    """A dataset written by :func:`write_dataset`, served lazily with the SyntheticDataset interface."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        index_path = self.root / INDEX_FILE
        try:
            index = json.loads(index_path.read_text())
        except FileNotFoundError:
            raise DatasetFileError(f"dataset index is missing: {index_path}") from None
        except json.JSONDecodeError as exc:
            raise DatasetFileError(f"dataset index is not valid JSON ({exc}): {index_path}") from exc
        if index.get("format") != FORMAT_NAME or index.get("version") != FORMAT_VERSION:
            raise DatasetFileError(
                f"{index_path} is not a {FORMAT_NAME} v{FORMAT_VERSION} index "
                f"(format={index.get('format')!r}, version={index.get('version')!r})"
            )
        try:
            self.config = DatasetConfig.from_json(index["config"])
            self._sequences = index["sequences"]
            lengths = {len(s["frames"]) for s in self._sequences}
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetFileError(f"dataset index is malformed ({exc!r}): {index_path}") from exc
        if len(self._sequences) != self.config.num_sequences or lengths != {self.config.num_frames}:
            raise DatasetFileError(f"dataset index lists other sizes than its config: {index_path}")

    def scenario_seed(self, sequence: int) -> int:
        return int(self._entry(sequence)["scenario_seed"])

    def layout(self, sequence: int) -> RoadLayout:
        ref = self._entry(sequence)["layout"]
        return RoadLayout.from_arrays(_load_npz(self.root / ref["file"], ref["sha256"]))

    def frame(self, sequence: int, index: int) -> Frame:
        self._check_index(sequence, index)
        frames = self._entry(sequence)["frames"]
        path = self.root / frames[index]["file"]
        arrays = _load_npz(path, frames[index]["sha256"])
        try:
            return frame_from_arrays(arrays)
        except (KeyError, ValueError) as exc:
            raise DatasetFileError(f"dataset file holds no valid frame ({exc!r}): {path}") from exc

    def _entry(self, sequence: int) -> dict[str, Any]:
        self._check_sequence(sequence)
        return self._sequences[sequence]
