"""Reproduce the shipped weights: ``python -m hydra_plugins_example.train detector|mpda [--steps N] [--out DIR]``.

* ``detector``: ``tiny-pp`` with the repository's own detector loop
  (:func:`hydra_env.training.train_detector.train_detector` given ``model=``): its training split
  (``TRAIN_DATA_SEED``), its augmentation, its one-cycle AdamW, its validation table on the held-out
  split (``VAL_DATA_SEED``), its checkpoints (``<out>/tiny-pp/checkpoint.safetensors``).
* ``mpda``: the MPDA fusion operator against the frozen ego ``pp-d0-s0`` on cached maps
  (:func:`hydra_plugins_example.mpda.train_mpda`), with the shared resumable loop
  (:func:`hydra_env.training.loop.optimise`, ``<out>/mpda/checkpoint.*``), then validated on held-out
  groups against the ego's shipped fusion on the same groups.

Both resume: rerunning the same command continues from the run folder's checkpoint (``--no-resume``
for the detector starts over; for MPDA delete ``<out>/mpda``). The finished weights and their card
go to ``--weights-dir`` (default ``<out>/weights``; the shipped ones are in the package's
``weights/``, which ``--weights-dir`` may name to replace them). Run with ``OMP_NUM_THREADS=1`` to
get the timings of the README.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hydra_env.core.checks import check_field, is_int

__all__ = ["MPDATrainConfig", "evaluate_mpda", "main", "mpda_batch_loss", "train_mpda", "train_tiny_pp",
           "validate_mpda"]

DEFAULT_OUT = "runs/hydra_plugins_example"
DETECTOR_STEPS = 3000
"""Steps of the shipped ``tiny-pp`` (the zoo's harder models use 3000 too)."""


def _command(kind: str, steps: int) -> str:
    return f"OMP_NUM_THREADS=1 python -m hydra_plugins_example.train {kind} --steps {steps}"


def train_tiny_pp(steps: int = DETECTOR_STEPS, out: str = DEFAULT_OUT, weights_dir: str | None = None,
                  resume: bool = True, progress: bool = True) -> dict[str, Any]:
    """Train ``tiny-pp`` with the shipped detector loop; write its weights and card; its figures."""
    from hydra_env.training.config import TrainConfig
    from hydra_env.training.train_detector import train_detector

    from hydra_plugins_example.detector import DOMAIN, NAME, SEED, TINY_PP_OPTIONS, build_tiny_pp
    from hydra_plugins_example.weights import save_weights

    options = {k: list(v) if isinstance(v, tuple) else v for k, v in TINY_PP_OPTIONS.items()}
    # the encoder options in ``extra``: a resumed run of another variant is refused by the loop's config check
    config = TrainConfig(arch="pointpillars", domain=DOMAIN, seed=SEED, steps=steps, out_dir=out, name=NAME,
                         extra={"encoder": options, "package": "hydra_plugins_example"})
    t0 = time.time()
    model, table, run = train_detector(config, resume=resume, progress=progress, model=build_tiny_pp(SEED))
    wall = time.time() - t0
    training = {"steps": steps, "train_data_seed": "hydra_env.training.config.TRAIN_DATA_SEED",
                "wall_minutes_last_invocation": round(wall / 60, 1), "threads": torch.get_num_threads(),
                "validation_ap": table.as_dict(), "config": json.loads((run / "config.json").read_text())}
    target = weights_dir if weights_dir is not None else str(Path(out) / "weights")
    card = save_weights(NAME, "detector", model, model.info.to_json(), options, _command("detector", steps), training,
                        target)
    return {"card": str(card), "run": str(run), "wall_s": round(wall, 1), "validation_ap": table.as_dict()}


@dataclass(frozen=True)
class MPDATrainConfig:
    """The MPDA run: collaborators' kinds, data, steps and loss weights (the shipped run's defaults)."""

    ego: str = "pp-d0-s0"
    """Zoo name of the ego: its detector makes the ego's maps, its collaborative path decodes (frozen)."""
    collaborators: tuple[str, ...] = ("pp-d0-s0", "pp-d1-s1", "pp-d0-s7")
    """Zoo kinds a collaborator is drawn from, uniformly per collaborator: H_P (the ego's own model),
    X_P of another domain (d1) and X_P of another seed only."""
    steps: int = 1400
    batch_size: int = 4
    lr: float = 2e-3
    """Peak learning rate of the one-cycle schedule."""
    weight_decay: float = 1e-2
    train_sequences: int = 8
    """Sequences (30 frames each) of the training split (``TRAIN_DATA_SEED``) whose maps are cached."""
    frame_stride: int = 3
    val_sequences: int = 4
    """Sequences of the held-out split (``VAL_DATA_SEED``) the validation groups come from."""
    val_frame_stride: int = 3
    max_collaborators: int = 3
    pose_noise_levels: tuple[float, ...] = (0.0, 0.0, 0.2, 0.4)
    """Per group one sigma (m and deg) drawn from these, as the ego's own fusion training does."""
    adversarial_weight: float = 0.1
    """Weight of the domain classifier's loss (its gradient reversed into the resizer)."""
    foreground_weight: float = 1.0
    """Weight of the frozen pyramid's foreground loss on the fused map (HEAL's occupancy loss)."""
    val_groups: int = 100
    """Validation groups per collaborator count."""
    seed: int = 0
    max_minutes: float | None = None
    """Stop (with a checkpoint) after this much training time; a rerun resumes."""
    log_every: int = 50
    checkpoint_every: int = 100
    out_dir: str = DEFAULT_OUT

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "train_sequences", "frame_stride", "val_sequences", "val_frame_stride",
                     "max_collaborators", "val_groups", "log_every", "checkpoint_every"):
            v = getattr(self, name)
            check_field(is_int(v) and v >= 1, "MPDATrainConfig", name, v, "an int >= 1")
        if not self.collaborators:
            raise ValueError("MPDATrainConfig.collaborators must name at least one zoo kind")


