"""Speed of the SECOND and VoxelNet BEV encoders (eval, no_grad) on real synthetic scans.

Run: ``python benchmarks/bench_encoders_sv.py [--repeats 20] [--threads 2] [--frames 1] [--train] [--layers]``

Prints, per encoder, the median (and min) forward time over the scans of every agent of the first
``frames`` frames of sequence 0, and the per-stage split: voxelise, voxel features (VFE), sparse
middle encoder, BEV backbone (sparse -> dense map + 2D RPN); ``--layers`` adds each sparse conv
layer (rulebook build + the whole layer). Budget: 22 ms per scan and encoder on 2 threads
(a shared head adds ~5 ms: 30 ms per frame). ``calib`` is a reference 3x3 conv (32 -> 32 at
120 x 120, ~4 ms on an idle 2-core machine): when it reads much higher, other processes share the
CPU and every number is inflated by about the same factor. ``--train`` also times a training
forward + backward on a batch of 4 scans.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hydra_env.data import DatasetConfig, SyntheticDataset  # noqa: E402
from hydra_env.perception.encoder import BEVEncoder  # noqa: E402
from hydra_env.perception.grid import base_frame_points  # noqa: E402
from hydra_env.perception.second import SecondEncoder  # noqa: E402
from hydra_env.perception.sparse import SparseTensor, voxelize  # noqa: E402
from hydra_env.perception.voxelnet import VoxelNetEncoder  # noqa: E402
from hydra_env.runtime import tune_allocator  # noqa: E402

BUDGET_MS = 22.0


def real_scans(frames: int, seed: int = 0) -> list[torch.Tensor]:
    """Base-frame point clouds of every agent in the first ``frames`` frames of sequence 0."""
    ds = SyntheticDataset(DatasetConfig(seed=seed, num_sequences=1, num_frames=frames))
    out = []
    for t in range(frames):
        frame = ds.frame(0, t)
        for a in range(frame.num_agents):
            pts = base_frame_points(frame.scan(a, frame.domains[0]).points, frame.agent_sensor_heights[a])
            out.append(torch.from_numpy(pts))
    return out


def timed(fn: Callable[[], object]) -> float:
    """Wall milliseconds of one call."""
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def stages(enc: BEVEncoder, points: list[torch.Tensor]) -> dict[str, float]:
    """Milliseconds of each stage of one forward, through the encoders' own stage methods:
    voxelise, voxel features (VFE), sparse middle encoder, BEV backbone (dense map + RPN); and,
    for information, the sparse -> dense BEV scatter alone (part of the backbone stage)."""
    t = time.perf_counter
    t0 = t()
    vox = voxelize(points, enc.input_grid)  # type: ignore[attr-defined]
    t1 = t()
    x = SparseTensor(vox.coords, enc.vfe(vox), vox.spatial_shape, vox.batch_size)  # type: ignore[operator]
    t2 = t()
    y = enc.middle(x)  # type: ignore[operator]
    t3 = t()
    enc.bev_backbone(y)  # type: ignore[attr-defined]
    t4 = t()
    y.to_bev()
    t5 = t()
    ms = {"voxelize": t1 - t0, "vfe": t2 - t1, "middle": t3 - t2, "bev_backbone": t4 - t3, "(to_bev alone)": t5 - t4}
    return {k: v * 1e3 for k, v in ms.items()}


def calib(repeats: int) -> float:
    """Median ms of a reference 3x3 conv 32 -> 32 at 120 x 120 (machine-load indicator)."""
    x, w = torch.randn(1, 32, 120, 120), torch.randn(32, 32, 3, 3)
    for _ in range(3):
        F.conv2d(x, w, padding=1)
    return statistics.median(timed(lambda: F.conv2d(x, w, padding=1)) for _ in range(repeats))


def bench(name: str, enc: BEVEncoder, scans: list[torch.Tensor], repeats: int) -> None:
    enc.eval()
    with torch.no_grad():
        for p in scans[:2]:
            enc([p])
        totals = [timed(lambda p=p: enc([p])) for _ in range(repeats) for p in scans]
        per_stage: dict[str, list[float]] = {}
        for _ in range(max(1, repeats // 2)):
            for p in scans:
                for k, v in stages(enc, [p]).items():
                    per_stage.setdefault(k, []).append(v)
    params = sum(p.numel() for p in enc.parameters())
    med = statistics.median(totals)
    flag = "ok" if med <= BUDGET_MS else f"OVER {BUDGET_MS:.0f} ms budget"
    print(f"{name:9s} F {enc.out_channels} x {enc.out_grid.ny} x {enc.out_grid.nx} @ {enc.out_grid.cell} m, "
          f"voxel {enc.voxel_size}, {params / 1e3:.0f}k params ({params * 4 / 2**20:.2f} MiB)")
    print(f"  forward median {med:.2f} ms, min {min(totals):.2f}, max {max(totals):.2f}  [{flag}]")
    print("  stages (median ms): " + ", ".join(f"{k} {statistics.median(v):.2f}" for k, v in per_stage.items()))


def bench_layers(enc: BEVEncoder, scans: list[torch.Tensor], repeats: int) -> None:
    """Median ms of each sparse conv layer of the middle encoder (rulebook built afresh each time)."""
    from hydra_env.perception import sparse as sp

    layers = list(enc.middle.layers) if hasattr(enc.middle, "layers") else [enc.middle]  # type: ignore[union-attr]
    rows: dict[int, list[tuple[int, float, float]]] = {}
    with torch.no_grad():
        for p in scans:
            x = enc.sparse_input([p])  # type: ignore[attr-defined]
            for i, layer in enumerate(layers):
                conv = layer.conv

                def rulebook(x: sp.SparseTensor = x, conv: nn.Module = conv) -> object:
                    x.cache.clear()
                    if isinstance(conv, sp.SubMConv3d):
                        return sp.submanifold_rulebook(x, conv.kernel_size)
                    return sp.strided_rulebook(x, conv.kernel_size, conv.stride, conv.padding)

                def whole(x: sp.SparseTensor = x, layer: nn.Module = layer) -> object:
                    x.cache.clear()
                    return layer(x)

                t_rb = statistics.median(timed(rulebook) for _ in range(repeats))
                t_all = statistics.median(timed(whole) for _ in range(repeats))
                rows.setdefault(i, []).append((len(x), t_rb, t_all))
                x = layer(x)
    for i, vals in rows.items():
        sites, rb, tot = (statistics.median(v[k] for v in vals) for k in range(3))
        print(f"    {layers[i].conv!r} on {sites:.0f} sites: rulebook {rb:.2f} ms, whole layer {tot:.2f} ms")


def bench_train(name: str, enc: BEVEncoder, scans: list[torch.Tensor], repeats: int) -> None:
    enc.train()
    batch = scans[:4]
    opt = torch.optim.SGD(enc.parameters(), lr=1e-4)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        enc(batch).square().mean().backward()
        times.append((time.perf_counter() - t0) * 1e3)
        opt.zero_grad()
    print(f"  train fwd+bwd, batch 4: median {statistics.median(times):.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed passes over all scans (median reported)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--frames", type=int, default=1, help="frames of sequence 0 whose scans are used")
    parser.add_argument("--train", action="store_true", help="also time a training step on a batch of 4")
    parser.add_argument("--layers", action="store_true", help="also time each sparse conv layer")
    args = parser.parse_args()
    tune_allocator()  # as the env does
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    scans = real_scans(args.frames)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{len(scans)} scans, {statistics.median(len(s) for s in scans):.0f} points median; threads "
          f"{args.threads}; load average {load:.2f}; calib conv {calib(args.repeats):.2f} ms (idle ~4)")
    for name, enc in (("second", SecondEncoder()), ("voxelnet", VoxelNetEncoder())):
        bench(name, enc, scans, args.repeats)
        if args.layers:
            bench_layers(enc, scans, max(3, args.repeats // 2))
        if args.train:
            bench_train(name, enc, scans, 3)


if __name__ == "__main__":
    main()
