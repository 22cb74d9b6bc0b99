"""Which torch device the env's models run on (``EnvConfig.device``), resolved once at construction.

``"cpu"`` (default), ``"cuda"`` (the current CUDA device) or ``"cuda:N"``. A CUDA device that this
torch cannot use is refused here, with what torch reports, rather than left to fail at the first
step or, worse, to fall back to the CPU unnoticed: nothing in the env moves a tensor to another
device than the one resolved here.
"""

from __future__ import annotations

import re

import torch

from hydra_env.core.names import DEVICE_PATTERN

__all__ = ["CPU_ONLY_ARCHS", "check_on_device", "resolve_device"]

CPU_ONLY_ARCHS = ("second", "voxelnet")
"""Encoders whose sparse convolution (``hydra_env/perception/sparse.py``) is written for the CPU:
their models are refused on another device (``check_on_device``), never silently run on the CPU."""


def resolve_device(spec: str, field: str = "EnvConfig.device") -> torch.device:
    """``spec`` as a usable ``torch.device`` (``ValueError`` naming ``field`` when it is malformed or
    names a CUDA device this torch cannot use)."""
    if not isinstance(spec, str) or re.fullmatch(DEVICE_PATTERN, spec) is None:
        raise ValueError(f"{field} must be 'cpu', 'cuda' or 'cuda:N'; got {spec!r}")
    device = torch.device(spec)
    if device.type == "cpu":
        return device
    if not torch.cuda.is_available():
        built = torch.version.cuda or "none (a CPU-only build)"
        raise ValueError(f"{field} {spec!r}: torch {torch.__version__} sees no CUDA device (torch.cuda.is_available() "
                         f"is False; its CUDA: {built}); use device='cpu'")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise ValueError(f"{field} {spec!r}: there are {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return device


def check_on_device(arch: str, name: str, device: torch.device) -> None:
    """``ValueError`` if model ``name`` of architecture ``arch`` cannot run on ``device``."""
    if device.type != "cpu" and arch in CPU_ONLY_ARCHS:
        raise ValueError(f"EnvConfig.device {str(device)!r}: model {name!r} ({arch}) runs on the CPU only (its sparse "
                         f"convolution is written for the CPU); use device='cpu' or PointPillars collaborators")