def _grl_coefficient(progress: float) -> float:
    """DANN's schedule of the reversed gradient's scale: 0 at the start, towards 1 at the end."""
    return 2.0 / (1.0 + math.exp(-10.0 * progress)) - 1.0


class _Kinds:
    """The cached maps of every kind of one split and the truth rule of a mixed group."""

    def __init__(self, frames: dict[str, list], infos: dict[str, Any], ego: str) -> None:
        self.frames, self.infos, self.ego = frames, infos, ego

    def maps(self, group: Any, kinds: Sequence[str], target: Any) -> torch.Tensor:  # noqa: ANN401
        """``(1 + k, C, H, W)``: the ego's map, then each collaborator's map of its kind adapted to the ego's
        grid and channels (:func:`hydra_env.perception.adapt.adapt_to`, what the env does)."""
        from hydra_env.perception.adapt import adapt_to

        ego = self.frames[self.ego][group.frame].maps[group.ego].float()
        others = [adapt_to(self.frames[k][group.frame].maps[a].float(), self.infos[k], target)
                  for a, k in zip(group.collaborators, kinds)]
        return torch.stack([ego, *others])

    def truth_frame(self, group: Any, kinds: Sequence[str]) -> Any:  # noqa: ANN401
        """The ego's cached frame with each member's hit counts from its own kind's scans (its domain)."""
        frame = self.frames[self.ego][group.frame]
        counts = frame.counts.copy()
        for a, k in zip(group.collaborators, kinds):
            counts[a] = self.frames[k][group.frame].counts[a]
        return replace(frame, counts=counts)


def _cache(config: MPDATrainConfig, split: str, progress: bool) -> _Kinds:
    from hydra_env.data.synthetic import DatasetConfig
    from hydra_env.perception import zoo
    from hydra_env.training.config import TRAIN_DATA_SEED, VAL_DATA_SEED
    from hydra_env.training.fusion_data import cache_kinds

    names = list(dict.fromkeys((config.ego, *config.collaborators)))
    detectors = {n: zoo.load(n) for n in names}
    domains = tuple(dict.fromkeys(d.info.domain for d in detectors.values()))
    seed, sequences, stride = ((TRAIN_DATA_SEED, config.train_sequences, config.frame_stride) if split == "train"
                               else (VAL_DATA_SEED, config.val_sequences, config.val_frame_stride))
    data = DatasetConfig(seed=seed, num_sequences=sequences, num_frames=30, domains=domains)
    frames = cache_kinds(data, {n: (d, d.info.domain) for n, d in detectors.items()}, stride, progress=progress)
    return _Kinds(frames, {n: d.info for n, d in detectors.items()}, config.ego)


