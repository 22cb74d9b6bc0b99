"""Action-independent perception of the environment, computed once and cached.

For every (frame, entity, model, domain) the env needs the entity's scan, its detector's message
(feature map + boxes), the ego's local decoding of that map (B_pred) and which objects the scan
hits. None of it depends on actions, so :class:`Perception` computes each on first use and keeps
it in a bounded LRU (:class:`LRUCache`), whose size and memory are reported in ``stats``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from hydra_env.data.frame import Frame, FrameSource, count_hits
from hydra_env.env.types import Message
from hydra_env.perception import zoo
from hydra_env.perception.adapt import adapt_to
from hydra_env.perception.detector import Detector
from hydra_env.perception.grid import base_frame_points, crop_to_range
from hydra_env.perception.types import Detections, ModelInfo

__all__ = ["CacheStats", "LRUCache", "Perception"]

T = TypeVar("T")

STAGE1_ENTRIES = 1024
"""Stage-1 results kept (a few kB each, in their own LRU: noisy poses miss, and their entries must
not evict the feature maps)."""


def _nbytes(value: Any) -> int:
    """Approximate memory held by a cached value (arrays, tensors, dataclasses of them)."""
    if isinstance(value, torch.Tensor):
        return value.element_size() * value.nelement()
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if isinstance(value, (tuple, list)):
        return sum(_nbytes(v) for v in value)
    if isinstance(value, dict):
        return sum(_nbytes(v) for v in value.values())
    if hasattr(value, "__dataclass_fields__"):
        return sum(_nbytes(getattr(value, f)) for f in value.__dataclass_fields__)
    return 0


@dataclass
class CacheStats:
    """Hits, misses and size of the perception cache."""

    hits: int = 0
    misses: int = 0
    entries: int = 0
    nbytes: int = 0
    compute_s: float = 0.0  # time spent computing misses
    by_kind: dict[str, int] = field(default_factory=dict)


class LRUCache:
    """A least-recently-used map from keys to computed values, bounded in entries and in bytes."""

    def __init__(self, max_entries: int, max_bytes: int | None = None) -> None:
        if max_entries < 0:
            raise ValueError(f"LRUCache: max_entries must be >= 0; got {max_entries}")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"LRUCache: max_bytes must be >= 0 or None; got {max_bytes}")
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self._data: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self.stats = CacheStats()

    def get(self, key: Hashable, compute: Callable[[], T]) -> T:
        """The value of ``key``, computed with ``compute()`` on a miss."""
        if key in self._data:
            self._data.move_to_end(key)
            self.stats.hits += 1
            return self._data[key][0]
        self.stats.misses += 1
        t0 = time.perf_counter()
        value = compute()
        self.stats.compute_s += time.perf_counter() - t0
        if self.max_entries == 0:
            return value
        size = _nbytes(value)
        self._data[key] = (value, size)
        self.stats.nbytes += size
        kind = str(key[0]) if isinstance(key, tuple) and key else "?"
        self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + 1
        while len(self._data) > self.max_entries or (
                self.max_bytes is not None and self.stats.nbytes > self.max_bytes and len(self._data) > 1):
            old_key, (_, old_size) = self._data.popitem(last=False)
            self.stats.nbytes -= old_size
            old_kind = str(old_key[0]) if isinstance(old_key, tuple) and old_key else "?"
            self.stats.by_kind[old_kind] -= 1
        self.stats.entries = len(self._data)
        return value

    def clear(self) -> None:
        self._data.clear()
        self.stats = CacheStats()

    def __len__(self) -> int:
        return len(self._data)


class Perception:
    """Scans, messages, local decodings and hit counts of a frame source, cached.

    ``ego_model`` names the zoo model whose collaborative path (fusion net + fused head) the ego
    runs; other models load from the zoo on first use. All models run in eval mode, no autograd.
    """

    def __init__(self, source: FrameSource, ego_model: str = "pp-d0-s0", cache_entries: int = 4096,
                 zoo_dir: str | None = None, score_threshold: float = 0.1, cache_mb: float | None = 1024.0) -> None:
        self.source = source
        self.zoo_dir = zoo_dir
        self.score_threshold = score_threshold
        self.collaborative = zoo.load_collaborative(ego_model, zoo_dir)
        self.ego_info: ModelInfo = self.collaborative.info
        self._models: dict[str, Detector] = {ego_model: self.collaborative.detector}
        self.cache = LRUCache(cache_entries, None if cache_mb is None else int(cache_mb * 2**20))
        self.stage1_cache = LRUCache(min(cache_entries, STAGE1_ENTRIES))

    # -- models -----------------------------------------------------------------------------
    def model(self, name: str) -> Detector:
        """The zoo detector ``name`` (loaded once)."""
        if name not in self._models:
            self._models[name] = zoo.load(name, self.zoo_dir)
        return self._models[name]

    def model_info(self, name: str) -> ModelInfo:
        if name in self._models:
            return self._models[name].info
        return zoo.card(name, self.zoo_dir).info

    # -- per frame --------------------------------------------------------------------------
    def truth(self, sequence: int, index: int) -> Frame:
        """Objects, agents and true poses of a frame (no scans)."""
        return self.cache.get(("truth", sequence, index), lambda: self.source.truth(sequence, index))

    def points(self, sequence: int, index: int, entity: int, domain: str) -> np.ndarray:
        """Base-frame points of entity index ``entity`` (cropped to the shared detection range)."""
        def compute() -> np.ndarray:
            scan = self.source.scan(sequence, index, entity, domain)
            height = self.truth(sequence, index).agent_sensor_heights[entity]
            return crop_to_range(base_frame_points(scan.points, height), self.ego_info.feature_grid)

        return self.cache.get(("points", sequence, index, entity, domain), compute)

    def hit_counts(self, sequence: int, index: int, entity: int, domain: str) -> np.ndarray:
        """``(N,)`` points of the scan on each object of the frame (object order of the frame)."""
        def compute() -> np.ndarray:
            scan = self.source.scan(sequence, index, entity, domain)
            return count_hits(self.truth(sequence, index).object_ids, scan.hit_ids)

        return self.cache.get(("hits", sequence, index, entity, domain), compute)

    @torch.no_grad()
    def message(self, sequence: int, index: int, entity: int, model: str, domain: str) -> Message:
        """The message of entity index ``entity`` running ``model`` on its ``domain`` scan."""
        def compute() -> Message:
            det = self.model(model)
            features = det.encode(self.points(sequence, index, entity, domain))
            return Message(features, det.decode(features, self.score_threshold), det.info)

        return self.cache.get(("message", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def local_decoding(self, sequence: int, index: int, entity: int, model: str, domain: str) -> Detections:
        """B_pred: the ego's collaborative path on that message's map alone (through ``adapt``)."""
        def compute() -> Detections:
            msg = self.message(sequence, index, entity, model, domain)
            return self.collaborative.local_decode(msg.features, msg.info, self.score_threshold)

        return self.cache.get(("local", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def adapted(self, sequence: int, index: int, entity: int, model: str, domain: str) -> torch.Tensor:
        """The message's map resampled to the ego's grid and channels (what a naive ego fuses)."""
        msg = self.message(sequence, index, entity, model, domain)
        if msg.info.feature_channels == self.ego_info.feature_channels and msg.info.feature_grid == self.ego_info.feature_grid:
            return msg.features  # same shape: adapt is the identity, nothing to cache twice

        def compute() -> torch.Tensor:
            msg = self.message(sequence, index, entity, model, domain)
            return adapt_to(msg.features, msg.info, self.ego_info)

        return self.cache.get(("adapted", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def stage1(self, sequence: int, index: int, domain: str, members: Sequence[tuple[int, str, str]],
               poses: np.ndarray) -> Detections:
        """Intermediate fusion of the ego's map with ``members`` ``(entity, model, domain)`` placed at
        ``poses`` ``(M, 3)`` (ego frame). Cached on the exact pose values: a frame replayed with the
        same routes and poses (clean or fixed-bias noise, as when training a router) is fused once."""
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        key = ("stage1", sequence, index, domain, tuple(members), poses.tobytes())
        return self.stage1_cache.get(key, lambda: self._fuse(sequence, index, domain, members, poses))

    @torch.no_grad()
    def ego_alone(self, sequence: int, index: int, domain: str) -> Detections:
        """Stage 1 with no intermediate collaborator: the ego's own detector (its message's boxes).

        Nothing is fused, so the ego decodes its map with the head its detector was trained with,
        as the paper's no-fusion and late-fusion baselines do; the fused path alone measured 0.03-0.05
        AP@0.5 below it (``docs/benchmarks.md``), and routing the ego alone through it made LATE and
        no fusion look worse than they are."""
        return self.message(sequence, index, 0, self.ego_info.name, domain).detections

    def _fuse(self, sequence: int, index: int, domain: str, members: Sequence[tuple[int, str, str]],
              poses: np.ndarray) -> Detections:
        """The ego's collaborative path over its own map and ``members``' adapted maps at ``poses``."""
        ego_f = self.message(sequence, index, 0, self.ego_info.name, domain).features
        maps = [self.adapted(sequence, index, e, m, d) for e, m, d in members]
        return self.collaborative.fuse(ego_f, maps, poses, self.score_threshold)
