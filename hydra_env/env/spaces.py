"""Observation and action spaces, and packing of detections into fixed-shape padded arrays.

Collaborator observation (``Dict``): its transmitted boxes (its own frame) and the ego's local
decoding of its map, each ``(K, 8)`` = box (7) + score with labels ``(K,)`` and a mask ``(K,)``
(highest scores first, zero padded); its reported pose relative to the ego ``(x, y, yaw)``; the
architecture it claims (index into ``ARCHITECTURES``); ``action_mask`` over its ``Discrete(3)``
routes; optionally its feature map adapted to the ego's grid. Ego observation: its own boxes,
labels and mask, the number of live collaborators and ``action_mask``, one flat ``MultiBinary(5)``
numpy vector over the concatenated choices of its ``MultiDiscrete([3, 2])`` action (3 alignment
bits, then 2 smoothing bits; PettingZoo's and TorchRL's convention: every mask is a numpy array).
Gymnasium's ``MultiDiscrete.sample(mask=...)`` takes a *tuple* of per-component masks instead; the
ego's action space (:class:`EgoActionSpace`, a ``MultiDiscrete``) also takes the flat vector and
splits it (:func:`split_ego_mask`) — the only place the tuple exists.

:func:`copy_tree` is how the env and its wrappers hand observations and infos out: fresh,
writeable copies that share no memory with anything the env keeps.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from hydra_env.core.classes import CLASS_NAMES
from hydra_env.env.types import Alignment, Route
from hydra_env.core.detections import Detections
from hydra_env.perception.types import ARCHITECTURES, ModelInfo

__all__ = ["EGO_MASK_SIZE", "SMOOTHING_CHOICES", "EgoActionSpace", "action_space_collaborator", "action_space_ego",
           "copy_tree", "observation_space_collaborator", "observation_space_ego", "pack_detections", "split_ego_mask",
           "unpack_boxes", "unpack_detections", "zero_sample"]

_BOX = np.float32
SMOOTHING_CHOICES = 2
"""The ego's smoothing flag: 0 off, 1 on."""
_EGO_NVEC = (len(Alignment), SMOOTHING_CHOICES)
"""Choices of the ego's action components: alignment (0 NONE, 1 COALIGN, 2 AG_PGO), smoothing (0/1)."""
EGO_MASK_SIZE = sum(_EGO_NVEC)
"""Length of the ego's flat ``action_mask`` (3 alignment bits, then 2 smoothing bits)."""


