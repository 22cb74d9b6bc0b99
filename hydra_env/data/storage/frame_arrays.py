"""A :class:`Frame` as the named arrays of its ``.npz`` frame file, and back."""

from __future__ import annotations

import numpy as np

from hydra_env.data.frame import Frame
from hydra_env.world.lidar import LidarScan

__all__ = ["FRAME_ARRAYS", "frame_from_arrays", "frame_to_arrays"]

FRAME_ARRAYS = (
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
"""The Frame fields stored as arrays of the same name (scans and ``meta`` are stored apart)."""


def frame_to_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """Flatten a Frame into named arrays (``scan.<domain>.<agent>.points`` / ``.hit_ids`` for scans);
    ``meta`` holds ``(sequence, index)``, which the reader checks against the index entry."""
    out: dict[str, np.ndarray] = {
        "meta": np.array([frame.sequence, frame.index], dtype=np.int64),
        "timestamp": np.array(frame.timestamp, dtype=np.float64),
        "domains": np.array(frame.domains, dtype=str),
    }
    out.update({name: np.asarray(getattr(frame, name)) for name in FRAME_ARRAYS})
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
        **{name: arrays[name] for name in FRAME_ARRAYS},
    )
