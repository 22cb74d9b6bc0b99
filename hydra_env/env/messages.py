"""The env's action-independent messages, computed once per frame and cached (fusion is not here:
:mod:`hydra_env.env.pipeline` fuses, and memoizes its stage-1 results through this cache).

For every (frame, agent, model, domain) the env needs the agent's scan, its detector's message
(feature map + boxes), the ego's local decoding of that map (B_pred) and which objects the scan
hits. None of it depends on actions, so :class:`MessageCache` computes each on first use and
keeps it in a bounded LRU (:class:`~hydra_env.env.cache.LRUCache`), whose size and memory are
reported in ``stats``. Each scan is ray-cast once: its points (for the detector) and its hit
counts (for the ground truth) are derived together and cached as one :class:`ScanProducts`.

Agents are named here by their *agent index*, their row in the frame's agent arrays (0 is the
ego; :meth:`hydra_env.data.frame.Frame.agent_index` maps a world id to it).

Cached arrays of ``OFFHEAP_MIN_BYTES`` or more get a memory map of their own, so that evicting a
feature map returns its pages to the OS instead of leaving a hole in the malloc heap, which made a
churn soak's RSS 2.0 GB and growing for ``cache_mb=1024`` (see docs/benchmarks.md).

With a message store (``store=``, :mod:`hydra_env.env.message_store`, built by
:mod:`hydra_env.env.store_build` through this class's own methods), messages, local decodings,
confidences and hit counts are read from it first: maps as zero-copy views of its memory-mapped
files, outside the LRU (the page cache holds them). What it lacks is computed as without it, and
counted in ``store.stats``; the values are the same either way, bit for bit. A store built for other
settings (:meth:`MessageCache.fingerprint`, each model's card digest) is refused on construction.

With ``products=`` another cache (same frame source, zoo, score threshold, crop grid, device and
store) serves this one's truths, scans, hit counts, detector messages and confidences: what does not
depend on the ego's model or aligners. A bench job's ``heal`` and ``e2e`` envs (other aligners, another
ego model) then ray-cast and encode each scan once with the plain cache instead of once per cache;
their own local decodings, aligned or adapted maps and stage-1 results stay their own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any
from dataclasses import dataclass, replace

import numpy as np
import torch

from hydra_env.collab.occupancy import EVIDENCE_CELL, ray_evidence
from hydra_env.comm.codecs import Codec, Dense
from hydra_env.core.detections import Detections
from hydra_env.data.frame import Frame, FrameSource, count_hits
from hydra_env.geometry.transforms import se2_relative
from hydra_env.env.attacks import ActiveAttack, attacked_message
from hydra_env.env.cache import LRUCache
from hydra_env.env.message_store import MessageStore, StoreFingerprint, source_fingerprint
from hydra_env.env.types import EGO_INDEX, Message
from hydra_env.perception import zoo
from hydra_env.perception.adapt import adapt_to
from hydra_env.core.plugins import is_plugin_model, plugin_target
from hydra_env.perception.plugin_models import load_plugin
from hydra_env.perception.protocols import DetectorModel, FusionOperator
from hydra_env.perception.device import check_on_device, resolve_device
from hydra_env.perception.grid import base_frame_points, crop_to_range
from hydra_env.perception.types import ModelInfo
from hydra_env.runtime import HEAP_SLACK, HeapTrimmer

__all__ = ["OFFHEAP_MIN_BYTES", "STAGE1_ENTRIES", "Member", "MessageCache", "ScanProducts", "cache_for_config",
           "message_cache_settings", "serves_products"]

STAGE1_ENTRIES = 1024
"""Stage-1 results kept (a few kB each, in their own LRU: noisy poses miss, and their entries must
not evict the feature maps)."""

OFFHEAP_MIN_BYTES = 256 * 2**10
"""Cached arrays at least this large get a memory map of their own (feature maps, point clouds,
adapted maps: 0.3-8 MB); smaller ones (boxes, hit counts, truth) stay in the heap, where they are
too small to fragment it."""

_STAT_NAMES = {"hit_counts": "hits", "message": "message", "local_decoding": "local", "confidence": "confidence"}
"""The store's products by method name, and the name its ``stats`` count them under."""

Member = tuple[int, str, str]
"""An intermediate collaborator of stage 1: ``(agent index, model, domain)``."""