def mpda_batch_loss(model: Any, kinds: _Kinds, batch: Sequence[Any], members: Sequence[Sequence[str]],  # noqa: ANN401
                    sigmas: Sequence[float], rng: np.random.Generator, coeff: float,
                    config: MPDATrainConfig) -> dict[str, torch.Tensor]:
    """The fused map through the ego's frozen path: head loss on the group's truth + the frozen
    pyramid's foreground loss + the domain classifier's loss (reversed into the resizer)."""
    from hydra_env.perception.fusion import foreground_loss
    from hydra_env.perception.head import build_targets, collate_targets, head_loss
    from hydra_env.training.fusion_data import group_truth, relative_poses
    from hydra_env.training.train_collaborative import foreground_target, perturb_poses

    from hydra_plugins_example.mpda import grad_reverse

    grid = model.info.feature_grid
    feats, poses, targets, fg = [], [], [], []
    for g, ks, sigma in zip(batch, members, sigmas):
        feats.append(kinds.maps(g, ks, model.info))
        p = relative_poses(kinds.frames[kinds.ego][g.frame], g)
        poses.append(p if sigma == 0 or len(p) == 0 else perturb_poses(p, sigma, sigma, rng))
        boxes, labels = group_truth(kinds.truth_frame(g, ks), g, grid)
        targets.append(build_targets(boxes, labels, grid))
        fg.append(foreground_target(boxes, grid))
    fused, resized = model.fused_maps(feats, poses)
    outputs, logits = model.decode_outputs(fused)
    det = head_loss(outputs, collate_targets(targets))["total"]
    fgl = foreground_loss(logits, torch.stack(fg))
    ego_logit = model.discriminator(torch.cat([f[:1] for f in feats]))
    domain = F.binary_cross_entropy_with_logits(ego_logit, torch.zeros_like(ego_logit))
    accuracy = (ego_logit < 0).float().mean()
    collab = [r for r in resized if len(r)]
    if collab:
        col_logit = model.discriminator(grad_reverse(torch.cat(collab), coeff))
        domain = 0.5 * (domain + F.binary_cross_entropy_with_logits(col_logit, torch.ones_like(col_logit)))
        accuracy = 0.5 * (accuracy + (col_logit > 0).float().mean())
    total = det + config.foreground_weight * fgl + config.adversarial_weight * domain
    return {"total": total, "head": det.detach(), "foreground": fgl.detach(), "domain": domain.detach(),
            "domain_accuracy": accuracy.detach(), "grl": torch.tensor(coeff)}


@torch.no_grad()
def evaluate_mpda(model: Any, shipped: Any, kinds: _Kinds, groups: Sequence[Any],  # noqa: ANN401
                  members: Sequence[Sequence[str]]) -> dict[str, Any]:
    """AP tables (dicts) on ``groups`` (ground truth as the fusion training's: objects any member's own
    scan hits, inside the ego's grid, boxes beyond the grid's half side dropped as the env does) of
    ``single`` (the ego's detector alone), ``late`` (+ the collaborators' own boxes, NMS),
    ``intermediate`` (the ego's shipped fusion ``shipped.fuse`` on the same adapted maps) and ``mpda``."""
    from hydra_env.collab.late import late_fusion
    from hydra_env.core.ranges import in_range
    from hydra_env.metrics import DetectionAccumulator
    from hydra_env.training.fusion_data import group_truth, relative_poses

    model.eval()
    shipped.eval()
    grid = model.info.feature_grid
    half = min(grid.x_max, grid.y_max)
    accs = {m: DetectionAccumulator() for m in ("single", "late", "intermediate", "mpda")}
    for g, ks in zip(groups, members):
        gt = group_truth(kinds.truth_frame(g, ks), g, grid)
        maps = kinds.maps(g, ks, model.info)
        poses = relative_poses(kinds.frames[kinds.ego][g.frame], g)
        single = shipped.detector.decode(maps[0])
        own = [(kinds.frames[k][g.frame].detections[a], p) for a, k, p in zip(g.collaborators, ks, poses)]
        out = {"single": single, "late": late_fusion(single, own, 0.2, 0.15, "nms"),
               "intermediate": shipped.fuse(maps[0], list(maps[1:]), poses),
               "mpda": model.fuse(maps[0], list(maps[1:]), poses)}
        for name, d in out.items():
            d = d.select(in_range(d.boxes, half))
            accs[name].add_frame(d.boxes, d.scores, d.labels, *gt)
    return {name: a.table().as_dict() for name, a in accs.items()}


