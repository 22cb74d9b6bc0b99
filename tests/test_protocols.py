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


# -- plug-ins: found, trusted, built, checked (issue 33, item 2) ------------------------------------
PLUGIN_SOURCE = '''
from hydra_env.perception import zoo

def good():
    return zoo.load("pp-d0-s0")

def coarse():
    class Coarse:
        def __init__(self):
            self.inner = zoo.load("pp-d0-s0")
            self.info = self.inner.info
        def encode(self, points):
            return self.inner.encode(points)[:, ::2, ::2]
        def decode(self, features, score_threshold=0.1):
            return self.inner.decode(features, score_threshold)
    return Coarse()

def fusion():
    return zoo.load_collaborative("pp-d0-s0")

IMPORTED = True
'''


@pytest.fixture()
def plugin_module(tmp_path, monkeypatch):  # noqa: ANN001, ANN201
    import sys

    (tmp_path / "my_hydra_plugins.py").write_text(PLUGIN_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("my_hydra_plugins", None)
    yield "my_hydra_plugins"
    sys.modules.pop("my_hydra_plugins", None)


def test_a_plugin_module_is_imported_only_when_allowed(plugin_module: str) -> None:
    import sys

    from hydra_env.perception.plugin_models import load_plugin

    with pytest.raises(PluginError, match=r"^detector plug-in 'my_hydra_plugins:good': module 'my_hydra_plugins' is "
                                          r"not allowed and was not imported"):
        load_plugin("detector", f"{plugin_module}:good")
    assert plugin_module not in sys.modules  # refused before any import
    model = load_plugin("detector", f"{plugin_module}:good", allow_modules=(plugin_module,))
    assert model.info.name == "pp-d0-s0"
    with pytest.raises(PluginError, match=r"^detector plug-in 'my_hydra_plugins:coarse': encode\(points\) returned a "
                                          r"map of shape \(64, 60, 60\)"):
        load_plugin("detector", f"{plugin_module}:coarse", allow_modules=(plugin_module,))
    with pytest.raises(PluginError, match="neither an installed entry point"):
        load_plugin("detector", "not a target")
    with pytest.raises(ValueError, match="plug-in kind must be one of"):
        load_plugin("aligner", "x")


def test_an_installed_entry_point_needs_no_allow_flag(plugin_module: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from importlib.metadata import EntryPoint

    import hydra_env.core.plugins as core_plugins
    from hydra_env.perception.plugin_models import DETECTOR_GROUP, FUSION_GROUP, load_plugin, plugins

    eps = [EntryPoint("mine", f"{plugin_module}:good", DETECTOR_GROUP),
           EntryPoint("mpda", f"{plugin_module}:fusion", FUSION_GROUP)]
    monkeypatch.setattr(core_plugins, "entry_points", lambda group: [e for e in eps if e.group == group])
    assert plugins("detector") == {"mine": f"{plugin_module}:good"}
    assert load_plugin("detector", "mine").info.name == "pp-d0-s0"
    ego = zoo.load("pp-d0-s0").info
    assert load_plugin("fusion operator", "mpda", ego=ego).info == ego
    with pytest.raises(PluginError, match="fusion operator plug-in 'mpda': fuses maps of"):
        load_plugin("fusion operator", "mpda", ego=replace(ego, name="thin", feature_channels=16))
