"""How often ``EnvConfig.pose_check`` re-poses a collaborator, honest or lying (issue 31, docs/attacks.md).

    python tools/pose_check_rate.py --worlds 9100 9101 9102          # held-out worlds
    python tools/pose_check_rate.py --worlds 4242 4243 4244 4245 4246 --attacks none

Plays the ``attack`` preset (one H_P lying by ``pose``, or its attack-free twin for ``none``) with
HyDRA's routes and the check at ``--check`` metres, 20 frames a world, and counts the agent-frames
whose pose the check replaced: by agent (the liar or an honest one), noise and attack. Prints one
line per group, and with ``--verbose`` every re-posed agent-frame with its shift (x m, y m, yaw rad).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra_env  # noqa: E402
from hydra_env.config import attack_churn  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.env import pipeline  # noqa: E402
from policies.hydra import HyDRA  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[9100, 9101, 9102])
    ap.add_argument("--attacks", nargs="+", default=["none", "pose"], choices=["none", "pose"])
    ap.add_argument("--noises", type=float, nargs="+", default=[0.0, 0.4])
    ap.add_argument("--check", type=float, default=1.5)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    counts: dict[tuple, list[bool]] = {}
    state = {"key": None, "liar": None}
    checked = pipeline.FusionPipeline._checked_poses

    def counted(self, request, agents):  # noqa: ANN001, ANN202 - wraps the pipeline's method
        out = checked(self, request, agents)
        for a in agents:
            shift = out.agents[a].reported - request.agents[a].reported
            moved = bool(np.any(shift != 0))
            counts.setdefault((*state["key"], a == state["liar"]), []).append(moved)
            if moved and args.verbose:
                print("re-posed", state["key"], a, "frame", request.index, np.round(shift, 3))
        return out

    pipeline.FusionPipeline._checked_poses = counted
    for noise in args.noises:
        for kind in args.attacks:
            for world in args.worlds:
                state["key"] = (noise, kind)
                churn = attack_churn("pose", noise)
                if kind == "none":
                    churn = replace(churn, initial=tuple(replace(s, attack=None) for s in churn.initial))
                dataset = DatasetConfig(seed=world, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))
                env = hydra_env.parallel_env("attack", dataset=dataset, churn=churn, pose_check=args.check)
                obs, infos = env.reset(seed=0)
                state["liar"] = next((a for a in env.agents if a != "ego" and infos[a]["truth"].get("attack")), None)
                policy = HyDRA()
                policy.reset(env)
                while env.agents:
                    obs, _, _, _, infos = env.step(policy.act(obs, infos))
    for (noise, kind, lying), moved in sorted(counts.items(), key=str):
        print(f"sigma {noise:g}, attack {kind}, {'liar' if lying else 'honest'}: {np.mean(moved):.3f} of "
              f"{len(moved)} agent-frames re-posed")


if __name__ == "__main__":
    main()
