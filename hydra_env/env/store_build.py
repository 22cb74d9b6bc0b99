"""Building a message store (``hydra-env cache build``): plan which rows a preset's episodes can read,
then compute each one with :class:`~hydra_env.env.messages.MessageCache`'s own methods and write it.

The values are those the env computes, because they are computed by the same code: the builder
never re-implements a product, it calls ``MessageCache.message``, ``local_decoding``, ``confidence``
and ``hit_counts`` of a cache made with the env's settings and writes what they return
(:mod:`hydra_env.env.message_store` holds the format).

**Which rows.** For each ``(model, domain)`` the config's agents can run (the ego's model on its
domain, and every ``AgentSpec`` of ``churn.initial`` and ``churn.mix`` on its domain, else its model's),
the ego's row (agent index 0) for the ego's group and, for the collaborators' groups, every agent row
of a frame whose world entity was within ``comm_range`` of the ego at that frame or an earlier one of
the sequence (``agents="range"``): the env binds an arrival to a free entity in range
(:meth:`hydra_env.env.churn.Churn.join`) and names its message by that entity's row in each frame
(``HydraParallelEnv._member``), and an agent that stays out of range (``leave_out_of_range=False``)
joined in range earlier. ``agents="all"`` stores every row. A row a plan misses is computed at run time.

**Atomic.** The store is written into a private ``.NAME.tmp-<id>`` folder beside ``out`` under the
write lock of :mod:`hydra_env.data.storage.atomic` and renamed into place complete, its manifest
last; a build that fails or is killed leaves no store (its temp folder is deleted, or removed by the
next build's recovery), and a store it replaces (``overwrite=True``) is removed only by its own record.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hydra_env.config import EnvConfig
from hydra_env.core.files import describe_size
from hydra_env.core.plugins import is_plugin_model
from hydra_env.core.version import __version__
from hydra_env.data.frame import Frame
from hydra_env.data.storage.atomic import TMP_TAG, claim_own, new_sibling, recover, write_lock
from hydra_env.env.message_store import (MANIFEST, GroupInfo, MessageStoreError, StoreFiles, frame_digest, group_dir,
                                         store_own_files, write_manifest)
from hydra_env.env.messages import MessageCache
from hydra_env.env.types import EGO_INDEX
from hydra_env.perception import zoo

__all__ = ["AGENT_RULES", "GroupPlan", "StorePlan", "build_message_store", "plan_message_store", "store_members",
           "write_message_store"]

AGENT_RULES = ("range", "all")
"""Which agent rows a collaborator group stores (module docstring)."""

Row = tuple[int, int, int]
"""``(sequence, frame, agent index)``."""


@dataclass(frozen=True)
class GroupPlan:
    """The rows of one ``(model, domain)`` group and the shape of its maps."""

    model: str
    domain: str
    rows: tuple[Row, ...]
    map_shape: tuple[int, int, int]

    def nbytes(self, confidence: bool) -> int:
        """Bytes its map files take (float32 maps, plus the confidence maps)."""
        c, h, w = self.map_shape
        return len(self.rows) * 4 * (c * h * w + (h * w if confidence else 0))


@dataclass(frozen=True)
class StorePlan:
    """What a build writes: its settings, frames, groups and hit tables."""

    config: EnvConfig
    frames: tuple[tuple[int, int], ...]
    groups: tuple[GroupPlan, ...]
    hits: dict[str, tuple[Row, ...]] = field(default_factory=dict)
    confidence: bool = True

    @property
    def rows(self) -> int:
        return sum(len(g.rows) for g in self.groups)

    @property
    def nbytes(self) -> int:
        """Estimated bytes of the store: its maps (exact) plus an allowance of 64 KiB a row for boxes,
        hit counts and digests (they take a few kB)."""
        return sum(g.nbytes(self.confidence) for g in self.groups) + 2**16 * self.rows

    def describe(self) -> str:
        """One line per group and a total (what ``hydra-env cache build`` prints before writing)."""
        lines = [f"  {g.model}@{g.domain}: {len(g.rows)} rows of {g.map_shape} maps, {describe_size(g.nbytes(self.confidence))}"
                 for g in self.groups]
        lines.append(f"  {len(self.frames)} frames, {self.rows} rows in {len(self.groups)} groups; about "
                     f"{describe_size(self.nbytes)} on disk")
        return "\n".join(lines)


def store_members(config: EnvConfig, zoo_dir: str | None = None) -> tuple[tuple[str, str], ...]:
    """``(model, domain)`` of every zoo collaborator kind the config's churn can bring (initial and mix;
    an ``AgentSpec`` without a domain runs on its model's), in first-seen order. Detector plug-ins are
    left out: with no zoo card to key their rows by, their messages are always computed."""
    out: dict[tuple[str, str], None] = {}
    for spec in (*config.churn.initial, *config.churn.mix):
        if is_plugin_model(spec.model):
            continue
        out[(spec.model, spec.domain or zoo.card(spec.model, zoo_dir or config.zoo_dir).info.domain)] = None
    return tuple(out)


def _in_range(frame: Frame, comm_range: float) -> set[int]:
    """World ids of the frame's agents within ``comm_range`` of the ego (the ego excluded)."""
    d = np.hypot(*(frame.agent_poses[:, :2] - frame.agent_poses[EGO_INDEX, :2]).T)
    return {int(frame.agent_ids[i]) for i in np.flatnonzero(d <= comm_range) if i != EGO_INDEX}