def validate_mpda(model: Any, config: MPDATrainConfig, progress: bool = True) -> dict[str, Any]:  # noqa: ANN401
    """MPDA vs the ego's shipped fusion on held-out groups (``VAL_DATA_SEED``), clean poses: the ego alone
    (``k=0``, every frame's first agent), ``k`` = 1, 2, 3 collaborators of uniformly drawn kinds, and the
    ``k=2`` groups again with H_P collaborators only and with X_P only."""
    from hydra_env.perception import zoo
    from hydra_env.training.fusion_data import FusionGroup, draw_groups

    kinds = _cache(config, "val", progress)
    shipped = zoo.load_collaborative(config.ego)
    rng = np.random.default_rng([config.seed, 97])
    x_p = [k for k in config.collaborators if k != config.ego]
    frames = kinds.frames[config.ego]
    out: dict[str, Any] = {"val_frames": len(frames)}
    alone = [FusionGroup(i, 0, ()) for i in range(len(frames))]
    out["k=0"] = {"groups": len(alone), **evaluate_mpda(model, shipped, kinds, alone, [()] * len(alone))}
    for k in (1, 2, 3):
        groups = draw_groups(frames, rng, config.val_groups, exactly=k, alone_fraction=0.0, cav_ego=True)
        members = [tuple(config.collaborators[i] for i in rng.integers(len(config.collaborators), size=k))
                   for _ in groups]
        out[f"k={k}"] = {"groups": len(groups), **evaluate_mpda(model, shipped, kinds, groups, members)}
        if k == 2:
            out["k=2 H_P only"] = {"groups": len(groups),
                                   **evaluate_mpda(model, shipped, kinds, groups, [(config.ego,) * k] * len(groups))}
            if x_p:
                xs = [tuple(x_p[i] for i in rng.integers(len(x_p), size=k)) for _ in groups]
                out["k=2 X_P only"] = {"groups": len(groups), **evaluate_mpda(model, shipped, kinds, groups, xs)}
    return out