def copy_tree(value: Any) -> Any:
    """A deep copy of an observation or info tree: dicts, lists and tuples rebuilt, numpy arrays
    copied (writeable, even from a read-only view), torch tensors turned into numpy copies;
    immutable leaves (numbers, strings, None, numpy scalars, enums) kept as they are."""
    if isinstance(value, np.ndarray):
        return np.array(value, copy=True)
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy().copy()
    if isinstance(value, Mapping):
        return {k: copy_tree(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return tuple(copy_tree(v) for v in value)
    if isinstance(value, list):
        return [copy_tree(v) for v in value]
    return value


def zero_sample(space: spaces.Space) -> Any:
    """An all-zeros element of ``space`` (nested for Dict / Tuple; ``start`` for Discrete): what an
    empty slot or an absent agent observes."""
    if isinstance(space, spaces.Dict):
        return {k: zero_sample(s) for k, s in space.spaces.items()}
    if isinstance(space, spaces.Tuple):
        return tuple(zero_sample(s) for s in space.spaces)
    if isinstance(space, spaces.Discrete):
        return int(space.start)
    return np.zeros(space.shape, dtype=space.dtype)


def _det_spaces(prefix: str, k: int) -> dict[str, spaces.Space]:
    """The spaces of ``k`` packed detections under ``prefix`` (see :func:`pack_detections`)."""
    return {
        prefix: spaces.Box(-np.inf, np.inf, (k, 8), _BOX),
        f"{prefix}_labels": spaces.MultiDiscrete(np.full(k, len(CLASS_NAMES), dtype=np.int64)),
        f"{prefix}_mask": spaces.MultiBinary(k),
    }


def pack_detections(prefix: str, detections: Detections, k: int) -> dict[str, np.ndarray]:
    """The ``k`` highest-scoring detections as ``prefix`` ``(k, 8)``, ``prefix_labels``, ``prefix_mask``."""
    order = np.argsort(-detections.scores, kind="stable")[:k]
    n = len(order)
    boxes = np.zeros((k, 8), dtype=_BOX)
    boxes[:n, :7] = detections.boxes[order]
    boxes[:n, 7] = detections.scores[order]
    labels = np.zeros(k, dtype=np.int64)
    labels[:n] = detections.labels[order]
    mask = np.zeros(k, dtype=np.int8)
    mask[:n] = 1
    return {prefix: boxes, f"{prefix}_labels": labels, f"{prefix}_mask": mask}


def unpack_boxes(prefix: str, packed: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Boxes ``(K, 7)`` and scores ``(K,)`` (float64, highest score first) of the masked rows that
    :func:`pack_detections` packed under ``prefix``: what needs no labels reads only these."""
    mask = np.asarray(packed[f"{prefix}_mask"], dtype=bool)
    rows = np.asarray(packed[prefix], dtype=np.float64)[mask]
    return rows[:, :7], rows[:, 7]


def unpack_detections(prefix: str, packed: Mapping[str, Any]) -> Detections:
    """The detections :func:`pack_detections` packed under ``prefix`` (its inverse): the masked rows,
    highest score first, as float64 boxes and scores and int64 labels."""
    boxes, scores = unpack_boxes(prefix, packed)
    mask = np.asarray(packed[f"{prefix}_mask"], dtype=bool)
    return Detections(boxes, scores, np.asarray(packed[f"{prefix}_labels"], dtype=np.int64)[mask])


def observation_space_collaborator(k: int, feature_shape: tuple[int, int, int] | None = None,
                                   routes: int = len(Route), route_bytes: bool = False) -> spaces.Dict:
    """A collaborator's observation (module docstring); ``feature_shape`` adds its adapted feature map;
    ``routes``: the size of its action space (the mask's length; more than 3 with ``feature_codecs``);
    ``route_bytes`` (under links) adds each route's message size in bytes (float64)."""
    entries: dict[str, spaces.Space] = {
        **_det_spaces("detections", k),
        **_det_spaces("local_detections", k),
        "pose": spaces.Box(-np.inf, np.inf, (3,), _BOX),
        "architecture": spaces.Discrete(len(ARCHITECTURES)),
        "action_mask": spaces.MultiBinary(routes),
    }
    if feature_shape is not None:
        entries["features"] = spaces.Box(-np.inf, np.inf, feature_shape, np.float32)
    if route_bytes:
        entries["route_bytes"] = spaces.Box(0.0, np.inf, (routes,), np.float64)
    return spaces.Dict(entries)


def observation_space_ego(k: int, max_agents: int, evidence_cells: int | None = None) -> spaces.Dict:
    """The ego's observation (module docstring), with up to ``max_agents`` live collaborators; with
    ``evidence_cells`` (``EnvConfig.observe_ray_evidence``) its rays' ``(n, n)`` passes and hits."""
    extra = {} if evidence_cells is None else {
        name: spaces.Box(0, np.iinfo(np.int32).max, (evidence_cells, evidence_cells), np.int32)
        for name in ("ray_passes", "ray_hits")}
    return spaces.Dict({
        **_det_spaces("detections", k),
        "num_collaborators": spaces.Discrete(max_agents + 1),
        "action_mask": spaces.MultiBinary(EGO_MASK_SIZE),
        **extra,
    })


def action_space_collaborator(routes: int = len(Route)) -> spaces.Discrete:
    """``0 DROP, 1 LATE, 2 INTERMEDIATE`` (and ``3 + i``: INTERMEDIATE through ``feature_codecs[i]``)."""
    return spaces.Discrete(routes)


def split_ego_mask(mask: Any) -> tuple[np.ndarray, ...]:
    """The ego's flat ``action_mask`` as the tuple of per-component masks (alignment ``(3,)``,
    smoothing ``(2,)``) that Gymnasium's ``MultiDiscrete.sample(mask=...)`` takes; a tuple passes through."""
    if isinstance(mask, tuple):
        return mask
    flat = np.asarray(mask)
    if flat.shape != (EGO_MASK_SIZE,):
        raise ValueError(f"the ego's action_mask must be a flat vector of {EGO_MASK_SIZE} (3 alignment bits, then "
                         f"2 smoothing bits) or a tuple of per-component masks; got shape {flat.shape}")
    return tuple(np.split(flat, np.cumsum(_EGO_NVEC)[:-1]))


class EgoActionSpace(spaces.MultiDiscrete):
    """The ego's ``MultiDiscrete([3, 2])`` whose ``sample`` also takes the flat ``action_mask`` (or a
    flat probability vector) of the observation, so that ``space.sample(mask=obs["action_mask"])``
    works as it does for the collaborators' ``Discrete`` (PettingZoo's tests sample that way)."""

    def __init__(self) -> None:
        super().__init__(np.array(_EGO_NVEC, dtype=np.int64))

    def sample(self, mask: Any = None, probability: Any = None) -> np.ndarray:
        """A random action; ``mask`` / ``probability``: flat ``(5,)`` vectors or Gymnasium's tuples."""
        return super().sample(mask=None if mask is None else split_ego_mask(mask),
                              probability=None if probability is None else split_ego_mask(probability))


def action_space_ego() -> EgoActionSpace:
    """``[alignment (0 NONE, 1 COALIGN, 2 AG_PGO), smoothing (0 off, 1 on)]``."""
    return EgoActionSpace()


def architecture_index(info: ModelInfo) -> int:
    """The ``architecture`` value of an observation: the index of the claimed architecture."""
    return ARCHITECTURES.index(info.arch)
