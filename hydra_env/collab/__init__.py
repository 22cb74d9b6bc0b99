"""Collaboration operators the environment runs: late fusion, pose-graph alignment, pose smoothing."""

from hydra_env.collab.alignment import AGPGOConfig, AlignmentResult, CoAlignConfig, ag_pgo, coalign
from hydra_env.collab.late import late_fusion, project_detections
from hydra_env.collab.pose_graph import PoseGraph, PoseGraphConfig, PoseGraphResult, solve_pose_graph
from hydra_env.collab.smoothing import PoseSmoother, PoseSmootherConfig

__all__ = ["AGPGOConfig", "AlignmentResult", "CoAlignConfig", "PoseGraph", "PoseGraphConfig", "PoseGraphResult",
           "PoseSmoother", "PoseSmootherConfig", "ag_pgo", "coalign", "late_fusion", "project_detections",
           "solve_pose_graph"]
