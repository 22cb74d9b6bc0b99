"""``V2XRealDataset``: V2X-Real (UCLA, ECCV 2024) on disk as a frame source, read as its own loader
reads it (``ucla-mobility/V2X-Real``, an OpenCOOD fork: ``basedataset.py``, ``pcd_utils.py``).

Layout: OPV2V's (``<split>/<scenario>/<agent id>/<frame>.yaml``) with each frame's cloud a
``.bin`` file of float32 ``x y z intensity`` rows (``load_lidar_bin``), negative agent ids the
infrastructure. What differs from :class:`~hydra_env.data.formats.opv2v.OPV2VDataset`:

* **Clouds** ``<frame>.bin`` (``cloud="bin"``, default) or ``<frame>.pcd`` (``cloud="pcd"``, the raw
  scans some releases add); a ``.bin`` must hold whole rows of 4 float32, rows with a NaN
  coordinate are dropped, and the intensity is set to 0 as V2X-Real's loader does
  (``load_lidar_bin(..., zero_intensity=True)``: "hard coded, no intensity"); ``zero_intensity=False``
  keeps the file's.
* **Agents** by ``dataset_mode`` (its ``reinitialize`` at test time; folder names in string order
  within each group): ``vc`` vehicles then infrastructure (the ego a vehicle), ``ic`` infrastructure
  then vehicles (the ego an infrastructure), ``v2v`` vehicles only, ``i2i`` infrastructure only; a
  scenario with no agent of the mode is skipped, as V2X-Real skips it.
* **Classes**: its ``obj_type`` names fold into its three super-classes (vehicle, pedestrian,
  truck: :mod:`~hydra_env.data.formats.classes`, its ``SUPER_CLASS_MAP``, ``MotorcyleRider`` spelt
  as it ships).
* **Frames**: ``frame_dt`` seconds per frame number (default :data:`V2XREAL_FRAME_DT`, its 10 Hz).

Every check of the OPV2V reader holds (paths inside the root, strict yaml, bounded numbers); a
``.bin`` is read only if it is a regular file of at most :data:`BIN_MAX_BYTES`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.data.formats.errors import DatasetFormatError
from hydra_env.data.formats.opv2v import OPV2VDataset
from hydra_env.data.formats.pcd import PCD_MAX_BYTES, PointCloudData, read_cloud_file, read_pcd
from hydra_env.data.formats.recorded import ALL_DOMAINS, BoxMargins

__all__ = ["BIN_MAX_BYTES", "V2XREAL_FRAME_DT", "V2XREAL_MODES", "V2XRealDataset", "read_bin"]

V2XREAL_MODES = ("vc", "ic", "v2v", "i2i")
"""V2X-Real's ``dataset_mode`` values (module docstring)."""

V2XREAL_FRAME_DT = 0.1
"""Seconds per frame number: V2X-Real's LiDARs record at 10 Hz (not checked against a released
sample's names: pass ``frame_dt`` if yours number otherwise)."""

BIN_MAX_BYTES = PCD_MAX_BYTES
"""The largest ``.bin`` cloud read (as a ``.pcd``: 256 MiB)."""


def read_bin(path: str | os.PathLike[str], zero_intensity: bool = True) -> PointCloudData:
    """A V2X-Real ``.bin`` cloud: float32 rows ``x y z intensity``, NaN rows dropped, the intensity
    zeroed unless ``zero_intensity=False``; a file that is not whole rows is a
    :class:`DatasetFormatError` naming it."""
    raw = read_cloud_file(path, BIN_MAX_BYTES, "a .bin file (v2xreal.BIN_MAX_BYTES)")
    if len(raw) % 16:
        raise DatasetFormatError(f"{path}: a .bin cloud is rows of 4 float32 (16 bytes); got {len(raw)} bytes", path)
    points = np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32)
    points = points[np.isfinite(points[:, :3]).all(axis=1)]  # V2X-Real drops NaN rows (an inf one too here)
    if zero_intensity:
        points[:, 3] = 0.0
    return PointCloudData(np.ascontiguousarray(points), None)


class V2XRealDataset(OPV2VDataset):
    """Frames of one split of a V2X-Real folder (module docstring); ``dataset_mode`` one of
    :data:`V2XREAL_MODES`, ``cloud`` ``"bin"`` or ``"pcd"``."""

    format_name = "v2xreal"

    def __init__(self, root: str | os.PathLike[str], split: str | None = "test", domains: tuple[str, ...] = ALL_DOMAINS,
                 cache_frames: int = 8, margins: BoxMargins = BoxMargins(), frame_dt: float = V2XREAL_FRAME_DT,
                 dataset_mode: str = "vc", cloud: str = "bin", zero_intensity: bool = True) -> None:
        if dataset_mode not in V2XREAL_MODES:
            raise ValueError(f"V2XRealDataset dataset_mode must be one of {list(V2XREAL_MODES)}; got {dataset_mode!r}")
        if cloud not in ("bin", "pcd"):
            raise ValueError(f"V2XRealDataset cloud must be 'bin' or 'pcd'; got {cloud!r}")
        if not isinstance(zero_intensity, bool):
            raise ValueError(f"V2XRealDataset zero_intensity must be a bool; got {zero_intensity!r}")
        self.dataset_mode = dataset_mode
        self.cloud_suffix = f".{cloud}"
        self.zero_intensity = zero_intensity
        super().__init__(root, split, domains, cache_frames, margins, frame_dt)

    def _read_cloud(self, path: Path) -> PointCloudData:
        if self.cloud_suffix == ".bin":
            return read_bin(path, self.zero_intensity)
        cloud = read_pcd(path)
        if self.zero_intensity:
            points = cloud.points.copy()
            points[:, 3] = 0.0
            return PointCloudData(points, cloud.hit_ids)
        return cloud

    def _agent_order(self, names: list[str], ext: Mapping[str, Any], path: Path) -> list[str]:
        ordered = sorted(names)
        vehicles = [n for n in ordered if int(n) >= 0]
        infra = [n for n in ordered if int(n) < 0]
        return {"vc": vehicles + infra, "ic": infra + vehicles, "v2v": vehicles, "i2i": infra}[self.dataset_mode]

    def _no_agents_reason(self) -> str:
        return f"dataset_mode {self.dataset_mode!r} keeps no agent of any scenario"
