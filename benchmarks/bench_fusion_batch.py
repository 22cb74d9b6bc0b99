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


def measure(device: str = "cpu", batch: int = 16, agents: int = 2, repeats: int = 3) -> dict[str, float | bool]:
    """Frames per second one per forward and ``batch`` per forward on ``device``, their ratio, and
    whether the two give the same bits (and the largest difference)."""
    dev = torch.device(device)
    model = zoo.load_collaborative("pp-d0-s0").eval().to(dev)
    info = model.info
    frames = [(f.to(dev), p) for f, p in _frames(batch, agents,
                                                 (info.feature_channels, info.feature_grid.ny, info.feature_grid.nx))]

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    one_s, many_s = [], []
    with torch.no_grad():
        for _ in range(repeats):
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
    return {"one_fps": batch / t1, "batched_fps": batch / tn, "ratio": t1 / tn,
            "identical": all(torch.equal(a, b) for a, b in zip(one, many)),
            "max_diff": max(float((a - b).abs().max()) for a, b in zip(one, many))}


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
    r = measure(args.device, args.batch, args.agents, args.repeats)
    print(f"device {args.device}, {args.threads} thread(s), {args.batch} frames of {args.agents} agents, "
          f"median of {args.repeats}")
    print(f"  one frame per forward: {r['one_fps']:7.2f} frames/s   ({1e3 / r['one_fps']:.1f} ms a frame)")
    print(f"  {args.batch} frames per forward: {r['batched_fps']:7.2f} frames/s   ({1e3 / r['batched_fps']:.1f} ms a frame)")
    print(f"  batched / one by one throughput: {r['ratio']:.2f}x; bit-identical: {r['identical']} "
          f"(max |diff| {r['max_diff']:.3g})")


if __name__ == "__main__":
    main()
