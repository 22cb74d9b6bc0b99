"""Collaboration operators the environment runs: late fusion (and, next, pose alignment)."""

from hydra_env.collab.late import late_fusion, project_detections

__all__ = ["late_fusion", "project_detections"]
