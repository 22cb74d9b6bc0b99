"""HEAL's own recipe for a new agent kind: fine-tune its *encoder* (with its aligner) through the frozen ego.

Run: ``python benchmarks/heal_encoder.py [--sender voxelnet-d0-s4] [--steps 1200] [--encoder-lr 1e-3]
[--train-sequences 14] [--json out.json]`` with hydra-env installed or with ``PYTHONPATH=.``.

The shipped HEAL aligners (``hydra-env train-aligner``) keep each kind's encoder frozen and train
only a small aligner behind it; for VoxelNet that stalls at 0.79 of an H_P's local decoding
(issue 15 asks 0.8; all of the gap is pedestrians). HEAL (Lu et al., ICLR 2024) trains the new
agent's encoder itself. This experiment starts from the shipped encoder and the shipped aligner
``heal-<sender>`` and trains both, each agent alone, with the frozen ego fusion net and head's
loss (:func:`hydra_env.perception.training.train_aligner.aligned_map_loss`); the encoder's
BatchNorm keeps its statistics (batches of 4 clouds). Scans of the training split are ray-cast
once and kept as point clouds, so each step encodes its 4 clouds. Printed: the local-decoding AP of
the aligned kind on validation world 9000 against an H_P's (the card figure of the shipped aligner).
Nothing is saved to the zoo: the env has no path yet for an agent whose map comes from a second
encoder (its boxes still come from its own detector).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset
from hydra_env.perception import zoo
from hydra_env.perception.aligner_zoo import load_aligner
from hydra_env.perception.grid import base_frame_points, crop_to_range
from hydra_env.perception.training.config import TRAIN_DATA_SEED, VAL_DATA_SEED
from hydra_env.perception.training.fusion_data import CachedFrame, FusionGroup, cache_kinds
from hydra_env.perception.training.train_aligner import aligned_map_loss, validate


def training_clouds(sender_grid, sequences: int, domain: str, stride: int = 3
                    ) -> tuple[list[CachedFrame], dict[tuple[int, int], torch.Tensor]]:  # noqa: ANN001
    """Every ``stride``-th frame of the training split: frames (ground truth and poses; no maps) and
    each agent's cropped base-frame cloud, keyed ``(frame, agent)``."""
    ds = SyntheticDataset(DatasetConfig(seed=TRAIN_DATA_SEED, num_sequences=sequences, num_frames=30,
                                        domains=(domain,)))
    frames: list[CachedFrame] = []
    clouds: dict[tuple[int, int], torch.Tensor] = {}
    for s in range(ds.num_sequences):
        for t in range(0, ds.sequence_length(s), stride):
            fr = ds.frame(s, t)
            for a in range(fr.num_agents):
                pts = crop_to_range(base_frame_points(fr.scan(a, domain).points, fr.agent_sensor_heights[a]), sender_grid)
                clouds[(len(frames), a)] = torch.as_tensor(pts, dtype=torch.float32)
            counts = np.stack([fr.object_point_counts([a], domain) for a in range(fr.num_agents)])
            frames.append(CachedFrame(fr.agent_poses.copy(), torch.zeros(fr.num_agents, 0), (), fr.agent_ids.copy(),
                                      fr.agent_types.copy(), fr.object_boxes.copy(),
                                      fr.object_labels.astype(np.int64), fr.object_ids.copy(), counts))
    return frames, clouds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sender", default="voxelnet-d0-s4", help="zoo kind with a shipped heal-<sender> aligner")
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--encoder-lr", type=float, default=1e-3, help="peak learning rate of the encoder")
    parser.add_argument("--aligner-lr", type=float, default=1e-3, help="peak learning rate of the aligner")
    parser.add_argument("--train-sequences", type=int, default=14)
    parser.add_argument("--val-sequences", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the validation tables to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    receiver = zoo.load_collaborative("pp-d0-s0").eval()
    receiver.requires_grad_(False)
    sender = zoo.load(args.sender)
    _, aligner = load_aligner(f"heal-{args.sender}")
    domain = sender.info.domain
    t0 = time.time()
    frames, clouds = training_clouds(sender.info.feature_grid, args.train_sequences, domain)
    print(f"{len(clouds)} training clouds in {time.time() - t0:.0f} s", flush=True)
    keys = list(clouds)
    encoder_params, aligner_params = list(sender.encoder.parameters()), list(aligner.parameters())
    optim = torch.optim.AdamW([{"params": encoder_params, "lr": args.encoder_lr},
                               {"params": aligner_params, "lr": args.aligner_lr}], weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(optim, max_lr=[args.encoder_lr, args.aligner_lr],
                                                total_steps=args.steps, pct_start=0.05)
    t0 = time.time()
    for step in range(1, args.steps + 1):
        sender.encoder.eval()  # BN keeps the shipped statistics; weights still train
        aligner.train()
        batch = [keys[j] for j in rng.choice(len(keys), size=4, replace=False)]
        aligned = aligner(sender.encoder([clouds[k] for k in batch]))
        loss = aligned_map_loss(aligned, receiver, frames, [FusionGroup(f, a, ()) for f, a in batch])
        optim.zero_grad(set_to_none=True)
        loss["total"].backward()
        torch.nn.utils.clip_grad_norm_(encoder_params + aligner_params, 10.0)
        optim.step()
        sched.step()
        if step % 100 == 0 or step == args.steps:
            print(f"step {step} ({time.time() - t0:.0f} s): " + " ".join(f"{k} {float(v.detach()):.3f}" for k, v in loss.items()),
                  flush=True)
    minutes = (time.time() - t0) / 60
    sender.eval()
    aligner.eval()
    val = cache_kinds(DatasetConfig(seed=VAL_DATA_SEED, num_sequences=args.val_sequences, num_frames=30,
                                    domains=tuple(dict.fromkeys((domain, receiver.info.domain)))),
                      {"sender": (sender, domain), "ego": (receiver.detector, receiver.info.domain)}, 3, progress=False)
    tables = validate(aligner, receiver, sender, val["sender"], val["ego"])
    print(f"{args.steps} steps in {minutes:.1f} min; local decoding AP@0.3 / 0.5 / 0.7")
    for row in ("aligned", "h_p"):
        print(f"  {row:8s} " + " / ".join(f"{tables[row]['ap'][i]['total']:.3f}" for i in ("0.3", "0.5", "0.7"))
              + "   pedestrians " + " / ".join(f"{tables[row]['ap'][i]['pedestrian']:.3f}" for i in ("0.3", "0.5", "0.7")))
    print(f"  aligned / H_P {tables['aligned_over_h_p']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "train_minutes": round(minutes, 1), "validation": tables}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
