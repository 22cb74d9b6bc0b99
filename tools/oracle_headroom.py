"""How much of the per-frame oracle's headroom over HyDRA a router could ever learn: a split-half test.

The oracle (``policies/oracle.py``) plays every plan of a frame and keeps the one whose frame AP is
highest. Part of what it gains is structure a router can see coming (a collaborator whose boxes are
off this frame, one whose map the ego decodes badly); part is selection on the frame's own outcome
noise (the plan whose false positives happen to miss, among 54). This script separates the two
without any learning: each frame's ground truth and detections are split by region (ego-frame
``x >= 0``, ahead, and ``x < 0``, behind; a box belongs to the half of its centre); the plan is
chosen on one half and scored on the other (both ways, averaged). A choice that rests on the
collaborator's state carries over to the other half of the same frame; one that rests on which
boxes happened to match does not.

    python tools/oracle_headroom.py --presets latent arch --noises 0.0 0.4 --first-world 9100 --worlds 3 \
        --frames 20 --out out/oracle-headroom.json

Per setting it reports the mean half-frame AP@0.5 of HyDRA's plan, of the oracle chosen on the same
half (in-sample: the oracle's headroom as the bench measures it) and of the plan chosen on the other
half (cross-half: the part that generalises), with paired 95 % bootstrap intervals over frames.
Held-out worlds only (never the bench's 4242+ or a training seed). Every plan of a frame is played
from a snapshot of the env (``hydra_env.env.snapshot``), exhaustively (at most 4 collaborators).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydra_env import EGO, Alignment  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.env.snapshot import restore, snapshot  # noqa: E402
from hydra_env.metrics import frame_ap  # noqa: E402

ALIGNMENTS = (Alignment.NONE, Alignment.AG_PGO)
"""The oracle's default alignments (``policies.oracle.Oracle``)."""


@dataclass(frozen=True)
class PlayedPlan:
    """One plan's outcome on a frame: final boxes, scores, labels, and the frame's ground truth."""

    routes: tuple[int, ...]
    alignment: int
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    gt_boxes: np.ndarray
    gt_labels: np.ndarray


def half_ap(p: PlayedPlan, ahead: bool) -> float | None:
    """Frame AP@0.5 of ``p`` on one half of the ego frame (centres ``x >= 0`` or ``x < 0``)."""
    keep = (p.boxes[:, 0] >= 0) == ahead
    gt = (p.gt_boxes[:, 0] >= 0) == ahead
    if not gt.any():
        return None
    return frame_ap(p.boxes[keep], p.scores[keep], p.labels[keep], p.gt_boxes[gt], p.gt_labels[gt], 0.5)


def play_all(env, agents: list[str], allowed: list[tuple[int, ...]]) -> list[PlayedPlan]:  # noqa: ANN001
    """Every route combination x alignment, each played from one snapshot; the env is restored."""
    snap = snapshot(env)
    out = []
    try:
        for routes in itertools.product(*allowed):
            for al in ALIGNMENTS:
                restore(env, snap)
                actions = {EGO: np.array([int(al), 0], dtype=np.int64), **{a: int(r) for a, r in zip(agents, routes)}}
                env.step(actions)
                last = env.last
                out.append(PlayedPlan(routes, int(al), last.final.boxes, last.final.scores, last.final.labels,
                                      last.gt.boxes, last.gt.labels))
    finally:
        restore(env, snap)
    return out


def frame_rows(plans: list[PlayedPlan], hydra_plan: tuple[tuple[int, ...], int]) -> list[tuple[float, float, float]]:
    """Per half of the frame with ground truth: (HyDRA, oracle in-sample, oracle chosen on the other half)."""
    rows = []
    scores = {ahead: [half_ap(p, ahead) for p in plans] for ahead in (True, False)}
    index = next(i for i, p in enumerate(plans) if (p.routes, p.alignment) == hydra_plan)
    for ahead in (True, False):
        mine, other = scores[ahead], scores[not ahead]
        if mine[0] is None:
            continue
        best_here = max(range(len(plans)), key=lambda i: (mine[i], -i))  # ties: the first plan (lowest routes)
        if other[0] is None:
            continue
        best_there = max(range(len(plans)), key=lambda i: (other[i], -i))
        rows.append((mine[index], mine[best_here], mine[best_there]))
    return rows


