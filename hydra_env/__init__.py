"""hydra-env: a PettingZoo benchmark environment for heterogeneous collaborative perception.

Layout and conventions: ``docs/design.md``. Boxes are ``(N, 7)`` arrays ``x, y, z, l, w, h, yaw``
(z at the box centre, yaw CCW from +x); labels ``0 vehicle, 1 pedestrian, 2 truck``.

The vocabulary a fusion policy needs is re-exported here (``from hydra_env import EGO, Route, ...``):
``EGO`` (the ego's agent id), ``Route`` and ``Alignment`` (the actions), ``CLASS_NAMES`` and
``ARCHITECTURES`` (label and ``architecture`` indices), ``pack_detections`` / ``unpack_detections``
/ ``unpack_boxes`` (the padded box arrays of observations) and ``public_infos`` (infos without the
privileged truth). ``hydra_env.hydra_v0`` is the PettingZoo-style module (``env``, ``raw_env``,
``parallel_env``); ``hydra_env.parallel_env`` is its short form.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hydra_env.config import EnvConfig
    from hydra_env.data.frame import FrameSource
    from hydra_env.env.parallel_env import HydraParallelEnv

from hydra_env.core.classes import CLASS_NAMES
from hydra_env.core.version import __version__

__all__ = ["ARCHITECTURES", "CLASS_NAMES", "EGO", "Alignment", "Route", "hydra_v0", "pack_detections",
           "parallel_env", "public_infos", "unpack_boxes", "unpack_detections"]

_LAZY_EXPORTS: dict[str, str] = {
    "ARCHITECTURES": "hydra_env.perception.types",
    "EGO": "hydra_env.env.types",
    "Alignment": "hydra_env.env.types",
    "Route": "hydra_env.env.types",
    "pack_detections": "hydra_env.env.spaces",
    "unpack_boxes": "hydra_env.env.spaces",
    "unpack_detections": "hydra_env.env.spaces",
    "public_infos": "hydra_env.env.public",
}
"""Re-exported name -> its defining module, imported on first access: those modules import torch,
which ``import hydra_env`` must not (the CLI's ``--help`` and the policy registry stay instant)."""


_LAZY_MODULES: tuple[str, ...] = ("hydra_v0",)
"""Submodules reachable as attributes (``hydra_env.hydra_v0``) without an explicit import."""


def __getattr__(name: str) -> Any:
    """A name of :data:`_LAZY_EXPORTS` or :data:`_LAZY_MODULES`, imported on first access (PEP 562)."""
    if name in _LAZY_MODULES:
        return importlib.import_module(f"{__name__}.{name}")
    module = _LAZY_EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's names, the lazily imported ones included (for ``dir()`` and completion)."""
    return sorted({*globals(), *_LAZY_EXPORTS, *_LAZY_MODULES})


def parallel_env(preset: str = "latent", pose_noise: float = 0.0, seed: int | None = None,
                 render_mode: str | None = None, config: EnvConfig | None = None, source: FrameSource | None = None,
                 **overrides: Any) -> HydraParallelEnv:
    """The benchmark as a PettingZoo ``ParallelEnv``.

    ``preset`` is ``latent`` (E_P + H_P + X_P + X_P), ``arch`` (E_P + H_P + X_S + X_V), ``churn``
    (agents of random kinds arriving and leaving) or ``attack`` (``latent`` with the H_P lying; the
    keyword ``attack=`` names the attack, :func:`hydra_env.config.attack_churn`); ``pose_noise`` is
    the paper's sigma (metres and degrees) on every collaborator's reported pose; other keywords
    override ``EnvConfig`` fields.
    A full ``config`` (an :class:`hydra_env.config.EnvConfig`) replaces preset and overrides;
    ``source`` serves frames from another :class:`hydra_env.data.FrameSource` (e.g. a dataset on
    disk). ``seed`` seeds the first ``reset`` (later resets continue the same generator).
    """
    from hydra_env.env.factory import make_parallel_env

    return make_parallel_env(preset, pose_noise, seed, render_mode, config, source, **overrides)


def _register_gymnasium() -> None:
    """Make ``gymnasium.make("hydra_env/CentralRouter-v0", ...)`` and ``gymnasium.make_vec(...)`` work
    after ``import hydra_env`` (entry points are strings: nothing heavy is imported until the env is
    made; the vector entry point is :class:`hydra_env.env.vector.CentralRouterVectorEnv`)."""
    import gymnasium

    if "hydra_env/CentralRouter-v0" not in gymnasium.registry:
        gymnasium.register(id="hydra_env/CentralRouter-v0", entry_point="hydra_env.env.central:CentralRouterEnv",
                           vector_entry_point="hydra_env.env.vector:CentralRouterVectorEnv")


_register_gymnasium()
