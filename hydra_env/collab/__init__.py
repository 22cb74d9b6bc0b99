"""Collaboration operators the environment runs: late fusion and its stage-2 merging, pose-graph
alignment, pose smoothing."""

from hydra_env.collab.alignment import AGPGOConfig, AlignmentResult, CoAlignConfig, ag_pgo, coalign
from hydra_env.collab.late import late_fusion, project_detections
from hydra_env.collab.merge import MERGE_OPERATORS, merge_detections, quantile_calibrate
from hydra_env.collab.pose_graph import PoseGraph, PoseGraphConfig, PoseGraphResult, solve_pose_graph
from hydra_env.collab.smoothing import PoseSmoother, PoseSmootherConfig

__all__ = ["AGPGOConfig", "AlignmentResult", "CoAlignConfig", "MERGE_OPERATORS", "PoseGraph", "PoseGraphConfig",
           "PoseGraphResult", "PoseSmoother", "PoseSmootherConfig", "ag_pgo", "coalign", "late_fusion",
           "merge_detections", "project_detections", "quantile_calibrate", "solve_pose_graph"]
