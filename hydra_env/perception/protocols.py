"""What a detector and a stage-1 fusion operator must be for the env to run them (issue 33, item 1).

A user's model enters the env through these protocols, and so do ours (``Detector``,
``CollaborativeModel``: :func:`check_detector` and :func:`check_fusion_operator` pass them
unchanged, ``tests/test_protocols.py``). Each check runs the model once on a small probe and
refuses, in one line naming the plug-in and what does not match, anything the env could not use:

* a **detector** (:class:`DetectorModel`): ``info`` a :class:`~hydra_env.perception.types.ModelInfo`
  (architecture, domain, grid, channels, voxel size: its card); ``encode(points (N, 4)) -> (C, ny,
  nx)`` float32 on its device, ``C`` and the grid those of ``info``; ``decode(map, score_threshold)
  -> Detections`` in its own frame;
* a **fusion operator** (:class:`FusionOperator`): ``info`` the ego's card (the grid it fuses on);
  ``fuse(ego map, [members' maps], poses (K, 3), score_threshold) -> Detections`` in the ego frame,
  the maps of ``info``'s shape.

Nothing here imports or registers a plug-in: what is checked is an object the caller built.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from hydra_env.core.detections import Detections
from hydra_env.perception.types import ModelInfo

__all__ = ["DetectorModel", "FusionOperator", "PluginError", "check_detector", "check_fuse_inputs",
           "check_fusion_operator", "probe_cloud"]


class PluginError(ValueError):
    """A model that does not meet its protocol: one line naming the plug-in and the mismatch."""


@runtime_checkable
class DetectorModel(Protocol):
    """A collaborator's detector as the env uses it (module docstring)."""

    info: ModelInfo

    def encode(self, points: np.ndarray) -> torch.Tensor: ...

    def decode(self, features: torch.Tensor, score_threshold: float = 0.1) -> Detections: ...


@runtime_checkable
class FusionOperator(Protocol):
    """The ego's stage-1 fusion as the env uses it (module docstring)."""

    info: ModelInfo

    def fuse(self, ego_features: torch.Tensor, collaborator_features: Any, rel_poses: Any,
             score_threshold: float = 0.1) -> Detections: ...


def check_fuse_inputs(what: str, info: ModelInfo, ego_features: torch.Tensor, collaborator_features: Any,
                      rel_poses: Any) -> np.ndarray:
    """``rel_poses`` as ``(K, 3)`` float64 after checking what a ``fuse`` call gets: one pose per
    collaborator map, every map of ``info``'s ``(channels, ny, nx)``; else ``ValueError`` naming
    ``what`` (the caller, e.g. ``"fuse"``). For fusion operators, ours and a plug-in's alike."""
    poses = np.asarray(rel_poses, dtype=np.float64).reshape(-1, 3)
    if len(poses) != len(collaborator_features):
        raise ValueError(f"{what}: {len(collaborator_features)} collaborator maps but {len(poses)} poses")
    expected = _map_shape(info)
    for i, f in enumerate([ego_features, *collaborator_features]):
        if tuple(f.shape) != expected:
            who = "ego" if i == 0 else f"collaborator {i - 1}"
            raise ValueError(f"{what}: the {who} map must have shape {expected} (adapt it first); got {tuple(f.shape)}")
    return poses


def probe_cloud(seed: int = 0, n: int = 2000) -> np.ndarray:
    """``(n, 4)`` float32 points around a sensor (x, y within 40 m, z in [-1.8, 1], intensity in [0, 1]):
    the input the checks run a detector on."""
    rng = np.random.default_rng(seed)
    pts = np.empty((n, 4), dtype=np.float32)
    pts[:, :2] = rng.uniform(-40.0, 40.0, (n, 2))
    pts[:, 2] = rng.uniform(-1.8, 1.0, n)
    pts[:, 3] = rng.uniform(0.0, 1.0, n)
    return pts


def _fail(kind: str, name: str, problem: str) -> PluginError:
    return PluginError(f"{kind} plug-in {name!r}: {problem}")


def _map_shape(info: ModelInfo) -> tuple[int, int, int]:
    return info.feature_channels, info.feature_grid.ny, info.feature_grid.nx


def _check_info(kind: str, name: str, model: Any) -> ModelInfo:
    info = getattr(model, "info", None)
    if not isinstance(info, ModelInfo):
        raise _fail(kind, name, f"info must be a ModelInfo (its card: architecture, domain, grid, channels, voxel "
                                f"size); got {type(info).__name__}")
    return info


def _check_map(kind: str, name: str, what: str, value: Any, shape: tuple[int, int, int],
               device: torch.device | None) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise _fail(kind, name, f"{what} must return a torch.Tensor; got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise _fail(kind, name, f"{what} returned a map of shape {tuple(value.shape)}, but its card declares "
                                f"(channels, ny, nx) = {shape}")
    if value.dtype != torch.float32:
        raise _fail(kind, name, f"{what} returned {value.dtype}; maps are float32")
    if device is not None and value.device.type != device.type:
        raise _fail(kind, name, f"{what} returned a map on {value.device}, but the env runs on {device}")
    if not bool(torch.isfinite(value).all()):
        raise _fail(kind, name, f"{what} returned non-finite values")
    return value


def _check_detections(kind: str, name: str, what: str, value: Any) -> Detections:
    if not isinstance(value, Detections):
        raise _fail(kind, name, f"{what} must return Detections; got {type(value).__name__}")
    return value


def check_detector(model: Any, name: str, device: str | torch.device | None = None,
                   points: np.ndarray | None = None) -> ModelInfo:
    """``model``'s card after checking it meets :class:`DetectorModel` on ``points`` (default
    :func:`probe_cloud`) and, with ``device``, that its maps come back there; else :class:`PluginError`."""
    kind = "detector"
    for method in ("encode", "decode"):
        if not callable(getattr(model, method, None)):
            raise _fail(kind, name, f"has no {method}() (a detector has info, encode(points) and decode(map))")
    info = _check_info(kind, name, model)
    where = None if device is None else torch.device(device)
    features = _check_map(kind, name, "encode(points)", model.encode(probe_cloud() if points is None else points),
                          _map_shape(info), where)
    _check_detections(kind, name, "decode(map)", model.decode(features, 0.1))
    return info


def check_fusion_operator(model: Any, name: str, ego: ModelInfo | None = None,
                          device: str | torch.device | None = None) -> ModelInfo:
    """``model``'s card after checking it meets :class:`FusionOperator` (and, with ``ego``, that it fuses
    on the ego's grid and channels) on a probe: the ego's map and one member's, a metre apart; else
    :class:`PluginError`."""
    kind = "fusion operator"
    if not callable(getattr(model, "fuse", None)):
        raise _fail(kind, name, "has no fuse() (a fusion operator has info and fuse(ego map, maps, poses))")
    info = _check_info(kind, name, model)
    shape = _map_shape(info)
    if ego is not None and (shape != _map_shape(ego) or info.feature_grid != ego.feature_grid):
        raise _fail(kind, name, f"fuses maps of (channels, ny, nx) = {shape} on {info.feature_grid}, but the ego "
                                f"{ego.name!r} sends {_map_shape(ego)} on {ego.feature_grid}")
    where = torch.device("cpu") if device is None else torch.device(device)
    generator = torch.Generator().manual_seed(0)
    maps = [torch.rand(shape, generator=generator).to(where) for _ in range(2)]
    out = model.fuse(maps[0], [maps[1]], np.array([[1.0, 0.0, 0.0]]), 0.1)
    _check_detections(kind, name, "fuse(...)", out)
    return info
