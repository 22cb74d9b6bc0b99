"""Training / validation samples for single-agent detectors: every agent's scan of a frame is one.

A sample holds the agent's points lifted to its base frame and the ground truth it can see: the
objects hit by at least ``min_points`` of its own returns (its own vehicle excluded), as boxes in
its base frame. RSU scans (4-6 m masts) are samples too, so models learn both viewpoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from hydra_env.data.frame import Frame, FrameSource
from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset
from hydra_env.geometry.transforms import se2_inverse, se2_transform_points, transform_boxes
from hydra_env.perception.grid import BEVGrid, base_frame_points, crop_to_range

__all__ = ["DetectionSample", "agent_sample", "frame_samples", "collect_samples", "augment"]


@dataclass(frozen=True, eq=False)
class DetectionSample:
    """One agent's view: base-frame points ``(N, 4)`` float32, visible GT boxes ``(K, 7)`` and labels."""

    points: np.ndarray
    boxes: np.ndarray
    labels: np.ndarray


def agent_sample(frame: Frame, agent: int, domain: str, grid: BEVGrid, min_points: int = 1) -> DetectionSample:
    """Sample of agent index ``agent`` of ``frame`` in sensor ``domain``, cropped to ``grid``'s range."""
    scan = frame.scan(agent, domain)
    points = crop_to_range(base_frame_points(scan.points, frame.agent_sensor_heights[agent]), grid)
    visible = frame.object_point_counts([agent], domain) >= min_points
    visible &= frame.object_ids != frame.agent_ids[agent]  # never its own vehicle
    boxes = transform_boxes(frame.object_boxes[visible], se2_inverse(frame.agent_poses[agent]))
    inside = grid.contains_xy(boxes[:, :2])
    return DetectionSample(points, boxes[inside], frame.object_labels[visible][inside].astype(np.int64))


def frame_samples(frame: Frame, domain: str, grid: BEVGrid, min_points: int = 1) -> list[DetectionSample]:
    """One sample per agent of ``frame``."""
    return [agent_sample(frame, a, domain, grid, min_points) for a in range(frame.num_agents)]


def collect_samples(source: FrameSource | DatasetConfig, domain: str, grid: BEVGrid, frame_stride: int = 5,
                    min_points: int = 1, progress: bool = True) -> list[DetectionSample]:
    """Samples of every ``frame_stride``-th frame of every sequence (consecutive frames are near-duplicates)."""
    dataset = SyntheticDataset(source) if isinstance(source, DatasetConfig) else source
    indices = [(s, t) for s in range(dataset.num_sequences) for t in range(0, dataset.num_frames, frame_stride)]
    samples: list[DetectionSample] = []
    for s, t in tqdm(indices, desc=f"samples {domain}", unit="frame", disable=not progress):
        samples.extend(frame_samples(dataset.frame(s, t), domain, grid, min_points))
    return samples


def augment(sample: DetectionSample, rng: np.random.Generator, grid: BEVGrid) -> DetectionSample:
    """Random yaw rotation, mirror about the x axis and mild scaling (points and boxes alike)."""
    angle = rng.uniform(-np.pi, np.pi)
    flip = rng.random() < 0.5
    scale = rng.uniform(0.95, 1.05)
    pts = sample.points.astype(np.float64)
    boxes = sample.boxes.copy()
    if flip:
        pts[:, 1] *= -1
        boxes[:, 1] *= -1
        boxes[:, 6] *= -1
    pts[:, :3] *= scale
    boxes[:, :6] *= scale
    rotation = np.array([0.0, 0.0, angle])
    boxes = transform_boxes(boxes, rotation)
    pts = crop_to_range(se2_transform_points(rotation, pts).astype(np.float32), grid)
    inside = grid.contains_xy(boxes[:, :2])
    return DetectionSample(pts, boxes[inside], sample.labels[inside])
