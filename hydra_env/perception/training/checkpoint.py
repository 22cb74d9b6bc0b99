"""Resumable training state on cached maps: weights + optimiser moments (safetensors) and the step,
elapsed time and RNG state (JSON), each file written atomically. A rerun of the same command loads
them and continues (fusion, aligner and E2E training share this)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save
from torch import nn

from hydra_env.perception.zoo import write_atomic

__all__ = ["checkpoint_paths", "load_checkpoint", "save_checkpoint"]


def checkpoint_paths(run: Path) -> tuple[Path, Path]:
    """The weights file and the JSON state file of run folder ``run``."""
    return run / "checkpoint.safetensors", run / "checkpoint.json"


def save_checkpoint(run: Path, model: nn.Module, optim: torch.optim.Optimizer, step: int, rng: np.random.Generator,
                    elapsed: float, skip_prefixes: tuple[str, ...] = ("detector.",)) -> None:
    """``model``'s state (keys starting with ``skip_prefixes`` left out: frozen parts) and ``optim``'s moments."""
    weights, state_path = checkpoint_paths(run)
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()
               if not k.startswith(skip_prefixes)}
    for i, group in enumerate(optim.state_dict()["state"].values()):
        for key, value in group.items():
            if torch.is_tensor(value):
                tensors[f"optim.{i}.{key}"] = value.detach().contiguous().reshape(value.shape)
    write_atomic(weights, save(tensors))
    write_atomic(state_path, json.dumps({"step": step, "elapsed_s": elapsed, "rng": rng.bit_generator.state}).encode())


def load_checkpoint(run: Path, model: nn.Module, optim: torch.optim.Optimizer,
                    rng: np.random.Generator) -> tuple[int, float]:
    """Restore what :func:`save_checkpoint` wrote into ``model``, ``optim`` and ``rng``; ``(step, elapsed_s)``,
    ``(0, 0.0)`` when the run has no checkpoint."""
    weights, state_path = checkpoint_paths(run)
    if not (weights.exists() and state_path.exists()):
        return 0, 0.0
    tensors = load_file(str(weights))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=False)
    opt_state = optim.state_dict()
    params = list(opt_state["state"].keys()) or list(range(sum(len(g["params"]) for g in opt_state["param_groups"])))
    for i, pid in enumerate(params):
        group = {k.split(".", 2)[2]: v for k, v in tensors.items() if k.startswith(f"optim.{i}.")}
        if group:
            opt_state["state"][pid] = group
    optim.load_state_dict(opt_state)
    state = json.loads(state_path.read_text())
    rng.bit_generator.state = state["rng"]
    return int(state["step"]), float(state["elapsed_s"])
