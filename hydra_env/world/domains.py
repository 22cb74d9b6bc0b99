"""Named LiDAR sensor domains.

Detectors in hydra-env are trained per *data domain*; an agent whose detector was trained on another
domain is latent-heterogeneous (``X_P``) to the ego. A domain here is a :class:`LidarSpec`: beam
layout, range, noise and intensity calibration all differ, so point clouds (and the features a
detector learns from them) differ in density, vertical coverage and intensity statistics.

| name | beams | vertical FOV | azimuth | range | noise / dropout | models |
| --- | --- | --- | --- | --- | --- | --- |
| ``d0`` | 32 | +10 / -30 deg | 1024 | 100 m | 2 cm, 2 % | CARLA's default ray-cast LiDAR (OpenCOOD / OPV2V) |
| ``d1`` | 64 | +2 / -24.9 deg | 1024 | 120 m | 1.5 cm, 5 % | Velodyne HDL-64E (KITTI-like), darker intensities |
| ``d2`` | 16 | +15 / -15 deg | 1024 | 100 m | 3 cm, 15 % | VLP-16-like sparse puck, jittered spin, noisy intensity |

Azimuth stays at 1024 columns everywhere so that the 64-beam domain still casts in tens of
milliseconds. Use :func:`get_domain` for lookups with a helpful error.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

from hydra_env.world.lidar import LidarSpec

__all__ = ["DOMAINS", "DEFAULT_DOMAIN", "UnknownDomainError", "domain_names", "get_domain"]

_D0 = LidarSpec(
    name="d0",
    channels=32,
    fov_up_deg=10.0,
    fov_down_deg=-30.0,
    azimuth_steps=1024,
    max_range=100.0,
    min_range=0.5,
    range_noise_std=0.02,
    dropout=0.02,
    intensity_noise_std=0.02,
    azimuth_jitter=False,
    intensity_gain=1.0,
    intensity_falloff_m=300.0,
)

_D1 = LidarSpec(
    name="d1",
    channels=64,
    fov_up_deg=2.0,
    fov_down_deg=-24.9,
    azimuth_steps=1024,
    max_range=120.0,
    min_range=0.9,
    range_noise_std=0.015,
    dropout=0.05,
    intensity_noise_std=0.04,
    azimuth_jitter=False,
    intensity_gain=0.7,
    intensity_falloff_m=120.0,
)

_D2 = LidarSpec(
    name="d2",
    channels=16,
    fov_up_deg=15.0,
    fov_down_deg=-15.0,
    azimuth_steps=1024,
    max_range=100.0,
    min_range=0.4,
    range_noise_std=0.03,
    dropout=0.15,
    intensity_noise_std=0.08,
    azimuth_jitter=True,
    intensity_gain=1.2,
    intensity_falloff_m=500.0,
)

DOMAINS: Mapping[str, LidarSpec] = MappingProxyType({s.name: s for s in (_D0, _D1, _D2)})
"""Read-only registry ``name -> LidarSpec``; each spec's ``name`` equals its key."""

DEFAULT_DOMAIN: str = "d0"
"""The domain the ego's detector is trained on unless configured otherwise."""


class UnknownDomainError(KeyError, ValueError):
    """Raised by :func:`get_domain` for an unregistered name (catchable as KeyError or ValueError)."""

    def __str__(self) -> str:  # KeyError would print the repr of its argument
        return str(self.args[0]) if self.args else ""


def domain_names() -> tuple[str, ...]:
    """Registered domain names, sorted."""
    return tuple(sorted(DOMAINS))


def get_domain(name: str) -> LidarSpec:
    """The :class:`LidarSpec` registered as ``name``; :class:`UnknownDomainError` listing the valid
    names otherwise."""
    try:
        return DOMAINS[name]
    except (KeyError, TypeError):
        raise UnknownDomainError(
            f"unknown LiDAR domain {name!r}; valid names: {', '.join(domain_names())}"
        ) from None
