"""Pose noise processes: the offsets a collaborator adds to the pose it reports, frame by frame."""

from __future__ import annotations

import numpy as np

from hydra_env.config import PoseNoise

__all__ = ["PoseNoiseProcess"]


class PoseNoiseProcess:
    """Draws ``(dx, dy, dyaw)`` offsets (metres, metres, radians) following a :class:`PoseNoise`.

    ``iid``: a fresh draw per frame; ``bias``: the first draw for every frame; ``ar1``:
    ``e_t = rho e_{t-1} + sqrt(1 - rho^2) eps_t`` starting from a draw, so every frame has the
    configured marginal std. Each process owns its generator (spawned from the env's).
    """

    def __init__(self, noise: PoseNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        self.rng = rng
        self._last: np.ndarray | None = None

    def _draw(self) -> np.ndarray:
        std = np.array([self.noise.pos_std, self.noise.pos_std, np.deg2rad(self.noise.rot_std)])
        if self.noise.distribution == "laplace":
            return self.rng.laplace(0.0, 1.0, 3) * std
        return self.rng.normal(0.0, 1.0, 3) * std

    def sample(self) -> np.ndarray:
        """The offset of the next frame."""
        if self.noise.is_zero:
            return np.zeros(3)
        if self._last is None or self.noise.model == "iid":
            self._last = self._draw()
        elif self.noise.model == "ar1":
            rho = self.noise.rho
            self._last = rho * self._last + np.sqrt(1.0 - rho * rho) * self._draw()
        return self._last.copy()
