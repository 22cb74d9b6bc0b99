"""Building the env from a preset, a pose-noise sigma and ``EnvConfig`` overrides, or from a full config.

:func:`make_parallel_env` is what ``hydra_env.parallel_env`` (the package's front door) calls; code
inside the package (the central router, the bench) calls it here, so that nothing below the
facade imports the facade.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hydra_env.config import EnvConfig
    from hydra_env.data.frame import FrameSource
    from hydra_env.env.messages import MessageCache
    from hydra_env.env.parallel_env import HydraParallelEnv

__all__ = ["make_parallel_env"]


def make_parallel_env(preset: str = "latent", pose_noise: float = 0.0, seed: int | None = None,
                      render_mode: str | None = None, config: EnvConfig | None = None,
                      source: FrameSource | None = None, messages: MessageCache | None = None,
                      **overrides: Any) -> HydraParallelEnv:
    """The env of ``preset`` at ``pose_noise`` with ``overrides``, or of ``config`` (not both):
    the arguments of :func:`hydra_env.parallel_env`, which documents them; ``messages``: a message
    cache shared with other envs of the same frames (the bench's policies of one job)."""
    from hydra_env.config import make_config
    from hydra_env.env.parallel_env import HydraParallelEnv

    if config is not None and overrides:
        raise ValueError(f"pass either config or EnvConfig overrides, not both; got overrides {sorted(overrides)}")
    if config is not None and (preset != "latent" or not (isinstance(pose_noise, (int, float)) and pose_noise == 0)):
        raise ValueError(f"pass either config or preset / pose_noise, not both (a config holds its own churn and "
                         f"pose noise); got preset={preset!r}, pose_noise={pose_noise!r}")
    cfg = config if config is not None else make_config(preset, pose_noise, **overrides)
    return HydraParallelEnv(cfg, source=source, render_mode=render_mode, seed=seed, messages=messages)
