"""Perception: LiDAR detectors (PointPillars, SECOND, VoxelNet), the shared CenterPoint-style head,
feature warping / adaptation / pyramid fusion, training and the model zoo.

Heavy modules (torch models) are imported from their submodules, e.g.
``from hydra_env.perception import zoo`` or ``from hydra_env.perception.detector import Detector``.
"""

from hydra_env.runtime import tune_malloc as _tune_malloc

_tune_malloc()  # freed feature maps stay in the heap: no page faults per forward pass (hydra_env/runtime.py)