def _agent_rows(cache: MessageCache, sequences: Sequence[int], frames: int, rule: str,
                comm_range: float) -> dict[tuple[int, int], tuple[int, ...]]:
    """Collaborator rows of each ``(sequence, frame)`` by ``rule`` (module docstring)."""
    out: dict[tuple[int, int], tuple[int, ...]] = {}
    for s in sequences:
        seen: set[int] = set()
        for t in range(frames):
            frame = cache.frame(s, t)
            if rule == "all":
                out[(s, t)] = tuple(i for i in range(frame.num_agents) if i != EGO_INDEX)
                continue
            seen |= _in_range(frame, comm_range)
            out[(s, t)] = tuple(sorted(frame.agent_index(w) for w in seen if w in set(frame.agent_ids.tolist())))
    return out


def _cache_for(config: EnvConfig) -> MessageCache:
    """A cache computing exactly what the env of ``config`` computes (no store), holding a few frames."""
    from hydra_env.data.synthetic import SyntheticDataset

    return MessageCache(SyntheticDataset(config.dataset), config.ego_model, 512, config.zoo_dir,
                        config.score_threshold, 512.0, aligners=config.feature_aligners, device=config.device)


def plan_message_store(config: EnvConfig, members: Sequence[tuple[str, str]] | None = None,
                       sequences: Sequence[int] | None = None, frames: int | None = None, agents: str = "range",
                       confidence: bool = True, cache: MessageCache | None = None) -> StorePlan:
    """The rows a store for ``config``'s world holds: of ``members`` ``(model, domain)`` (default
    :func:`store_members`; the ego's group is always added), of ``sequences`` (default all of
    ``config.dataset``), of the first ``frames`` frames of each (default all), agent rows by ``agents``
    (:data:`AGENT_RULES`), with the confidence maps unless ``confidence=False``."""
    if agents not in AGENT_RULES:
        raise ValueError(f"plan_message_store: agents must be one of {AGENT_RULES}; got {agents!r}")
    data = config.dataset
    sequences = tuple(range(data.num_sequences)) if sequences is None else tuple(sequences)
    bad = [s for s in sequences if not (isinstance(s, int) and 0 <= s < data.num_sequences)]
    if bad or not sequences or len(set(sequences)) != len(sequences):
        raise ValueError(f"plan_message_store: sequences must be distinct ints in [0, {data.num_sequences}); got {list(sequences)}")
    frames = data.num_frames if frames is None else frames
    if not (isinstance(frames, int) and 1 <= frames <= data.num_frames):
        raise ValueError(f"plan_message_store: frames must be an int in [1, {data.num_frames}]; got {frames!r}")
    cache = cache or _cache_for(config)
    ego = cache.ego_info
    members = store_members(config) if members is None else tuple(members)
    for model, domain in members:
        if domain not in data.domains:
            raise ValueError(f"plan_message_store: {model}@{domain}: the dataset scans {data.domains}, not {domain!r}")
    rows_of = _agent_rows(cache, sequences, frames, agents, config.comm_range)
    keys = tuple(rows_of)
    groups: dict[tuple[str, str], set[Row]] = {(ego.name, ego.domain): {(s, t, EGO_INDEX) for s, t in keys}}
    for m in members:
        groups.setdefault(m, set()).update((s, t, a) for (s, t), rows in rows_of.items() for a in rows)
    hits: dict[str, set[Row]] = {}
    for (_, domain), rows in groups.items():
        hits.setdefault(domain, set()).update(rows)
    plans = []
    for (model, domain), rows in groups.items():
        info = cache.model_info(model)
        shape = (info.feature_channels, info.feature_grid.ny, info.feature_grid.nx)
        plans.append(GroupPlan(model, domain, tuple(sorted(rows)), shape))
    return StorePlan(config, keys, tuple(plans), {d: tuple(sorted(r)) for d, r in hits.items()}, confidence)


