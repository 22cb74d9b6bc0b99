"""The device path on a GPU (issue 30): env steps/s on ``cuda`` vs ``cpu``, how far the GPU's floats
move the results, and the batched fusion forward. Run where a CUDA device is at hand; without one
it says so and exits 0 (nothing here is needed for the tests or CI).

    python benchmarks/gpu_check.py [--frames 10] [--device cuda]

Figures it printed go into docs/benchmarks.md ("Device path").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_fusion_batch import measure  # noqa: E402

from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.env.factory import make_parallel_env  # noqa: E402
from hydra_env.env.types import EGO, Route  # noqa: E402


def _episode(device: str, frames: int, seed: int) -> tuple[float, list[float]]:
    """Steps/s of a warm ``latent`` episode, every collaborator INTERMEDIATE, AG-PGO, and its rewards."""
    env = make_parallel_env("latent", pose_noise=0.4, device=device,
                            dataset=DatasetConfig(seed=seed, num_sequences=1, num_frames=frames, domains=("d0", "d1", "d2")))
    rewards: list[float] = []
    for rep in range(2):  # the first pass fills the caches: time the second
        env.reset(seed=0)
        t = time.perf_counter()
        while env.agents:
            actions = {a: (np.array([2, 0]) if a == EGO else int(Route.INTERMEDIATE)) for a in env.agents}
            _, r, *_ = env.step(actions)
            if rep:
                rewards.append(float(r[EGO]))
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        wall = time.perf_counter() - t
    return frames / wall, rewards


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--seed", type=int, default=7001, help="world seed (held out of training and the bench)")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        print(f"no CUDA device (torch {torch.__version__}, CUDA build: {torch.version.cuda}): nothing to check")
        return 0
    print(f"device: {torch.cuda.get_device_name(torch.device(args.device))}, torch {torch.__version__}")
    cpu_sps, cpu_r = _episode("cpu", args.frames, args.seed)
    gpu_sps, gpu_r = _episode(args.device, args.frames, args.seed)
    diff = float(np.max(np.abs(np.array(cpu_r) - np.array(gpu_r))))
    print(f"latent, sigma 0.4, all INTERMEDIATE + AG-PGO, warm: cpu {cpu_sps:.2f} steps/s, {args.device} "
          f"{gpu_sps:.2f} steps/s ({gpu_sps / cpu_sps:.2f}x); largest per-frame reward difference {diff:.4f}")
    for n in (1, 4, 16):
        r = measure(args.device, batch=n, repeats=5)
        print(f"fusion forward of {n:2d} frames on {args.device}: {r['batched_fps']:.1f} frames/s "
              f"(one per forward {r['one_fps']:.1f}; {r['ratio']:.2f}x); bit-identical {r['identical']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