def run_setting(preset: str, noise: float, world: int, frames: int) -> list[tuple[float, float, float]]:
    """All half-frame rows of one episode (sequence 0 of world ``world``)."""
    import hydra_env
    from policies.hydra import HyDRA

    env = hydra_env.parallel_env(preset, pose_noise=noise,
                                 dataset=DatasetConfig(seed=world, num_sequences=1, num_frames=frames,
                                                       domains=("d0", "d1", "d2")))
    hydra = HyDRA()
    obs, infos = env.reset(seed=0)
    hydra.reset(env)
    rows = []
    while env.agents:
        agents = [a for a in env.agents if a != EGO]
        if len(agents) > 4:
            raise ValueError(f"{preset}: {len(agents)} collaborators; the exhaustive search takes at most 4")
        allowed = [tuple(r for r in range(int(env.action_space(a).n)) if obs[a]["action_mask"][r]) or (0,)
                   for a in agents]
        act = hydra.act(obs, infos)
        hydra_plan = (tuple(int(act[a]) for a in agents), int(np.asarray(act[EGO])[0]))
        rows += frame_rows(play_all(env, agents, allowed), hydra_plan)
        obs, _, _, _, infos = env.step(act)  # the episode goes on under HyDRA's plan
    return rows


def paired(a: np.ndarray, b: np.ndarray, rng: np.random.Generator, n: int = 2000) -> tuple[float, float, float]:
    """Mean of ``a - b`` and its 95 % bootstrap interval over rows."""
    d = a - b
    means = d[rng.integers(0, len(d), (n, len(d)))].mean(axis=1)
    return float(d.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["latent", "arch"])
    p.add_argument("--noises", nargs="+", type=float, default=[0.0, 0.4])
    p.add_argument("--first-world", type=int, default=9100)
    p.add_argument("--worlds", type=int, default=3)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    from hydra_env.bench.jobs import BENCH_DATA_SEED, world_seeds

    seeds = world_seeds(args.worlds, args.first_world)  # refuses the training and validation seeds
    if any(BENCH_DATA_SEED <= s < BENCH_DATA_SEED + 100 for s in seeds):
        raise SystemExit(f"worlds {seeds}: use held-out worlds (not the bench's 4242+ nor a training seed)")
    rng = np.random.default_rng(0)
    report = {}
    for preset in args.presets:
        for noise in args.noises:
            t0 = time.time()
            rows = np.array([r for w in seeds for r in run_setting(preset, noise, w, args.frames)])
            hydra, inside, cross = rows.T
            entry = {"halves": len(rows), "hydra": float(hydra.mean()), "oracle_in_sample": float(inside.mean()),
                     "oracle_cross_half": float(cross.mean()),
                     "in_sample_minus_hydra": paired(inside, hydra, rng), "cross_half_minus_hydra": paired(cross, hydra, rng),
                     "seconds": round(time.time() - t0, 1)}
            report[f"{preset}@{noise:g}"] = entry
            print(f"{preset} sigma {noise:g}: {len(rows)} halves, HyDRA {entry['hydra']:.3f}, oracle in-sample "
                  f"{entry['oracle_in_sample']:.3f} ({entry['in_sample_minus_hydra'][0]:+.3f} "
                  f"[{entry['in_sample_minus_hydra'][1]:+.3f}, {entry['in_sample_minus_hydra'][2]:+.3f}]), "
                  f"cross-half {entry['oracle_cross_half']:.3f} ({entry['cross_half_minus_hydra'][0]:+.3f} "
                  f"[{entry['cross_half_minus_hydra'][1]:+.3f}, {entry['cross_half_minus_hydra'][2]:+.3f}]) "
                  f"in {entry['seconds']:.0f} s", flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"worlds": seeds, "frames": args.frames, "settings": report}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