def build_message_store(out: str | os.PathLike[str], config: EnvConfig, members: Sequence[tuple[str, str]] | None = None,
                        sequences: Sequence[int] | None = None, frames: int | None = None, agents: str = "range",
                        confidence: bool = True, overwrite: bool = False, progress: bool = True) -> Path:
    """Plan (:func:`plan_message_store`) and write (:func:`write_message_store`) a store; its folder."""
    cache = _cache_for(config)
    plan = plan_message_store(config, members, sequences, frames, agents, confidence, cache)
    return write_message_store(plan, out, overwrite=overwrite, progress=progress, cache=cache)


def _target(out: str | os.PathLike[str], overwrite: bool) -> Path:
    """The absolute store folder; refuses a non-empty folder that is not a store, or a store without ``overwrite``."""
    root = Path(out).expanduser().resolve()
    if root.parent == root:
        raise MessageStoreError(f"cache build: out must be a folder below a parent; got {str(out)!r}")
    if os.path.lexists(root):
        if not root.is_dir():
            raise MessageStoreError(f"cache build: {root} exists and is not a folder")
        if any(root.iterdir()):
            if not (root / MANIFEST).is_file():
                raise MessageStoreError(f"cache build: refusing to write into {root}: it holds files and no message store "
                                        f"manifest; choose a new or empty folder")
            if not overwrite:
                raise MessageStoreError(f"cache build: {root} already holds a message store; pass overwrite=True "
                                        "(CLI: --overwrite) to replace it")
    return root


def write_message_store(plan: StorePlan, out: str | os.PathLike[str], overwrite: bool = False, progress: bool = True,
                        cache: MessageCache | None = None) -> Path:
    """Compute every row of ``plan`` with a :class:`MessageCache` of its config (``cache``, or a new
    one) and write the store ``out`` atomically (module docstring); returns its folder."""
    from hydra_env.data.storage.writer import swap_in

    root = _target(out, overwrite)
    root.parent.mkdir(parents=True, exist_ok=True)
    cache = cache or _cache_for(plan.config)
    with write_lock(root):
        recover(root, store_own_files)
        claim = claim_own(root, store_own_files) if (root / MANIFEST).is_file() else None
        tmp = new_sibling(root, TMP_TAG, create=True)
        try:
            _write_tree(plan, cache, StoreFiles(tmp), progress)
            swap_in(tmp, root, claim)
        finally:
            if tmp.exists():  # failed before the swap: the partial copy goes, the target is untouched
                shutil.rmtree(tmp, ignore_errors=True)
    return root


@dataclass
class _GroupWriter:
    """The files of one group while it is written."""

    plan: GroupPlan
    features: Any
    confidence: Any
    own: list = field(default_factory=list)
    local: list = field(default_factory=list)