@dataclass(frozen=True, eq=False)
class ScanProducts:
    """What the env keeps of one LiDAR scan: both products of a single ray cast."""

    points: np.ndarray  # (P, 4) base-frame points, cropped to the shared detection range
    hit_counts: np.ndarray  # (N,) points on each object of the frame (object order of the frame)


class MessageCache:
    """Scans, messages, local decodings and hit counts of a frame source, cached, plus the memo of
    stage-1 results (:meth:`memoized_stage1`).

    ``ego_model`` names the zoo model whose collaborative path (fusion net + fused head) the ego
    runs; other models load from the zoo on first use. All models run in eval mode, no autograd.
    After each miss of either cache, ``heap_trimmer`` returns the malloc heap's free pages when
    the RSS beyond the caches' bytes has grown by ``heap_slack`` since its last trim (None: never;
    see :mod:`hydra_env.runtime`). ``aligners`` names zoo aligners trained for ``ego_model``: a
    message of an aligner's sender model is aligned by it (for stage 1 and the local decoding)
    instead of adapted; an aligner with its own encoder encodes the agent's scan itself. ``store``: a
    message store folder read before computing (module docstring); ``MessageStoreMismatch`` if it
    was built for other settings, ``MessageStoreError`` if it is no store or is corrupt.

    Plug-ins (``docs/plugins.md``): a model ``"plugin:NAME"`` is a detector plug-in, loaded on first
    use under the trust rules (``allow_modules``: the modules whose ``module:factory`` may be
    imported) and checked against its protocol; a store never holds its messages (it has no zoo
    card), so they are always computed. ``fusion_operator`` names a fusion-operator plug-in that
    runs stage 1 (:attr:`fuser`) instead of the ego model's own fusion net, checked against the
    ego's card on construction; local decodings stay the ego model's.
    """

    def __init__(self, source: FrameSource, ego_model: str = "pp-d0-s0", cache_entries: int = 4096,
                 zoo_dir: str | None = None, score_threshold: float = 0.1, cache_mb: float | None = 1024.0,
                 heap_slack: int | None = HEAP_SLACK, aligners: Sequence[str] = (), store: str | None = None,
                 device: str = "cpu", products: MessageCache | None = None, fusion_operator: str | None = None,
                 allow_modules: Sequence[str] = ()) -> None:
        self.source = source
        self.zoo_dir = zoo_dir
        self.score_threshold = score_threshold
        self.device = resolve_device(device)  # refuses a CUDA device torch cannot use, before any model loads
        self.collaborative = zoo.load_collaborative(ego_model, zoo_dir).to(self.device)
        self.ego_info: ModelInfo = self.collaborative.info
        self._models: dict[str, DetectorModel] = {ego_model: self.collaborative.detector}
        self.allow_modules = tuple(allow_modules)  # modules whose module:factory plug-ins may be imported
        self.fusion_name = fusion_operator
        self.fuser: FusionOperator = self.collaborative  # stage 1 (pipeline.fuse_members): the ego's net or a plug-in
        if fusion_operator is not None:
            self.fuser = load_plugin("fusion operator", fusion_operator, self.allow_modules, ego=self.ego_info,
                                     device=str(self.device))
        self.aligner_names = tuple(aligners)
        self.aligners = {k: a.to(self.device) for k, a in _load_aligners(aligners, ego_model, zoo_dir).items()}
        self.store_path = store  # a message store (EnvConfig.message_store): read before computing
        self._infos: dict[str, ModelInfo] = {}
        self.heap_trimmer = HeapTrimmer(heap_slack)
        self.cache = LRUCache(cache_entries, None if cache_mb is None else int(cache_mb * 2**20),
                              offheap_min_bytes=OFFHEAP_MIN_BYTES, on_miss=self._after_miss)
        self.stage1_cache = LRUCache(min(cache_entries, STAGE1_ENTRIES), offheap_min_bytes=OFFHEAP_MIN_BYTES,
                                     on_miss=self._after_miss)
        self.store: MessageStore | None = None
        self.products: MessageCache | None = None
        if products is not None:
            _check_products(self, products)
            self.products = products
        if store is not None:
            self.store = MessageStore(store, self.fingerprint(), lambda name: zoo.card(name, zoo_dir).sha256)

    def _shares_message(self, model: str) -> bool:
        """Whether ``products`` serves ``model``'s messages: every model but this cache's own ego model,
        unless that is the products cache's ego model too (the same detector weights)."""
        return self.products is not None and (model != self.ego_info.name or model == self.products.ego_info.name)

    def fingerprint(self) -> StoreFingerprint:
        """What a message store must have been built for to serve this cache: the frame source, the ego
        model and its card digest, ``score_threshold``, the crop grid, the aligners (by card digest) and
        the device type (a store computed on a GPU serves GPU envs only, a CPU store CPU envs)."""
        from dataclasses import asdict

        from hydra_env.perception.aligner_zoo import aligner_card

        ego = self.ego_info.name
        return StoreFingerprint(
            source=source_fingerprint(self.source), ego_model=ego, ego_sha256=zoo.card(ego, self.zoo_dir).sha256,
            score_threshold=self.score_threshold, crop_grid=asdict(self.ego_info.feature_grid),
            aligners=tuple((n, aligner_card(n, self.zoo_dir).sha256) for n in self.aligner_names),
            device=self.device.type)

    @property
    def settings(self) -> dict[str, Any]:
        """What this cache computes from beside its frame source (:func:`message_cache_settings` of the
        config that would build it): envs whose configs give the same settings may share it."""
        out = {"ego_model": self.ego_info.name, "zoo_dir": self.zoo_dir, "score_threshold": self.score_threshold,
               "feature_aligners": self.aligner_names, "message_store": self.store_path, "device": str(self.device)}
        if self.fusion_name is not None:  # only then: today's settings keep their keys
            out["fusion_operator"] = self.fusion_name
        return out

    def _stored(self, kind: str, sequence: int, index: int, *key: Any) -> Any:
        """The store's ``kind`` product (``hit_counts``, ``message``, ``local_decoding``, ``confidence``)
        of frame ``(sequence, index)`` and ``key``, counted as a hit or miss; None without a store, for a
        frame it does not hold (its truth checked against the env's once) or a row it lacks."""
        if self.store is None or not self.store.check_frame(sequence, index, lambda: self.frame(sequence, index)):
            return None
        stored = getattr(self.store, kind)(sequence, index, *key)
        self.store.stats.count(_STAT_NAMES[kind], stored is not None)
        return stored

    def _after_miss(self) -> None:
        """Trim the heap if the memory outside both caches has crept up (see ``heap_trimmer``)."""
        self.heap_trimmer.check(self.cache.stats.nbytes + self.stage1_cache.stats.nbytes)

    # -- models -----------------------------------------------------------------------------
    def model(self, name: str) -> DetectorModel:
        """The detector ``name``: a zoo model, or a plug-in ``"plugin:NAME"`` (loaded once, each)."""
        if name not in self._models:
            if is_plugin_model(name):
                self._load_plugin(name)
            else:
                check_on_device(self.model_info(name).arch, name, self.device)
                self._models[name] = zoo.load(name, self.zoo_dir).to(self.device)
        return self._models[name]

    def _load_plugin(self, name: str) -> None:
        """Import (under the trust rules), build and check the detector plug-in ``name``; its card is
        kept under the env's name for it, so that messages, kinds and stores name it as the config does."""
        model = load_plugin("detector", plugin_target(name), self.allow_modules, device=str(self.device))
        self._infos[name] = replace(model.info, name=name)
        self._models[name] = model

    def model_info(self, name: str) -> ModelInfo:
        """Metadata of detector ``name``: a zoo model's from its card (the weights need not be loaded), a
        plug-in's from the plug-in (which loads it: :meth:`model`)."""
        if is_plugin_model(name):
            self.model(name)
            return self._infos[name]
        if name in self._models:
            return self._models[name].info
        if name not in self._infos:
            self._infos[name] = zoo.card(name, self.zoo_dir).info
        return self._infos[name]

    # -- per frame --------------------------------------------------------------------------
    def frame(self, sequence: int, index: int) -> Frame:
        """Objects, agents and true poses of a frame (no scans: the source's ``truth``)."""
        if self.products is not None:
            return self.products.frame(sequence, index)
        return self.cache.get(("truth", sequence, index), lambda: self.source.truth(sequence, index))

    def scan(self, sequence: int, index: int, agent_index: int, domain: str) -> ScanProducts:
        """Points and hit counts of the agent's ``domain`` scan, from one ray cast."""
        if self.products is not None:
            return self.products.scan(sequence, index, agent_index, domain)
        return self.cache.get(("scan", sequence, index, agent_index, domain),
                              lambda: self._cast(sequence, index, agent_index, domain))

    def _cast(self, sequence: int, index: int, agent_index: int, domain: str) -> ScanProducts:
        """Ray-cast the scan and derive both of its products."""
        scan = self.source.scan(sequence, index, agent_index, domain)
        frame = self.frame(sequence, index)
        points = crop_to_range(base_frame_points(scan.points, frame.agent_sensor_heights[agent_index]),
                               self.ego_info.feature_grid)
        return ScanProducts(points, count_hits(frame.object_ids, scan.hit_ids))

    def points(self, sequence: int, index: int, agent_index: int, domain: str) -> np.ndarray:
        """Base-frame points of the agent's scan (cropped to the shared detection range)."""
        return self.scan(sequence, index, agent_index, domain).points

    def hit_counts(self, sequence: int, index: int, agent_index: int, domain: str) -> np.ndarray:
        """``(N,)`` points of the scan on each object of the frame (object order of the frame)."""
        if self.products is not None:
            return self.products.hit_counts(sequence, index, agent_index, domain)
        stored = self._stored("hit_counts", sequence, index, agent_index, domain)
        if stored is not None:
            return stored
        return self.scan(sequence, index, agent_index, domain).hit_counts

    @torch.no_grad()
    def message(self, sequence: int, index: int, agent_index: int, model: str, domain: str, *,
                attack: ActiveAttack | None = None) -> Message:
        """The message of the agent running ``model`` on its ``domain`` scan; with ``attack``, the one
        that attacker sends instead (:func:`hydra_env.env.attacks.attacked_message`)."""
        if attack is not None:
            return self.cache.get(("message", sequence, index, agent_index, model, domain, attack),
                                  lambda: self._attacked(sequence, index, agent_index, model, domain, attack))
        if self._shares_message(model):
            return self.products.message(sequence, index, agent_index, model, domain)  # type: ignore[union-attr]

        def compute() -> Message:
            det = self.model(model)
            features = det.encode(self.points(sequence, index, agent_index, domain))
            return Message(features, det.decode(features, self.score_threshold), self.model_info(model))

        stored = self._stored("message", sequence, index, agent_index, model, domain)
        if stored is not None:
            return Message(stored[0], stored[1], self.model_info(model))
        return self.cache.get(("message", sequence, index, agent_index, model, domain), compute)

    def _attacked(self, sequence: int, index: int, agent_index: int, model: str, domain: str,
                  attack: ActiveAttack) -> Message:
        """The attacker's message of that frame, from its honest one and the frame's true poses."""
        honest = self.message(sequence, index, agent_index, model, domain)
        frame = self.frame(sequence, index)
        ego_in_sender = se2_relative(frame.agent_poses[agent_index], frame.agent_poses[EGO_INDEX])
        ego_map = self.ego_message(sequence, index, attack.ego_domain).features if attack.attack.attacks_map else None
        return attacked_message(honest, attack, ego_in_sender, self.collaborative, self._to_ego_grid(model), ego_map,
                                self.score_threshold)

    def _to_ego_grid(self, model: str) -> Callable[[torch.Tensor], torch.Tensor]:
        """How a sent map of ``model`` reaches the ego's grid, differentiably: its aligner, else ``adapt``."""
        if model in self.aligners:
            aligner = self.aligners[model]
            if aligner.encoder is not None:
                raise ValueError(f"{model}: its aligner encodes the scan itself, so no sent map can be attacked")
            return aligner
        info = self.model_info(model)
        return lambda x: adapt_to(x, info, self.ego_info)

    @torch.no_grad()
    def local_decoding(self, sequence: int, index: int, agent_index: int, model: str, domain: str, *,
                       attack: ActiveAttack | None = None) -> Detections:
        """B_pred: the ego's collaborative path on that message's map alone (through its model's
        aligner if one is loaded, else through ``adapt``); of the attacked map with ``attack``."""
        if attack is not None:
            key = ("local", sequence, index, agent_index, model, domain, attack)
            return self.cache.get(key, lambda: self.collaborative.decode_alone(
                self.adapted(sequence, index, agent_index, model, domain, attack=attack), self.score_threshold))

        def compute() -> Detections:
            if model in self.aligners:
                mapped = self.adapted(sequence, index, agent_index, model, domain)
                return self.collaborative.decode_alone(mapped, self.score_threshold)
            msg = self.message(sequence, index, agent_index, model, domain)
            return self.collaborative.local_decode(msg.features, msg.info, self.score_threshold)

        stored = self._stored("local_decoding", sequence, index, agent_index, model, domain)
        if stored is not None:
            return stored
        return self.cache.get(("local", sequence, index, agent_index, model, domain), compute)

    @torch.no_grad()
    def confidence(self, sequence: int, index: int, agent_index: int, model: str, domain: str, *,
                   attack: ActiveAttack | None = None) -> np.ndarray:
        """``(H, W)``: the sender's own head's confidence on its map (what a sparse codec thresholds)."""
        if attack is not None:
            return self.cache.get(("confidence", sequence, index, agent_index, model, domain, attack),
                                  lambda: self.confidence_of(model)(
                                      self.message(sequence, index, agent_index, model, domain, attack=attack).features))
        if self._shares_message(model):
            return self.products.confidence(sequence, index, agent_index, model, domain)  # type: ignore[union-attr]

        def compute() -> np.ndarray:
            msg = self.message(sequence, index, agent_index, model, domain)
            return self.confidence_of(model)(msg.features)

        stored = self._stored("confidence", sequence, index, agent_index, model, domain)
        if stored is not None:
            return stored
        return self.cache.get(("confidence", sequence, index, agent_index, model, domain), compute)

    def confidence_of(self, model: str) -> Callable[[torch.Tensor], np.ndarray]:
        """``model``'s confidence map function (what a sparse codec thresholds); ``ValueError`` for a plug-in
        without one (the env asks at construction when a sparse codec is configured)."""
        det = self.model(model)
        if not callable(getattr(det, "confidence", None)):
            raise ValueError(f"detector plug-in {model!r} has no confidence(map), which a sparse feature codec needs "
                             "(EnvConfig.feature_codecs; docs/plugins.md)")
        return det.confidence

    @torch.no_grad()
    def sent(self, sequence: int, index: int, agent_index: int, model: str, domain: str,
             codec: Codec, *, attack: ActiveAttack | None = None) -> tuple[torch.Tensor, int]:
        """The map the sender transmits through ``codec`` as the ego decodes it, and its payload bytes:
        an aligned sender sends its aligned map (HEAL aligns on the sender's side), any other its own
        map, whose sparse cells its own head's confidence picks (Where2comm)."""
        def compute() -> tuple[torch.Tensor, int]:
            if model in self.aligners:
                _refuse_confidence(codec, model)
                return codec.roundtrip(self.adapted(sequence, index, agent_index, model, domain, attack=attack))
            msg = self.message(sequence, index, agent_index, model, domain, attack=attack)
            conf = (self.confidence(sequence, index, agent_index, model, domain, attack=attack)
                    if codec.needs_confidence else None)
            return codec.roundtrip(msg.features, conf)

        key = ("sent", sequence, index, agent_index, model, domain, codec)
        return self.cache.get(key if attack is None else (*key, attack), compute)

    def payload_bytes(self, sequence: int, index: int, agent_index: int, model: str, domain: str,
                      codec: Codec, *, attack: ActiveAttack | None = None) -> int:
        """Bytes of the payload :meth:`sent` would give, counted without encoding the map (what the
        links and the route sizes of the observations price; an aligned sender's map is the ego's grid)."""
        def compute() -> int:
            if model in self.aligners:
                _refuse_confidence(codec, model)
                ego = self.ego_info
                return codec.size_of((ego.feature_channels, ego.feature_grid.ny, ego.feature_grid.nx))
            msg = self.message(sequence, index, agent_index, model, domain, attack=attack)
            conf = (self.confidence(sequence, index, agent_index, model, domain, attack=attack)
                    if codec.needs_confidence else None)
            return codec.size_of(tuple(msg.features.shape), conf)  # type: ignore[arg-type]

        key = ("payload_bytes", sequence, index, agent_index, model, domain, codec)
        return self.cache.get(key if attack is None else (*key, attack), compute)

    @torch.no_grad()
    def adapted(self, sequence: int, index: int, agent_index: int, model: str, domain: str,
                codec: Codec | None = None, *, attack: ActiveAttack | None = None) -> torch.Tensor:
        """The message's map in the ego's grid and channels: through its model's aligner if one is
        loaded, else resampled and padded / cut (what a naive ego fuses); with a lossy ``codec``, the
        map as received through it (:meth:`sent`), adapted after decoding; with ``attack``, of the
        map that attacker sends."""
        if codec is not None and not isinstance(codec, Dense):
            return self._adapted_through(sequence, index, agent_index, model, domain, codec, attack)
        msg = self.message(sequence, index, agent_index, model, domain, attack=attack)
        tail = () if attack is None else (attack,)
        if model in self.aligners:
            aligner = self.aligners[model]
            if aligner.encoder is not None:  # HEAL-trained encoder: the map it sends comes from the scan
                if attack is not None and attack.attack.attacks_map:
                    raise ValueError(f"{model}: its aligner encodes the scan itself, so no sent map can be attacked")

                def align() -> torch.Tensor:
                    return aligner.align_points(self.points(sequence, index, agent_index, domain))
            else:
                def align() -> torch.Tensor:
                    return aligner(msg.features)
            return self.cache.get(("aligned", sequence, index, agent_index, model, domain, *tail), align)
        if msg.info.feature_channels == self.ego_info.feature_channels and msg.info.feature_grid == self.ego_info.feature_grid:
            return msg.features  # same shape: adapt is the identity, nothing to cache twice

        def compute() -> torch.Tensor:
            return adapt_to(msg.features, msg.info, self.ego_info)

        return self.cache.get(("adapted", sequence, index, agent_index, model, domain, *tail), compute)

    def _adapted_through(self, sequence: int, index: int, agent_index: int, model: str, domain: str,
                         codec: Codec, attack: ActiveAttack | None = None) -> torch.Tensor:
        """:meth:`adapted` of the map received through ``codec``."""
        received, _ = self.sent(sequence, index, agent_index, model, domain, codec, attack=attack)
        if model in self.aligners:
            return received  # already in the ego's grid
        info = self.model_info(model)
        if info.feature_channels == self.ego_info.feature_channels and info.feature_grid == self.ego_info.feature_grid:
            return received

        def compute() -> torch.Tensor:
            return adapt_to(received, info, self.ego_info)

        key = ("adapted", sequence, index, agent_index, model, domain, codec)
        return self.cache.get(key if attack is None else (*key, attack), compute)

    def ray_evidence(self, sequence: int, index: int, domain: str, extent: float) -> tuple[np.ndarray, np.ndarray]:
        """The ego's ``(passes, hits)`` ray evidence of its ``domain`` scan over ``extent`` metres each way
        (:func:`hydra_env.collab.occupancy.ray_evidence`, 0.5 m cells)."""
        def compute() -> tuple[np.ndarray, np.ndarray]:
            frame = self.frame(sequence, index)
            return ray_evidence(self.points(sequence, index, EGO_INDEX, domain), float(frame.agent_sensor_heights[EGO_INDEX]),
                                EVIDENCE_CELL, extent)

        return self.cache.get(("ray_evidence", sequence, index, domain, float(extent)), compute)

    def ego_message(self, sequence: int, index: int, domain: str) -> Message:
        """The ego's own message (its detector on its ``domain`` scan)."""
        return self.message(sequence, index, EGO_INDEX, self.ego_info.name, domain)

    def memoized_stage1(self, sequence: int, index: int, domain: str, members: Sequence[Member], poses: np.ndarray,
                        fuse: Callable[[], Detections], frames: tuple[int, ...] | None = None,
                        codecs: tuple[Codec | None, ...] | None = None,
                        attacks: tuple[ActiveAttack | None, ...] | None = None) -> Detections:
        """The stage-1 result of the ego (scanning ``domain``) with ``members`` at the exact ``poses``
        ``(M, 3)`` (ego frame) of this frame: cached, computed by ``fuse`` on a miss
        (:func:`hydra_env.env.pipeline.fuse_members` is the one caller). Its own LRU: noisy poses
        miss, and their entries must not evict the feature maps. ``frames``: each member's frame where
        some message is late (None: all of frame ``index``); ``codecs``: each member's codec where some
        map went through a lossy one (None: all dense); ``attacks``: each member's attack where some
        member attacks (None: all honest)."""
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        key = ("stage1", sequence, index, domain, tuple(members), poses.tobytes())
        if frames is not None:
            key += (frames,)
        if codecs is not None:
            key += (codecs,)
        if attacks is not None:
            key += (("attacks", attacks),)
        return self.stage1_cache.get(key, fuse)


