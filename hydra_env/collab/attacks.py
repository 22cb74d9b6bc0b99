"""What a lying collaborator does to the boxes it sends: a ghost added, real objects taken out.

These are the box-level halves of the spoofing and removal attacks (Zhang et al., USENIX Security
2024, at late fusion); the map-level halves are PGDs on the ego's head
(:mod:`hydra_env.perception.adversarial`), composed per message by :mod:`hydra_env.env.attacks`.
Everything here is in the attacker's base frame, like the boxes it sends.
"""

from __future__ import annotations

import numpy as np

from hydra_env.core.classes import CLASS_NAMES
from hydra_env.core.detections import Detections
from hydra_env.geometry.transforms import transform_boxes

__all__ = ["GHOST_SCORE", "GHOST_SIZE", "ghost_box", "with_ghost", "without_near"]

GHOST_SIZE = (4.5, 1.9, 1.6)
"""Length, width, height (metres) of a spoofed vehicle: a mid-size car."""

GHOST_SCORE = 0.9
"""Confidence the spoofer claims for its ghost (a confident detection, as a real one would be)."""

VEHICLE = CLASS_NAMES.index("vehicle")


def ghost_box(ego_in_sender: np.ndarray, distance: float, z: float) -> np.ndarray:
    """``(7,)``: a vehicle ``distance`` metres straight ahead of the ego, heading as the ego, at centre
    height ``z``, in the sender's frame (``ego_in_sender``: the ego's pose ``(x, y, yaw)`` there)."""
    in_ego = np.array([[distance, 0.0, z, *GHOST_SIZE, 0.0]])
    return transform_boxes(in_ego, np.asarray(ego_in_sender, dtype=np.float64))[0]


def with_ghost(dets: Detections, box: np.ndarray, score: float = GHOST_SCORE, label: int = VEHICLE) -> Detections:
    """``dets`` with one more box (``box (7,)``, ``score``, ``label``) at the end."""
    return Detections(np.vstack([dets.boxes, np.asarray(box, dtype=np.float64).reshape(1, 7)]),
                      np.append(dets.scores, score).astype(dets.scores.dtype, copy=False),
                      np.append(dets.labels, label).astype(dets.labels.dtype, copy=False))


def without_near(dets: Detections, point: np.ndarray, radius: float) -> tuple[Detections, np.ndarray]:
    """``dets`` without the boxes whose centre lies within ``radius`` metres of ``point (2,)``, and the
    mask of those removed."""
    near = np.hypot(*(dets.boxes[:, :2] - np.asarray(point, dtype=np.float64)[:2]).T) <= radius
    return dets.select(~near), near
