"""Perception: LiDAR detectors (PointPillars, SECOND, VoxelNet), the shared CenterPoint-style head,
feature warping / adaptation / pyramid fusion, training and the model zoo.

Heavy modules (torch models) are imported from their submodules, e.g.
``from hydra_env.perception import zoo`` or ``from hydra_env.perception.detector import Detector``.
"""
