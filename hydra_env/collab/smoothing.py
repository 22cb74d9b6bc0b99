"""Per-collaborator pose smoothing across frames: a constant-velocity Kalman filter (filterpy) over SE(2) poses.

State ``[x, y, yaw, vx, vy, yaw_rate]`` in the ego's (world-fixed) frame, constant-velocity model
with white acceleration noise (``accel_std`` on x and y, ``yaw_accel_std`` on yaw; filterpy's
``Q_discrete_white_noise`` with ``order_by_dim=False``). Each :meth:`PoseSmoother.step` predicts by
``dt``, updates with the reported pose, then, when there is one, with the pose-graph correction
(AG-PGO / CoAlign pose and covariance). The correction is treated as an independent measurement
of the same pose: AG-PGO's estimate is fixed by the anchors, the reported pose only starts it.

Why a linear ``KalmanFilter`` and not the ``UnscentedKalmanFilter``
-----------------------------------------------------------------
The motion model and the measurement (the pose itself) are both *linear*; the only nonlinearity is
the wrap-around of yaw. The Kalman filter is then the exact Gaussian filter, and the unscented
transform of a linear model reproduces it: a filterpy 2.0 UKF (Merwe points, wrapped ``residual_x``
/ ``residual_z``, circular means, ``state_add``) tracked this filter to 2e-8 over 110 frames of a
turning track through yaw = pi, at about ten times the cost (0.70 ms vs 0.07 ms per frame here: 13
sigma points through Python callbacks). It would also need its sigma points redrawn by hand between
the two updates of one frame (filterpy draws them only in ``predict``). Yaw is handled
exactly by *unwrapping the measurement against the prediction* before each update
(``z_yaw <- yaw_pred + wrap(z_yaw - yaw_pred)``, i.e. the innovation is wrapped) and wrapping the
state's yaw after it. The UKF's numbers also changed from filterpy 1.4.5 to 2.0 (sigma points
redrawn in ``predict``), while the linear filter is the textbook one, which suits the declared
``filterpy>=1.4.5`` range.

Defaults and limits
-------------------
``accel_std=3`` m/s^2 and ``yaw_accel_std=0.3`` rad/s^2 (10 Hz, reported noise 0.4 m / 0.4 deg,
mean of 10 tracks, RMSE after a 10-frame burn-in): a straight drive at 10 m/s, 0.28 m / 0.29 deg
against 0.56 m / 0.40 deg raw; a 0.4 rad/s turn at 10 m/s, 0.41 m / 0.33 deg against 0.56 m /
0.40 deg (a constant-velocity model lags in turns: with ``accel_std=2`` the turn gives 0.53 m, with
1 it is worse than raw, 0.98 m). Smoothing removes frame-to-frame (``iid``) noise; a constant bias
in the reported pose (``bias`` noise model) passes through unless corrections remove it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hydra_env.geometry.transforms import wrap_angle

__all__ = ["PoseSmoother", "PoseSmootherConfig"]


@dataclass(frozen=True)
class PoseSmootherConfig:
    """Process noise and initial velocity uncertainty of :class:`PoseSmoother`."""

    accel_std: float = 3.0  # m/s^2, white acceleration on x and y (a 10 m/s, 0.4 rad/s turn is 4 m/s^2)
    yaw_accel_std: float = 0.3  # rad/s^2, white angular acceleration
    initial_speed_std: float = 10.0  # m/s, prior std of vx and vy at creation
    initial_yaw_rate_std: float = 0.5  # rad/s, prior std of the yaw rate at creation

    def __post_init__(self) -> None:
        for name in ("accel_std", "yaw_accel_std", "initial_speed_std", "initial_yaw_rate_std"):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            if not ok:
                raise ValueError(f"PoseSmootherConfig.{name} must be a finite number > 0; got {v!r}")


class PoseSmoother:
    """One collaborator's pose filter, created on its first reported pose; :meth:`step` once per later frame."""

    def __init__(self, first_pose: np.ndarray, first_cov: np.ndarray, config: PoseSmootherConfig | None = None) -> None:
        self.config = config if config is not None else PoseSmootherConfig()
        pose = _pose(first_pose, "first_pose")
        cov = _cov(first_cov, "first_cov")
        from filterpy.kalman import KalmanFilter  # here, not at import: filterpy pulls in scipy.stats (1-2 s)

        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.r_[pose[:2], wrap_angle(pose[2]), 0.0, 0.0, 0.0].reshape(6, 1)
        p = np.zeros((6, 6))
        p[:3, :3] = cov
        c = self.config
        p[3:, 3:] = np.diag([c.initial_speed_std ** 2, c.initial_speed_std ** 2, c.initial_yaw_rate_std ** 2])
        kf.P = p
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self._kf = kf
        self._scale = np.array([c.accel_std, c.accel_std, c.yaw_accel_std] * 2)
        self._dt: float | None = None
        self._f = self._q = np.eye(6)
        self.frames = 1

    @property
    def pose(self) -> np.ndarray:
        """Current smoothed pose ``(x, y, yaw)``, yaw in ``(-pi, pi]``."""
        return self._kf.x[:3, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Current ``3x3`` covariance of the smoothed pose."""
        return self._kf.P[:3, :3].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Current ``(vx, vy, yaw_rate)`` estimate."""
        return self._kf.x[3:, 0].copy()

    def step(self, reported_pose: np.ndarray | None, reported_cov: np.ndarray | None,
             correction: np.ndarray | None = None, correction_cov: np.ndarray | None = None,
             dt: float = 0.1) -> np.ndarray:
        """Predict by ``dt`` s, update with the reported pose, then with the correction; the smoothed pose ``(3,)``.

        ``reported_pose=None`` skips that update (no report this frame); a correction needs its covariance.
        """
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and math.isfinite(dt) and dt >= 0):
            raise ValueError(f"PoseSmoother.step: dt must be a finite number >= 0; got {dt!r}")
        measurements = []
        if reported_pose is not None:
            if reported_cov is None:
                raise ValueError("PoseSmoother.step: reported_cov is required with reported_pose")
            measurements.append((_pose(reported_pose, "reported_pose"), _cov(reported_cov, "reported_cov")))
        if correction is not None:
            if correction_cov is None:
                raise ValueError("PoseSmoother.step: correction_cov is required with correction")
            measurements.append((_pose(correction, "correction"), _cov(correction_cov, "correction_cov")))
        kf = self._kf
        if self._dt != dt:  # F and Q of the last dt are kept (frames usually share one dt)
            self._dt = float(dt)
            self._f = np.eye(6)
            self._f[:3, 3:] = dt * np.eye(3)
            from filterpy.common import Q_discrete_white_noise

            q = Q_discrete_white_noise(dim=2, dt=float(dt), var=1.0, block_size=3, order_by_dim=False)
            self._q = q * np.outer(self._scale, self._scale)
        kf.predict(F=self._f, Q=self._q)
        self._wrap()
        for z, r in measurements:
            z = z.copy()
            z[2] = kf.x[2, 0] + wrap_angle(z[2] - kf.x[2, 0])  # wrapped innovation
            kf.update(z.reshape(3, 1), R=r)
            self._wrap()
        self.frames += 1
        return self.pose

    def _wrap(self) -> None:
        self._kf.x[2, 0] = float(wrap_angle(self._kf.x[2, 0]))


def _pose(value: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"PoseSmoother: {name} must be a finite (3,) pose (x, y, yaw); got {value!r}")
    return p


def _cov(value: np.ndarray, name: str) -> np.ndarray:
    c = np.asarray(value, dtype=np.float64)
    ok = c.shape == (3, 3) and bool(np.all(np.isfinite(c)))
    if not ok or np.abs(c - c.T).max() > 1e-9 * (1.0 + np.abs(c).max()) or np.any(np.diag(c) < 0):
        raise ValueError(f"PoseSmoother: {name} must be a finite symmetric (3, 3) covariance; got {value!r}")
    return c
