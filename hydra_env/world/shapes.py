"""Object shapes for ray casting: vehicles and trucks as two boxes, so front and back differ.

Ground truth stays one cuboid per object, but a plain cuboid looks the same from the front and the
back, which makes a detector's heading (``θ`` vs ``θ + π``) unlearnable and breaks yaw matching in
pose alignment. So the LiDAR sees cars as a lower body plus a cabin set back from the front (the
bonnet is lower than the roof), and trucks as a lower cab at the front plus a full-height cargo
box behind a small gap. Pedestrians and clutter stay single boxes. Every part carries its
object's id, so hit ids and visibility are unchanged in meaning.
"""

from __future__ import annotations

import numpy as np

__all__ = ["object_parts"]

VEHICLE, PEDESTRIAN, TRUCK = 0, 1, 2

# car: body up to BODY_H of the height, cabin of CABIN_L of the length, centre shifted back by CABIN_BACK
BODY_H, CABIN_L, CABIN_W, CABIN_BACK = 0.6, 0.5, 0.9, 0.12
# truck: cab CAB_L metres long (at most CAB_FRAC of the length) and CAB_H of the height, GAP to the cargo box
CAB_L, CAB_FRAC, CAB_H, GAP = 2.3, 0.35, 0.8, 0.2


def _along(boxes: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Centres moved by ``shift`` metres along each box's heading."""
    out = boxes.copy()
    out[:, 0] += shift * np.cos(boxes[:, 6])
    out[:, 1] += shift * np.sin(boxes[:, 6])
    return out


def object_parts(boxes: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split ``(N, 7)`` boxes with ``labels`` (-1 for clutter) into ray-casting parts.

    Returns ``parts`` ``(M, 7)`` and ``owner`` ``(M,)``, the index of the box each part belongs to.
    Parts lie inside their box (same footprint and height range), bottoms on the box's bottom.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    labels = np.asarray(labels)
    bottom = boxes[:, 2] - boxes[:, 5] / 2
    l, w, h = boxes[:, 3], boxes[:, 4], boxes[:, 5]

    car = np.flatnonzero(labels == VEHICLE)
    body = boxes[car].copy()
    body[:, 5] = BODY_H * h[car]
    body[:, 2] = bottom[car] + body[:, 5] / 2
    cabin = _along(boxes[car], -CABIN_BACK * l[car])
    cabin[:, 3] = CABIN_L * l[car]
    cabin[:, 4] = CABIN_W * w[car]
    cabin[:, 5] = (1 - BODY_H) * h[car]
    cabin[:, 2] = bottom[car] + BODY_H * h[car] + cabin[:, 5] / 2

    truck = np.flatnonzero(labels == TRUCK)
    cab_len = np.minimum(CAB_L, CAB_FRAC * l[truck])
    cab = _along(boxes[truck], l[truck] / 2 - cab_len / 2)
    cab[:, 3] = cab_len
    cab[:, 5] = CAB_H * h[truck]
    cab[:, 2] = bottom[truck] + cab[:, 5] / 2
    cargo_len = l[truck] - cab_len - GAP
    cargo = _along(boxes[truck], -l[truck] / 2 + cargo_len / 2)
    cargo[:, 3] = cargo_len

    single = np.flatnonzero((labels != VEHICLE) & (labels != TRUCK))
    parts = np.concatenate([boxes[single], body, cabin, cab, cargo])
    owner = np.concatenate([single, car, car, truck, truck])
    return parts, owner
