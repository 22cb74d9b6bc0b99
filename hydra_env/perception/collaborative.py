"""The ego's collaborative model: its PointPillars detector + pyramid fusion + a fused head.

* ``fuse``: stage-1 intermediate fusion — collaborators' feature maps warped into the ego frame with
  their (reported or corrected) relative poses, fused with the ego's map, decoded by the fused head.
* ``local_decode``: the paper's "local decoding" B_pred — one received map alone, in the sender's
  own grid (no warping, so no pose), through ``adapt`` when its shape differs, then the same
  fusion net and fused head. This path differs from the sender's single-agent head, so even a
  homogeneous (H_P) collaborator's B_pred is close to, not identical with, its transmitted boxes.

Training (:func:`train_collaborative`) fine-tunes the detector jointly with the fusion net on
multi-agent samples of one domain: the fused head's loss on the union of what the group sees, the
single-agent head's loss on every agent's own view (so the boxes H_P agents transmit stay good),
and HEAL's foreground loss on the fusion's per-agent confidence maps; relative poses get CoAlign's
training noise (0.2 m / 0.2 deg).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from hydra_env.data.frame import Frame
from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset
from hydra_env.geometry.transforms import se2_inverse, se2_relative, transform_boxes
from hydra_env.metrics import APTable, DetectionAccumulator
from hydra_env.perception.adapt import adapt_to
from hydra_env.perception.detector import Detector, to_point_tensors
from hydra_env.perception.fusion import PyramidFusion, foreground_loss
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.head import CenterHead, build_targets, collate_targets, decode_head, head_loss
from hydra_env.perception.samples import DetectionSample, agent_sample
from hydra_env.perception.train_config import COLLAB_STEPS
from hydra_env.perception.types import Detections, ModelInfo
from hydra_env.perception.warp import warp_mask, warp_to_ego

__all__ = ["CollaborativeModel", "GroupSample", "CollabTrainConfig", "adds_objects", "group_samples",
           "train_collaborative", "evaluate_fusion"]


class CollaborativeModel(nn.Module):
    """Detector (shared with homogeneous collaborators) + PyramidFusion + fused CenterHead."""

    def __init__(self, detector: Detector, fusion_options: dict | None = None) -> None:
        super().__init__()
        if detector.info.arch != "pointpillars":
            raise ValueError(f"the ego's collaborative model is built on PointPillars; got {detector.info.arch!r}")
        self.detector = detector
        grid = detector.info.feature_grid
        self.fusion_options = dict(fusion_options or {})
        self.fusion = PyramidFusion(detector.info.feature_channels, grid, **self.fusion_options)
        self.fused_head = CenterHead(self.fusion.out_channels, grid)

    @property
    def info(self) -> ModelInfo:
        return self.detector.info

    @torch.no_grad()
    def warm_start(self, points: Sequence[np.ndarray]) -> None:
        """Make the collaborative path start as the detector: the fusion net the identity for a lone
        agent (its BN calibrated on the maps of ``points``, a few base-frame scans) and the fused
        head a copy of the single-agent head. Joint training then only has to learn to fuse."""
        was_training = self.training
        self.eval()
        features = torch.cat([self.detector.encode(p)[None] for p in points])
        self.warm_start_from_maps(features)
        self.train(was_training)

    @torch.no_grad()
    def warm_start_from_maps(self, features: torch.Tensor) -> None:
        """:meth:`warm_start` from encoder maps ``(N, C, H, W)`` already computed."""
        self.fusion.init_identity(features)
        self.fused_head.load_state_dict(self.detector.head.state_dict())

    def fused_outputs(self, features: list[torch.Tensor], rel_poses: list[np.ndarray]) -> tuple[torch.Tensor, list]:
        """Training path: per sample ``features (N, C, H, W)`` (ego first, each in its own frame) and
        ``rel_poses (N - 1, 3)`` of the collaborators in the ego frame -> fused head outputs and logits."""
        grid = self.info.feature_grid
        stacks, masks = [], []
        for f, poses in zip(features, rel_poses):
            if len(f) > 1:
                warped = warp_to_ego(f[1:], grid, poses)
                stacks.append(torch.cat([f[:1], warped]))
                masks.append(torch.cat([torch.ones(1, 1, grid.ny, grid.nx), warp_mask(grid, poses)]))
            else:
                stacks.append(f)
                masks.append(torch.ones(1, 1, grid.ny, grid.nx))
        out = self.fusion(stacks, masks)
        return self.fused_head(out.fused), out.logits

    @torch.no_grad()
    def fuse(self, ego_features: torch.Tensor, collaborator_features: Sequence[torch.Tensor],
             rel_poses: np.ndarray | Sequence[Sequence[float]], score_threshold: float = 0.1) -> Detections:
        """Stage 1: boxes in the ego frame from the ego's map and collaborators' maps (``(C, H, W)``
        each, already in the ego architecture's shape) placed with ``rel_poses (K, 3)``."""
        self.eval()
        poses = np.asarray(rel_poses, dtype=np.float64).reshape(-1, 3)
        if len(poses) != len(collaborator_features):
            raise ValueError(f"fuse: {len(collaborator_features)} collaborator maps but {len(poses)} poses")
        expected = (self.info.feature_channels, self.info.feature_grid.ny, self.info.feature_grid.nx)
        for i, f in enumerate([ego_features, *collaborator_features]):
            if tuple(f.shape) != expected:
                who = "ego" if i == 0 else f"collaborator {i - 1}"
                raise ValueError(f"fuse: the {who} map must have shape {expected} (adapt it first); got {tuple(f.shape)}")
        stack = torch.stack([ego_features, *collaborator_features])
        outputs, _ = self.fused_outputs([stack], [poses])
        return decode_head(outputs[0], self.info.feature_grid, score_threshold)

    @torch.no_grad()
    def local_decode(self, features: torch.Tensor, source: ModelInfo, score_threshold: float = 0.1) -> Detections:
        """B_pred: the ego's collaborative path on one received map alone, in the sender's frame."""
        self.eval()
        mapped = adapt_to(features, source, self.info)
        outputs, _ = self.fused_outputs([mapped[None]], [np.zeros((0, 3))])
        return decode_head(outputs[0], self.info.feature_grid, score_threshold)


# -- multi-agent samples ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class GroupSample:
    """An ego and up to three collaborators at one frame: per-agent views, true poses in the ego frame
    and the fused ground truth (objects any of them sees, in the ego frame)."""

    views: tuple[DetectionSample, ...]  # ego first
    rel_poses: np.ndarray  # (N - 1, 3) true poses of the collaborators in the ego frame
    boxes: np.ndarray  # fused GT in the ego frame
    labels: np.ndarray
    owner_boxes: tuple[np.ndarray, ...]  # per agent: its visible GT in the ego frame (foreground targets)


def group_sample(frame: Frame, ego: int, collaborators: Sequence[int], domain: str, grid: BEVGrid,
                 min_points: int = 1) -> GroupSample:
    """The group of ``ego`` with ``collaborators`` (agent indices of ``frame``), GT cropped to ``grid``."""
    agents = [ego, *collaborators]
    views = tuple(agent_sample(frame, a, domain, grid, min_points) for a in agents)
    counts = np.stack([frame.object_point_counts([a], domain) for a in agents])
    to_ego = se2_inverse(frame.agent_poses[ego])
    world_to_ego = transform_boxes(frame.object_boxes, to_ego)
    not_ego = frame.object_ids != frame.agent_ids[ego]  # collaborators' own vehicles are objects to detect
    seen = (counts >= min_points).any(axis=0) & not_ego & grid.contains_xy(world_to_ego[:, :2])
    owner = tuple(world_to_ego[(c >= min_points) & not_ego] for c in counts)
    rel = np.array([se2_relative(frame.agent_poses[ego], frame.agent_poses[a]) for a in collaborators]).reshape(-1, 3)
    return GroupSample(views, rel, world_to_ego[seen], frame.object_labels[seen].astype(np.int64), owner)


def group_samples(config: DatasetConfig, domain: str, grid: BEVGrid, frame_stride: int, rng: np.random.Generator,
                  max_collaborators: int = 3, comm_range: float = 70.0, progress: bool = True,
                  exactly: int | None = None) -> list[GroupSample]:
    """Every agent of every ``frame_stride``-th frame as ego, with 1..3 random connected agents in range
    (``exactly`` k of them instead: egos with fewer agents in range are skipped)."""
    dataset = SyntheticDataset(config)
    out: list[GroupSample] = []
    idx = [(s, t) for s in range(dataset.num_sequences) for t in range(0, dataset.num_frames, frame_stride)]
    for s, t in tqdm(idx, desc="group samples", disable=not progress):
        frame = dataset.frame(s, t)
        for ego in range(frame.num_agents):
            dist = np.hypot(*(frame.agent_poses[:, :2] - frame.agent_poses[ego, :2]).T)
            near = [a for a in np.flatnonzero(dist <= comm_range) if a != ego]
            if not near or (exactly is not None and len(near) < exactly):
                continue
            k = exactly if exactly is not None else int(rng.integers(1, min(max_collaborators, len(near)) + 1))
            chosen = sorted(rng.choice(near, size=k, replace=False).tolist())
            out.append(group_sample(frame, ego, chosen, domain, grid))
    return out


# -- training ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollabTrainConfig:
    """Arguments of the collaborative fine-tuning run (``hydra-env train --collaborative``)."""

    base: str = "pp-d0-s0"
    """Zoo name of the single-agent detector to start from (and to overwrite with the result)."""
    domain: str = "d0"
    steps: int = COLLAB_STEPS
    batch_size: int = 2
    lr: float = 1e-3
    train_sequences: int = 24
    val_sequences: int = 4
    frame_stride: int = 6
    pose_noise_m: float = 0.2
    pose_noise_deg: float = 0.2
    seed: int = 0
    log_every: int = 25
    out_dir: str = "runs"


def perturb_poses(poses: np.ndarray, pos_std: float, rot_std_deg: float, rng: np.random.Generator) -> np.ndarray:
    """``poses (K, 3)`` plus Gaussian training noise: x, y ~ N(0, pos_std) m, yaw ~ N(0, rot_std_deg) deg."""
    noise = np.column_stack([rng.normal(0, pos_std, (len(poses), 2)),
                             np.deg2rad(rng.normal(0, rot_std_deg, len(poses)))])
    return poses + noise


def foreground_target(boxes: np.ndarray, grid) -> torch.Tensor:  # noqa: ANN001
    """``(1, H, W)`` binary foreground map of ``boxes`` (heatmap > 0.3): the occupancy loss's target."""
    heat = build_targets(boxes, np.zeros(len(boxes), dtype=np.int64), grid).heatmap[0]
    return torch.from_numpy((heat > 0.3).astype(np.float32))[None]


def collaborative_loss(model: CollaborativeModel, batch: Sequence[GroupSample], rng: np.random.Generator,
                       cfg: CollabTrainConfig) -> dict[str, torch.Tensor]:
    """Fused-head loss + single-agent head loss on every view + foreground loss."""
    grid = model.info.feature_grid
    all_views = [v for g in batch for v in g.views]
    features, single_out = model.detector(to_point_tensors([v.points for v in all_views]))
    single = head_loss(single_out, collate_targets([build_targets(v.boxes, v.labels, grid) for v in all_views]))
    per_sample, start = [], 0
    for g in batch:
        per_sample.append(features[start:start + len(g.views)])
        start += len(g.views)
    fused_out, logits = model.fused_outputs(per_sample, [perturb_poses(g.rel_poses, cfg.pose_noise_m, cfg.pose_noise_deg, rng) for g in batch])
    fused = head_loss(fused_out, collate_targets([build_targets(g.boxes, g.labels, grid) for g in batch]))
    fg = foreground_loss(logits, torch.stack([foreground_target(b, grid) for g in batch for b in g.owner_boxes]))
    total = fused["total"] + 0.5 * single["total"] + fg
    return {"total": total, "fused": fused["total"].detach(), "single": single["total"].detach(), "foreground": fg.detach()}


def adds_objects(group: GroupSample) -> bool:
    """Whether the collaborators see objects in range that the ego's own scan misses."""
    return len(group.boxes) > len(group.views[0].boxes)


def evaluate_fusion(model: CollaborativeModel, groups: Sequence[GroupSample], num_collaborators: int | None = None,
                    only_adding: bool = False) -> tuple[APTable, APTable]:
    """(ego alone with its own head, ego + collaborators through fusion) AP on each group's fused GT;
    ``only_adding`` keeps the groups where collaborators see objects the ego cannot."""
    alone, fused = DetectionAccumulator(), DetectionAccumulator()
    for g in (g for g in groups if adds_objects(g) or not only_adding):
        maps = [model.detector.encode(v.points) for v in g.views]
        k = len(maps) - 1 if num_collaborators is None else min(num_collaborators, len(maps) - 1)
        d0 = model.detector.decode(maps[0])
        d1 = model.fuse(maps[0], maps[1:1 + k], g.rel_poses[:k])
        alone.add_frame(d0.boxes, d0.scores, d0.labels, g.boxes, g.labels)
        fused.add_frame(d1.boxes, d1.scores, d1.labels, g.boxes, g.labels)
    return alone.table(), fused.table()


def train_collaborative(cfg: CollabTrainConfig, progress: bool = True) -> tuple[CollaborativeModel, dict, Path]:
    """Fine-tune the zoo model ``cfg.base`` jointly with a fusion net warm-started as the identity
    (:meth:`CollaborativeModel.warm_start`); returns model, metrics, run."""
    from hydra_env.perception import zoo

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 91])
    model = CollaborativeModel(zoo.load(cfg.base))
    grid = model.info.feature_grid
    run = Path(cfg.out_dir) / f"{cfg.base}-collab"
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    from hydra_env.perception.train_config import TRAIN_DATA_SEED, VAL_DATA_SEED

    train = group_samples(DatasetConfig(seed=TRAIN_DATA_SEED, num_sequences=cfg.train_sequences, num_frames=30,
                                        domains=(cfg.domain,)), cfg.domain, grid, cfg.frame_stride, rng,
                          progress=progress)
    val = group_samples(DatasetConfig(seed=VAL_DATA_SEED, num_sequences=cfg.val_sequences, num_frames=30,
                                      domains=(cfg.domain,)), cfg.domain, grid, cfg.frame_stride, rng,
                        progress=progress)
    model.warm_start([train[i].views[0].points for i in rng.choice(len(train), size=min(32, len(train)), replace=False)])
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    log = (run / "log.jsonl").open("w")
    t0 = time.time()
    for step in tqdm(range(1, cfg.steps + 1), desc="collaborative", disable=not progress):
        model.train()
        batch = [train[i] for i in rng.choice(len(train), size=cfg.batch_size, replace=False)]
        losses = collaborative_loss(model, batch, rng, cfg)
        optim.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optim.step()
        sched.step()
        if step % cfg.log_every == 0 or step == cfg.steps:
            log.write(json.dumps({"step": step, "time_s": round(time.time() - t0, 1),
                                  **{k: round(v.item(), 5) for k, v in losses.items()}}) + "\n")
            log.flush()
    alone, fused = evaluate_fusion(model, val)
    alone_add, fused_add = evaluate_fusion(model, val, only_adding=True)
    metrics = {"ego_alone": alone.as_dict(), "fused": fused.as_dict(),
               "ego_alone_where_collaborators_add": alone_add.as_dict(),
               "fused_where_collaborators_add": fused_add.as_dict()}
    log.write(json.dumps({"step": cfg.steps, "val": metrics}) + "\n")
    log.close()
    return model.eval(), metrics, run