def message_cache_settings(config: Any) -> dict[str, Any]:
    """The settings of the ``MessageCache`` an env of ``config`` (an ``EnvConfig``) builds, as
    :attr:`MessageCache.settings` names them: the one list of what a shared cache must match."""
    out = {"ego_model": config.ego_model, "zoo_dir": config.zoo_dir, "score_threshold": config.score_threshold,
           "feature_aligners": tuple(config.feature_aligners), "message_store": config.message_store,
           "device": config.device}
    if config.fusion_operator is not None:
        out["fusion_operator"] = config.fusion_operator
    return out


def cache_for_config(config: Any, source: FrameSource, products: MessageCache | None = None) -> MessageCache:
    """The ``MessageCache`` an env of ``config`` (an ``EnvConfig``) computes its messages with, on
    ``source``; ``products``: a cache that serves its scans and messages (class docstring)."""
    return MessageCache(source, config.ego_model, config.cache_entries, config.zoo_dir, config.score_threshold,
                        config.cache_mb, aligners=config.feature_aligners, store=config.message_store,
                        device=config.device, products=products, fusion_operator=config.fusion_operator,
                        allow_modules=config.allow_modules)


def serves_products(products: MessageCache, config: Any, source: FrameSource) -> bool:
    """Whether ``products`` may serve the scans and messages of a cache for ``config`` on ``source``
    (what :func:`_check_products` requires, read from the config and the ego model's card)."""
    return (products.products is None and products.source is source and products.zoo_dir == config.zoo_dir
            and products.score_threshold == config.score_threshold and products.store_path == config.message_store
            and str(products.device) == str(resolve_device(config.device))
            and products.allow_modules == tuple(config.allow_modules)
            and zoo.card(config.ego_model, config.zoo_dir).info.feature_grid == products.ego_info.feature_grid)


