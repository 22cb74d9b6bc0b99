"""Geometry: SE(2)/SE(3) transforms, box corners, rotated BEV / 3D IoU and rotated NMS."""

from hydra_env.geometry.iou import bev_intersection_area, bev_iou, box_corners_bev, iou_3d, nms_bev
from hydra_env.geometry.transforms import (
    matrix_to_se2,
    se2_compose,
    se2_inverse,
    se2_relative,
    se2_to_matrix,
    se2_transform_points,
    se3_compose,
    se3_from_pose,
    se3_inverse,
    se3_transform_points,
    transform_boxes,
    wrap_angle,
)

__all__ = [
    "bev_intersection_area",
    "bev_iou",
    "box_corners_bev",
    "iou_3d",
    "nms_bev",
    "matrix_to_se2",
    "se2_compose",
    "se2_inverse",
    "se2_relative",
    "se2_to_matrix",
    "se2_transform_points",
    "se3_compose",
    "se3_from_pose",
    "se3_inverse",
    "se3_transform_points",
    "transform_boxes",
    "wrap_angle",
]
