"""Cost of lying collaborators and of the defenses: seconds per env step, attacked vs attack-free.

Run: ``python benchmarks/bench_attacks.py [--frames 8] [--threads 2] [--kinds spoof,perturb] [--json]``
with hydra-env installed (or ``PYTHONPATH=.``).

Plays one cold episode (empty message cache) of the ``attack`` preset per attack kind, HyDRA
routing, and the same episode attack-free (``--kinds none`` is always played first as the
reference), and reports the median seconds per step and its ratio to the attack-free one: what an
attack adds is its PGD (``spoof`` / ``remove`` / ``perturb``: ``iterations`` forward-backward passes of
the ego's head per attacked frame) or nothing (``pose`` / ``replay`` edit the report or the frame).
Then, on a warm cache, the defenses' own per-step time against HyDRA's on the same episode
(``softap_guard`` adds nothing, ``occupancy_guard`` / ``pose_guard`` a scoring pass per
collaborator, ``consensus`` one extra fusion per collaborator, ``learned_guard`` its view's AG-PGO and free-space
columns and a forward pass). Target: an attacked step <= 1 s on
2 cores (issue 31).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra_env  # noqa: E402
from hydra_env.config import ATTACK_KINDS, attack_churn  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.bench.policy_strings import parse_policy  # noqa: E402

DEFENSES = ("hydra", "softap_guard", "occupancy_guard", "pose_guard", "consensus", "learned_guard")


def make_env(kind: str, frames: int, seed: int):  # noqa: ANN201
    """The attack preset with ``kind`` lying (``none``: its attack-free twin, the same agents all
    honest, as the bench's ``attack=none`` jobs), ray evidence observed for the occupancy guard."""
    dataset = DatasetConfig(seed=seed, num_sequences=1, num_frames=frames, domains=("d0", "d1", "d2"))
    churn = attack_churn("spoof" if kind == "none" else kind, 0.2)
    if kind == "none":
        churn = replace(churn, initial=tuple(replace(s, attack=None) for s in churn.initial))
    return hydra_env.parallel_env("attack", pose_noise=0.2, dataset=dataset, observe_ray_evidence=True, churn=churn)


def step_seconds(env, policy, seed: int) -> list[float]:  # noqa: ANN001
    """Wall seconds of each step of one episode under ``policy`` (reset not timed)."""
    obs, infos = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset(env)
    out = []
    while env.agents:
        t0 = time.perf_counter()
        actions = policy.act(obs, infos)
        obs, _, _, _, infos = env.step(actions)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", default=",".join(ATTACK_KINDS))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kinds = ["none"] + [k for k in args.kinds.split(",") if k and k != "none"]
    cold = {}
    for kind in kinds:
        env = make_env(kind, args.frames, args.seed)
        cold[kind] = statistics.median(step_seconds(env, parse_policy("hydra").build(), args.seed))
    env = make_env("spoof", args.frames, args.seed)
    step_seconds(env, parse_policy("hydra").build(), args.seed)  # warm the message cache
    warm = {}
    for name in DEFENSES:  # messages cached, fusion recomputed (the stage-1 cache emptied before each)
        env.messages.stage1_cache.clear()
        warm[name] = statistics.median(step_seconds(env, parse_policy(name).build(), args.seed))
    result = {
        "frames": args.frames, "threads": args.threads,
        "cold_s_per_step": {k: round(v, 3) for k, v in cold.items()},
        "cold_ratio_to_attack_free": {k: round(v / cold["none"], 2) for k, v in cold.items()},
        "warm_defense_s_per_step": {k: round(v, 4) for k, v in warm.items()},
        "warm_defense_ratio_to_hydra": {k: round(v / warm["hydra"], 2) for k, v in warm.items()},
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"attack preset, {args.frames} frames, HyDRA routing, {args.threads} threads; median seconds per step")
    for k in kinds:
        print(f"  cold, {k:8s}: {cold[k]:6.3f} s  ({cold[k] / cold['none']:.2f}x attack-free)")
    print("warm cache (spoofer present), per defense:")
    for k in DEFENSES:
        print(f"  {k:16s}: {warm[k]:7.4f} s  ({warm[k] / warm['hydra']:.2f}x HyDRA)")


if __name__ == "__main__":
    main()
