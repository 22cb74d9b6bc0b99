"""The plug-in protocols (issue 33, item 1): every shipped detector and the ego's collaborative model
pass them unchanged; a model with a wrong grid, channel count, dtype or output is refused in one line
naming it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from hydra_env.core.detections import Detections
from hydra_env.perception import zoo
from hydra_env.perception.protocols import (DetectorModel, FusionOperator, PluginError, check_detector,
                                            check_fusion_operator)


@pytest.mark.parametrize("name", zoo.available())
def test_every_shipped_detector_meets_the_protocol(name: str) -> None:
    torch.set_num_threads(1)
    model = zoo.load(name)
    assert isinstance(model, DetectorModel)
    info = check_detector(model, name, device="cpu")
    assert info == model.info


def test_the_egos_collaborative_model_meets_the_fusion_protocol() -> None:
    model = zoo.load_collaborative("pp-d0-s0")
    assert isinstance(model, FusionOperator)
    assert check_fusion_operator(model, "pp-d0-s0", ego=zoo.load("pp-d0-s0").info) == model.info
    other = replace(model.info, name="coarse", feature_channels=32)
    with pytest.raises(PluginError, match=r"^fusion operator plug-in 'pp-d0-s0': fuses maps of .* but the ego 'coarse'"):
        check_fusion_operator(model, "pp-d0-s0", ego=other)


class _Wrong:
    """A detector whose encode can be told to misbehave."""

    def __init__(self, fault: str) -> None:
        self.inner = zoo.load("pp-d0-s0")
        self.info = self.inner.info if fault != "info" else {"arch": "pointpillars"}
        self.fault = fault

    def encode(self, points: np.ndarray) -> torch.Tensor:
        f = self.inner.encode(points)
        if self.fault == "channels":
            return f[:-1]
        if self.fault == "grid":
            return f[:, ::2, ::2]
        if self.fault == "dtype":
            return f.double()
        if self.fault == "numpy":
            return f.numpy()
        return f

    def decode(self, features: torch.Tensor, score_threshold: float = 0.1) -> Detections:
        return [] if self.fault == "decode" else self.inner.decode(features, score_threshold)


@pytest.mark.parametrize("fault, message", [
    ("channels", r"encode\(points\) returned a map of shape \(63, .* declares \(channels, ny, nx\) = \(64,"),
    ("grid", r"encode\(points\) returned a map of shape \(64, 60, 60\), but its card declares"),
    ("dtype", r"encode\(points\) returned torch.float64; maps are float32"),
    ("numpy", r"encode\(points\) must return a torch.Tensor; got ndarray"),
    ("decode", r"decode\(map\) must return Detections; got list"),
    ("info", r"info must be a ModelInfo"),
])
def test_a_wrong_detector_is_refused_naming_it(fault: str, message: str) -> None:
    with pytest.raises(PluginError, match=rf"^detector plug-in 'mine': {message}") as e:
        check_detector(_Wrong(fault), "mine")
    assert "\n" not in str(e.value)
    with pytest.raises(PluginError, match="has no encode"):
        check_detector(object(), "nothing")
