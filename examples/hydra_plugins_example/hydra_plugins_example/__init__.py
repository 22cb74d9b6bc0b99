"""An example plug-in package for hydra-env: a detector (``tiny-pp``) and a fusion operator (``mpda``).

Installed (``pip install -e examples/hydra_plugins_example``), it registers two entry points that
hydra-env finds without importing anything else (``docs/plugins.md``):

* ``hydra_env.detectors``: ``tiny-pp`` = :func:`hydra_plugins_example.detector.make_detector`, a smaller
  PointPillars (0.5 m pillars, a 32 x 96 x 96 map) trained on ``d0``;
* ``hydra_env.fusion``: ``mpda`` = :func:`hydra_plugins_example.mpda.make_mpda`, MPDA (Xu et al.,
  ICRA 2023): a learnable feature resizer, cross-agent attention fusion and, in training only, a
  domain classifier behind a gradient-reversal layer, decoded by the ego's frozen fused head.

Each factory is called as ``factory(device="cpu")`` and returns the model on that device in eval
mode; the weights ship in ``weights/`` with a card that carries their sha256
(:mod:`hydra_plugins_example.weights`). ``python -m hydra_plugins_example.train`` reproduces them.
This module imports nothing heavy: the factories import torch and hydra-env when called.
"""

from __future__ import annotations

__all__ = ["__version__"]

__version__ = "0.1.0"
