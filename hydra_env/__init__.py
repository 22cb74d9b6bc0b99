"""hydra-env: a PettingZoo benchmark environment for heterogeneous collaborative perception.

Layout and conventions: see DESIGN.md. Boxes are ``(N, 7)`` arrays ``x, y, z, l, w, h, yaw``
(z at the box centre, yaw CCW from +x); labels ``0 vehicle, 1 pedestrian, 2 truck``.
"""

__version__ = "0.1.0"

CLASS_NAMES: tuple[str, ...] = ("vehicle", "pedestrian", "truck")
"""Detection classes in label order (V2X-Real super-classes)."""


def parallel_env(preset: str = "latent", pose_noise: float = 0.0, seed: int | None = None,
                 render_mode: str | None = None, config=None, source=None, **overrides):  # noqa: ANN001, ANN201
    """The benchmark as a PettingZoo ``ParallelEnv``.

    ``preset`` is ``latent`` (E_P + H_P + X_P + X_P), ``arch`` (E_P + H_P + X_S + X_V) or ``churn``
    (agents of random kinds arriving and leaving); ``pose_noise`` is the paper's sigma (metres and
    degrees) on every collaborator's reported pose; other keywords override ``EnvConfig`` fields.
    A full ``config`` (an :class:`hydra_env.config.EnvConfig`) replaces preset and overrides;
    ``source`` serves frames from another :class:`hydra_env.data.FrameSource` (e.g. a dataset on
    disk). ``seed`` seeds the first ``reset`` (later resets continue the same generator).
    """
    from hydra_env.config import make_config
    from hydra_env.env.parallel_env import HydraParallelEnv

    if config is not None and overrides:
        raise ValueError(f"pass either config or EnvConfig overrides, not both; got overrides {sorted(overrides)}")
    if config is not None and (preset != "latent" or not (isinstance(pose_noise, (int, float)) and pose_noise == 0)):
        raise ValueError(f"pass either config or preset / pose_noise, not both (a config holds its own churn and "
                         f"pose noise); got preset={preset!r}, pose_noise={pose_noise!r}")
    cfg = config if config is not None else make_config(preset, pose_noise, **overrides)
    return HydraParallelEnv(cfg, source=source, render_mode=render_mode, seed=seed)


def _register_gymnasium() -> None:
    """Make ``gymnasium.make("hydra_env/CentralRouter-v0", ...)`` work after ``import hydra_env``
    (the entry point is a string: nothing heavy is imported until the env is made)."""
    import gymnasium

    if "hydra_env/CentralRouter-v0" not in gymnasium.registry:
        gymnasium.register(id="hydra_env/CentralRouter-v0", entry_point="hydra_env.env.central:CentralRouterEnv")


_register_gymnasium()