def _write_tree(plan: StorePlan, cache: MessageCache, files: StoreFiles, progress: bool) -> None:
    """Every row of ``plan``, computed by ``cache`` frame by frame, then the manifest."""
    from tqdm import tqdm

    writers: dict[tuple[str, str], _GroupWriter] = {}
    for g in plan.groups:
        base = group_dir(g.model, g.domain)
        feats = files.mapped(f"{base}/features.npy", (len(g.rows), *g.map_shape), np.dtype(np.float32))
        conf = files.mapped(f"{base}/confidence.npy", (len(g.rows), *g.map_shape[1:]), np.dtype(np.float32)) \
            if plan.confidence else None
        writers[(g.model, g.domain)] = _GroupWriter(g, feats, conf)
    by_frame: dict[tuple[int, int], list[tuple[_GroupWriter, int, int]]] = {}
    for w in writers.values():
        for i, (s, t, a) in enumerate(w.plan.rows):
            by_frame.setdefault((s, t), []).append((w, i, a))
    hits: dict[str, list[np.ndarray]] = {d: [np.zeros(0, dtype=np.int64)] * len(rows) for d, rows in plan.hits.items()}
    hits_by_frame: dict[tuple[int, int], list[tuple[str, int, int]]] = {}
    for d, rows in plan.hits.items():
        for i, (s, t, a) in enumerate(rows):
            hits_by_frame.setdefault((s, t), []).append((d, i, a))
    digests = np.zeros((len(plan.frames), 32), dtype=np.uint8)
    with torch.no_grad():
        for f, (s, t) in enumerate(tqdm(plan.frames, desc="frames", unit="frame", disable=not progress)):
            digests[f] = np.frombuffer(frame_digest(cache.frame(s, t)), dtype=np.uint8)
            for w, i, a in sorted(by_frame.get((s, t), []), key=lambda x: (x[2], x[0].plan.domain)):
                g = w.plan
                msg = cache.message(s, t, a, g.model, g.domain)
                w.features.put(i, msg.features.numpy())
                w.own.append(msg.detections)
                w.local.append(cache.local_decoding(s, t, a, g.model, g.domain))
                if w.confidence is not None:
                    w.confidence.put(i, cache.confidence(s, t, a, g.model, g.domain))
            for d, i, a in hits_by_frame.get((s, t), []):
                hits[d][i] = cache.hit_counts(s, t, a, d)
            cache.cache.clear()  # each frame's products are written once: keep no more than a frame
    files.save("frames/keys.npy", np.array(plan.frames, dtype=np.int64).reshape(-1, 2))
    files.save("frames/digests.npy", digests)
    groups = []
    for w in writers.values():
        g = w.plan
        base = group_dir(g.model, g.domain)
        files.save(f"{base}/keys.npy", np.array(g.rows, dtype=np.int64).reshape(-1, 3))
        w.features.close(f"{base}/features_rows.npy")
        if w.confidence is not None:
            w.confidence.close(f"{base}/confidence_rows.npy")
        _save_boxes(files, base, "", "box_offsets", w.own)
        _save_boxes(files, base, "local_", "local_offsets", w.local)
        card = zoo.card(g.model, plan.config.zoo_dir)
        groups.append(GroupInfo(g.model, g.domain, card.sha256, card.weights_sha256, len(g.rows), g.map_shape,
                                plan.confidence))
    for d, rows in plan.hits.items():
        counts = hits[d]
        files.save(f"hits/{d}/keys.npy", np.array(rows, dtype=np.int64).reshape(-1, 3))
        files.save(f"hits/{d}/offsets.npy", np.cumsum([0, *(len(c) for c in counts)]).astype(np.int64))
        files.save(f"hits/{d}/counts.npy", _concat(counts, np.int64, f"hits/{d}/counts.npy"))
    built = {"hydra_env": __version__, "torch_threads": torch.get_num_threads(), "numpy": np.__version__,
             "frames": len(plan.frames), "rows": plan.rows, "device": str(getattr(cache, "device", "cpu"))}
    write_manifest(files, cache.fingerprint(), groups, list(plan.hits), built)


def _concat(parts: Sequence[np.ndarray], dtype: Any, rel: str, width: int | None = None) -> np.ndarray:
    """``parts`` concatenated; ``ValueError`` naming ``rel`` if one has another dtype (a store must
    give back exactly what was computed, dtype included)."""
    want = np.dtype(dtype)
    for k, p in enumerate(parts):
        if p.dtype != want:
            raise ValueError(f"message store {rel}: entry {k} is {p.dtype}, the file holds {want}")
    if not parts:
        return np.zeros((0,) if width is None else (0, width), dtype=want)
    return np.concatenate(parts)


def _save_boxes(files: StoreFiles, base: str, prefix: str, offsets: str, dets: Sequence[Any]) -> None:
    files.save(f"{base}/{prefix}boxes.npy", _concat([d.boxes for d in dets], np.float64, f"{base}/{prefix}boxes.npy", 7))
    files.save(f"{base}/{prefix}scores.npy", _concat([d.scores for d in dets], np.float64, f"{base}/{prefix}scores.npy"))
    files.save(f"{base}/{prefix}labels.npy", _concat([d.labels for d in dets], np.int64, f"{base}/{prefix}labels.npy"))
    files.save(f"{base}/{offsets}.npy", np.cumsum([0, *(len(d) for d in dets)]).astype(np.int64))
