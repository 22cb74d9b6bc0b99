"""``tiny-pp``: a smaller PointPillars detector as a plug-in (entry point ``hydra_env.detectors``: ``tiny-pp``).

Another variant than any zoo model, so that an env running it has a genuinely heterogeneous agent:

* 0.5 m pillars (the zoo's PointPillars: 0.4 m), so its feature map is 32 x 96 x 96 at 1.0 m cells
  (the zoo's: 64 x 120 x 120 at 0.8 m); the env's naive adapter resamples it and pads its channels
  for the ego, which is exactly the heterogeneity a fusion operator must absorb;
* about half the widths: pillar net 16 channels, backbone (16, 48, 64), upsampling (8, 8), so 110 k
  parameters against the zoo PointPillars' 432 k;
* trained on domain ``d0`` with the repository's own loop
  (:func:`hydra_env.training.train_detector.train_detector` with ``model=``; ``train.py``).

It is a plain :class:`hydra_env.perception.detector.Detector` (encoder + the shared CenterHead), so
it has everything the env asks of a detector: ``info``, ``encode``, ``decode`` and ``confidence``
(the sparse codecs threshold it).
"""

from __future__ import annotations

import os

import torch

from hydra_env.perception.detector import Detector
from hydra_env.perception.pointpillars import PointPillarsEncoder
from hydra_env.perception.types import ModelInfo

from hydra_plugins_example.weights import load_into, load_weights

__all__ = ["NAME", "TINY_PP_OPTIONS", "build_tiny_pp", "make_detector"]

NAME = "tiny-pp"
"""Its name: the entry point's, the card's and ``info.name``."""
DOMAIN = "d0"
"""The sensor domain it is trained on."""
SEED = 0
"""Seed of its initial weights and of its training run."""
TINY_PP_OPTIONS: dict = {"pillar": 0.5, "pfn_channels": 16, "channels": (16, 48, 64), "up_channels": (8, 8)}
"""Its :class:`PointPillarsEncoder` arguments (0.5 m divides the 96 m range: a 192 x 192 pseudo-image,
a 96 x 96 feature map)."""


def build_tiny_pp(seed: int = SEED, name: str = NAME, domain: str = DOMAIN) -> Detector:
    """A freshly initialised ``tiny-pp`` (weights seeded by ``seed``, as ``Detector.create`` does)."""
    torch.manual_seed(seed)
    encoder = PointPillarsEncoder(**TINY_PP_OPTIONS)
    info = ModelInfo(name=name, arch=encoder.arch, domain=domain, seed=seed, feature_channels=encoder.out_channels,
                     feature_grid=encoder.out_grid, voxel_size=tuple(encoder.voxel_size))
    return Detector(info, encoder)


def make_detector(device: str = "cpu", root: str | os.PathLike[str] | None = None) -> Detector:
    """The shipped ``tiny-pp`` on ``device``, in eval mode (the entry point's factory). ``root``: a
    folder of retrained weights (``train.py --weights-dir``) instead of the shipped ones. The card
    must describe this very model (its ``info`` and options), else a ``WeightsError`` names the file."""
    from hydra_plugins_example.weights import WeightsError, card_path

    card, tensors = load_weights(NAME, root)
    model = build_tiny_pp(int(card["info"].get("seed", SEED)) if isinstance(card.get("info"), dict) else SEED)
    if card["info"] != model.info.to_json() or card["options"] != {k: list(v) if isinstance(v, tuple) else v
                                                                    for k, v in TINY_PP_OPTIONS.items()}:
        raise WeightsError(f"card of {NAME!r} describes another model than this package's tiny-pp "
                           f"(info {card['info']}, options {card['options']}): {card_path(NAME, root)}")
    load_into(model, tensors, NAME, root)
    return model.to(torch.device(device)).eval()
