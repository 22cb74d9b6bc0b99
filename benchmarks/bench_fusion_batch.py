"""Stage-1 fusion of N frames in one forward vs N forwards of one frame: throughput and bit identity.

What a batched vector env would gain by running the ego's fusion net once per batch (issue 30).
Each frame fuses the ego's map with ``--agents - 1`` collaborators' maps (random maps of the ego's
shape, 64 x 120 x 120, at random poses) through ``CollaborativeModel.fused_outputs``; the same
frames are fused one per call and ``--batch`` per call, timed as medians of ``--repeats`` rounds
in one run (a ratio, so the machine's load cancels out). ``--device cuda`` runs it on a GPU.

    python benchmarks/bench_fusion_batch.py [--batch 16] [--agents 2] [--repeats 3] [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hydra_env.perception import zoo
from hydra_env.runtime import tune_allocator


def _frames(n: int, agents: int, shape: tuple[int, int, int], seed: int = 0) -> list[tuple[torch.Tensor, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(torch.from_numpy(rng.gamma(1.0, 0.5, size=(agents, *shape)).astype(np.float32)),
             rng.normal(size=(agents - 1, 3)) * np.array([5.0, 5.0, 0.1])) for _ in range(n)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    tune_allocator()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = zoo.load_collaborative("pp-d0-s0").eval().to(device)
    info = model.info
    frames = [(f.to(device), p) for f, p in _frames(args.batch, args.agents,
                                                    (info.feature_channels, info.feature_grid.ny, info.feature_grid.nx))]

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    one_s, many_s = [], []
    with torch.no_grad():
        for _ in range(args.repeats):
            sync()
            t = time.perf_counter()
            one = [model.fused_outputs([f], [p])[0][0] for f, p in frames]
            sync()
            one_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            many = model.fused_outputs([f for f, _ in frames], [p for _, p in frames])[0]
            sync()
            many_s.append(time.perf_counter() - t)
    t1, tn = float(np.median(one_s)), float(np.median(many_s))
    same = all(torch.equal(a, b) for a, b in zip(one, many))
    diff = max(float((a - b).abs().max()) for a, b in zip(one, many))
    print(f"device {device}, {args.threads} thread(s), {args.batch} frames of {args.agents} agents, median of {args.repeats}")
    print(f"  one frame per forward: {args.batch / t1:7.2f} frames/s   ({t1 * 1e3 / args.batch:.1f} ms a frame)")
    print(f"  {args.batch} frames per forward: {args.batch / tn:7.2f} frames/s   ({tn * 1e3 / args.batch:.1f} ms a frame)")
    print(f"  batched / one by one throughput: {t1 / tn:.2f}x; bit-identical: {same} (max |diff| {diff:.3g})")


if __name__ == "__main__":
    main()
