"""Speed of the environment reading a ``DiskDataset`` against the synthetic generator.

Run: ``python benchmarks/bench_disk_dataset.py [--preset latent] [--frames 12] [--threads 1] [--json]``
with hydra-env installed (or ``PYTHONPATH=.``).

Writes one sequence of ``--frames`` frames (domains d0, d1, d2, as the presets scan) to a temporary
folder with :func:`hydra_env.write_dataset`, then plays the same episode (same seed, every
collaborator routed INTERMEDIATE) ``--repeats`` times from a fresh environment per run: once
reading the generator (:class:`SyntheticDataset`), once reading the folder (:class:`DiskDataset`),
alternating so that machine noise hits both alike. Each run starts with an empty message cache
(cold: every scan is requested from the source), which is where the source's speed shows.
Prints the median steps/s of each, their ratio and, for the disk run, how many files were read and
hashed per step. Target (issue 13): the disk source within 1.5x of the generator's steps/s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra_env  # noqa: E402
from hydra_env.data import DatasetConfig, DiskDataset, SyntheticDataset, write_dataset  # noqa: E402
from hydra_env.data.storage import reader as storage  # noqa: E402


def play(env, seed: int) -> float:  # noqa: ANN001
    """Steps per second of one episode with every collaborator routed INTERMEDIATE."""
    env.reset(seed=seed)
    steps, t0 = 0, time.perf_counter()
    while env.agents:
        env.step({a: np.array([0, 0]) if a == "ego" else 2 for a in env.agents})
        steps += 1
    return steps / (time.perf_counter() - t0)


class FileCounter:
    """Counts whole-file reads and sha256 computations of the storage module (wraps its helpers)."""

    def __init__(self) -> None:
        self.reads = 0
        self.hashes = 0
        self._read, self._hash = storage._read_file, storage.file_sha256

        def read(*a, **k):  # noqa: ANN002, ANN003, ANN202
            self.reads += 1
            return self._read(*a, **k)

        def sha(*a, **k):  # noqa: ANN002, ANN003, ANN202
            self.hashes += 1
            return self._hash(*a, **k)

        if hasattr(storage, "_read_file"):
            storage._read_file, storage.file_sha256 = read, sha


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="latent")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    config = DatasetConfig(seed=args.seed, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))
    counter = FileCounter() if hasattr(storage, "_read_file") else None
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        t0 = time.perf_counter()
        write_dataset(SyntheticDataset(config), root, progress=False)
        write_s = time.perf_counter() - t0
        gen, disk = [], []
        for _ in range(args.repeats):
            gen.append(play(hydra_env.parallel_env(args.preset, dataset=config), args.seed))
            source = DiskDataset(root)
            if counter is not None:
                counter.reads = counter.hashes = 0
            disk.append(play(hydra_env.parallel_env(args.preset, dataset=config, source=source), args.seed))
    g, d = statistics.median(gen), statistics.median(disk)
    result = {
        "preset": args.preset, "frames": args.frames, "threads": args.threads, "repeats": args.repeats,
        "write_s": round(write_s, 2),
        "generator_steps_per_s": round(g, 2), "disk_steps_per_s": round(d, 2),
        "generator_over_disk": round(g / d, 2),
        "generator_runs": [round(x, 2) for x in gen], "disk_runs": [round(x, 2) for x in disk],
    }
    if counter is not None:
        result["disk_files_read_per_step"] = round(counter.reads / args.frames, 2)
        result["disk_files_hashed_per_step"] = round(counter.hashes / args.frames, 2)
    if args.json:
        print(json.dumps(result, indent=1))
        return
    print(f"{args.preset}, {args.frames} frames, {args.threads} thread(s), median of {args.repeats} cold episodes")
    print(f"  write_dataset           {write_s:6.2f} s")
    print(f"  generator               {g:6.2f} steps/s  {result['generator_runs']}")
    print(f"  DiskDataset             {d:6.2f} steps/s  {result['disk_runs']}")
    print(f"  generator / disk        {g / d:6.2f}x  (target <= 1.5x)")
    if counter is not None:
        print(f"  files read / hashed per step: {result['disk_files_read_per_step']} / "
              f"{result['disk_files_hashed_per_step']}")


if __name__ == "__main__":
    main()
