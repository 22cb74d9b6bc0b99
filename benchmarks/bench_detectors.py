"""Inference time of every detector: encode (the message) + decode (its own boxes) of one frame.

Budget: at most 30 ms per model on the project machine (2 threads). Compare with the allocator
left alone: ``HYDRA_ENV_MALLOC_TUNING=0 python benchmarks/bench_detectors.py`` (see hydra_env/runtime.py). Uses the zoo's weights where
they ship (a trained head decodes far fewer peaks than a random one), fresh weights otherwise.

    python benchmarks/bench_detectors.py [--repeats 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hydra_env.data import DatasetConfig, SyntheticDataset
from hydra_env.perception import zoo
from hydra_env.perception.detector import Detector
from hydra_env.perception.grid import base_frame_points
from hydra_env.runtime import tune_allocator

ARCHS = {"pointpillars": "pp-d0-s0", "second": "second-d0-s3", "voxelnet": "voxelnet-d0-s4"}


def _model(arch: str) -> tuple[Detector, str]:
    name = ARCHS[arch]
    if name in zoo.available():
        return zoo.load(name), f"zoo {name}"
    return Detector.create(name, arch, "d0", 0).eval(), "untrained"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    tuned = tune_allocator()  # as the env does; HYDRA_ENV_MALLOC_TUNING=0 leaves it alone
    torch.set_num_threads(args.threads)
    frame = SyntheticDataset(DatasetConfig(seed=9000, num_sequences=1, num_frames=1)).frame(0, 0)
    clouds = [base_frame_points(frame.scan(a, "d0").points, frame.agent_sensor_heights[a])
              for a in range(frame.num_agents)]
    print(f"{frame.num_agents} scans, {np.mean([len(c) for c in clouds]):.0f} points on average; allocator tuned: {tuned}; "
          f"median of {args.repeats} runs per scan, {args.threads} threads")
    print(f"{'arch':<13}{'weights':<22}{'params':>9}{'MB':>6}{'encode ms':>11}{'decode ms':>11}{'total ms':>10}")
    for arch in ARCHS:
        try:
            model, source = _model(arch)
        except ImportError as exc:
            print(f"{arch:<13}not available ({exc})")
            continue
        params = sum(p.numel() for p in model.parameters())
        enc, dec = [], []
        for i in range(args.repeats + 2):
            pts = clouds[i % len(clouds)]
            t0 = time.perf_counter()
            f = model.encode(pts)
            t1 = time.perf_counter()
            model.decode(f)
            t2 = time.perf_counter()
            if i >= 2:  # warm-up
                enc.append(t1 - t0)
                dec.append(t2 - t1)
        e, d = 1e3 * np.median(enc), 1e3 * np.median(dec)
        print(f"{arch:<13}{source:<22}{params:>9}{params * 4 / 2**20:>6.2f}{e:>11.1f}{d:>11.1f}{e + d:>10.1f}")


if __name__ == "__main__":
    main()