def _check_products(cache: MessageCache, products: MessageCache) -> None:
    """``ValueError`` naming the field unless ``products`` computes ``cache``'s scans and messages the
    same way: the same frame source (object), zoo, score threshold, crop grid, device and store."""
    if products.products is not None:
        raise ValueError("MessageCache: products= must be a cache that computes its own products (not one that "
                         "reads another's)")
    pairs = {"source": (cache.source is products.source, True), "zoo_dir": (cache.zoo_dir, products.zoo_dir),
             "score_threshold": (cache.score_threshold, products.score_threshold),
             "crop grid": (cache.ego_info.feature_grid, products.ego_info.feature_grid),
             "device": (str(cache.device), str(products.device)), "message_store": (cache.store_path, products.store_path),
             "allow_modules": (cache.allow_modules, products.allow_modules)}
    for name, (mine, theirs) in pairs.items():
        if mine != theirs:
            detail = "another frame source object" if name == "source" else f"{theirs!r}, this cache {mine!r}"
            raise ValueError(f"MessageCache: products= cannot serve this cache: its {name} differs ({detail})")


def _refuse_confidence(codec: Codec, model: str) -> None:
    """``ValueError`` if ``codec`` needs the sender's own grid, which an aligned sender does not send."""
    if codec.needs_confidence:
        raise ValueError(f"feature codec {codec.name!r} needs the sender's own grid: not available for "
                         f"{model!r}, which sends through an aligner (EnvConfig.feature_aligners)")


def _load_aligners(names: Sequence[str], ego_model: str, zoo_dir: str | None) -> dict[str, torch.nn.Module]:
    """Sender model -> loaded aligner for each name (``ValueError`` naming ``feature_aligners`` when one
    is trained for another ego or two align the same sender)."""
    from hydra_env.perception.aligner_zoo import load_aligner

    out: dict[str, torch.nn.Module] = {}
    for name in names:
        card, aligner = load_aligner(name, zoo_dir)
        if card.receiver != ego_model:
            raise ValueError(f"EnvConfig.feature_aligners: {name!r} aligns {card.sender!r} to {card.receiver!r}, "
                             f"not to the env's ego_model {ego_model!r}")
        if card.sender in out:
            raise ValueError(f"EnvConfig.feature_aligners: two aligners for sender {card.sender!r} ({name!r} and another)")
        out[card.sender] = aligner.requires_grad_(False)
    return out