def train_mpda(config: MPDATrainConfig = MPDATrainConfig(), weights_dir: str | None = None,
               progress: bool = True) -> dict[str, Any]:
    """Train MPDA against the frozen ego on cached maps (resumable), validate it, write its weights and card."""
    from hydra_env.perception import zoo
    from hydra_env.training.checkpoint import open_run
    from hydra_env.training.fusion_data import draw_groups
    from hydra_env.training.loop import LoopSettings, optimise

    from hydra_plugins_example.mpda import MPDA_OPTIONS, NAME, build_mpda
    from hydra_plugins_example.weights import save_weights

    t0 = time.time()
    rng = np.random.default_rng([config.seed, 96])
    model = build_mpda(zoo.load_collaborative(config.ego), MPDA_OPTIONS, config.seed)
    run = open_run(Path(config.out_dir) / NAME, {**asdict(config), "options": MPDA_OPTIONS})
    kinds = _cache(config, "train", progress)
    cache_s = time.time() - t0
    params = [p for p in model.trainable().parameters()]
    optim = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=config.lr, total_steps=config.steps, pct_start=0.05)
    sigmas = np.asarray(config.pose_noise_levels, dtype=np.float64)
    frames = kinds.frames[config.ego]

    def step_loss() -> dict[str, torch.Tensor]:
        model.train()
        batch = draw_groups(frames, rng, config.batch_size, config.max_collaborators, alone_fraction=0.0)
        members = [tuple(config.collaborators[i] for i in rng.integers(len(config.collaborators),
                                                                       size=len(g.collaborators))) for g in batch]
        coeff = _grl_coefficient(sched.last_epoch / config.steps)
        return mpda_batch_loss(model, kinds, batch, members, rng.choice(sigmas, size=len(batch)), rng, coeff, config)

    settings = LoopSettings(config.steps, config.log_every, config.checkpoint_every, config.max_minutes, NAME, progress,
                            skip_prefixes=("ego.",))
    step, seconds = optimise(run, model, optim, sched, params, rng, settings, step_loss)
    train_frames = len(frames)
    frames.clear()  # free the training cache before the validation one
    kinds.frames.clear()
    result: dict[str, Any] = {"steps_done": step, "run": str(run)}
    if step < config.steps:
        result.update(card=None, wall_s=round(time.time() - t0, 1), validation={})
        print(f"stopped at step {step} of {config.steps} (max_minutes); rerun the same command to resume")
        return result
    t1 = time.time()
    validation = validate_mpda(model.eval(), config, progress)
    val_s = time.time() - t1
    training = {"steps": config.steps, "config": json.loads((run / "config.json").read_text()),
                "ego_weights_sha256": zoo.card(config.ego).weights_sha256,
                "train_frames": train_frames, "cache_minutes": round(cache_s / 60, 1),
                "train_minutes": round(seconds / 60, 1), "validation_minutes": round(val_s / 60, 1),
                "wall_minutes_last_invocation": round((time.time() - t0) / 60, 1),
                "threads": torch.get_num_threads(), "validation": validation}
    target = weights_dir if weights_dir is not None else str(Path(config.out_dir) / "weights")
    card = save_weights(NAME, "fusion operator", model.trainable(), model.info.to_json(), MPDA_OPTIONS,
                        _command("mpda", config.steps), training, target)
    result.update(card=str(card), wall_s=round(time.time() - t0, 1), validation=validation,
                  num_parameters=sum(p.numel() for p in params))
    return result


def _print_table(ap: dict[str, Any]) -> None:
    for iou, row in ap["ap"].items():
        print(f"  AP@{iou}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items()))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m hydra_plugins_example.train", description=__doc__.split("\n")[0])
    parser.add_argument("model", choices=("detector", "mpda"), help="which shipped weights to reproduce")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"optimizer steps (default: the shipped run's, detector {DETECTOR_STEPS}, mpda the "
                             "MPDATrainConfig's)")
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"run folder root (default {DEFAULT_OUT})")
    parser.add_argument("--weights-dir", default=None, help="where the finished weights and card go (default <out>/weights)")
    parser.add_argument("--no-resume", action="store_true", help="detector: start over instead of resuming")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    progress = not args.no_progress
    if args.model == "detector":
        result = train_tiny_pp(args.steps or DETECTOR_STEPS, args.out, args.weights_dir, not args.no_resume, progress)
        print(f"tiny-pp: {result['wall_s'] / 60:.1f} min; validation (held-out split):")
        _print_table(result["validation_ap"])
    else:
        cfg = MPDATrainConfig(out_dir=args.out) if args.steps is None else MPDATrainConfig(steps=args.steps,
                                                                                           out_dir=args.out)
        result = train_mpda(cfg, weights_dir=args.weights_dir, progress=progress)
        print(f"mpda: {result['wall_s'] / 60:.1f} min; validation groups (held-out split), AP@0.5 total:")
        for setting, figures in result["validation"].items():
            if isinstance(figures, dict) and "mpda" in figures:
                print(f"  {setting}: " + ", ".join(f"{k} {v['ap']['0.5']['total']:.3f}" for k, v in figures.items()
                                                   if isinstance(v, dict) and "ap" in v))
    print(f"weights and card: {result['card']}")
    return result


if __name__ == "__main__":
    main()
