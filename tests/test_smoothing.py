"""Pose smoothing: noise reduction on a straight drive, exact corrections tracked, yaw wrap, determinism, validation."""

from __future__ import annotations

import numpy as np
import pytest

from hydra_env.collab.smoothing import PoseSmoother, PoseSmootherConfig
from hydra_env.geometry.transforms import wrap_angle

DT = 0.1
REPORTED_COV = np.diag([0.4 ** 2, 0.4 ** 2, np.radians(0.4) ** 2])


def straight_drive(frames: int = 110, speed: float = 10.0, yaw: float = np.radians(30.0),
                   yaw_rate: float = 0.0, start_yaw: float | None = None) -> np.ndarray:
    t = np.arange(frames) * DT
    heading = (yaw if start_yaw is None else start_yaw) + yaw_rate * t
    if yaw_rate == 0.0:
        x, y = speed * t * np.cos(heading), speed * t * np.sin(heading)
    else:
        x, y = np.cumsum(speed * np.cos(heading)) * DT, np.cumsum(speed * np.sin(heading)) * DT
    return np.c_[x, y, wrap_angle(heading)]


def noisy(truth: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = truth + np.c_[rng.normal(0, 0.4, (len(truth), 2)), np.radians(rng.normal(0, 0.4, len(truth)))]
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def run(reported: np.ndarray, corrections: np.ndarray | None = None, corr_cov: np.ndarray | None = None,
        config: PoseSmootherConfig | None = None) -> np.ndarray:
    sm = PoseSmoother(reported[0], REPORTED_COV, config)
    out = [sm.pose]
    for t in range(1, len(reported)):
        corr = None if corrections is None else corrections[t]
        out.append(sm.step(reported[t], REPORTED_COV, corr, corr_cov if corr is not None else None, dt=DT))
    return np.array(out)


def rmse(poses: np.ndarray, truth: np.ndarray, burn_in: int = 10) -> tuple[float, float]:
    """Position RMSE (m) and yaw RMSE (deg) over the frames after ``burn_in``."""
    d = poses[burn_in:] - truth[burn_in:]
    pos = np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))
    return float(pos), float(np.degrees(np.sqrt(np.mean(wrap_angle(d[:, 2]) ** 2))))


def test_smoothing_reduces_iid_pose_noise_on_a_straight_drive():
    truth = straight_drive()
    raw, smooth = [], []
    for seed in range(3):
        reported = noisy(truth, seed)
        raw.append(rmse(reported, truth))
        smooth.append(rmse(run(reported), truth))
    raw_pos, raw_yaw = np.mean(raw, axis=0)
    pos, yaw = np.mean(smooth, axis=0)
    assert raw_pos == pytest.approx(0.55, abs=0.05) and raw_yaw == pytest.approx(0.41, abs=0.06)
    assert pos < 0.6 * raw_pos  # measured 0.26 vs 0.55 m (mean of 3 seeds)
    assert yaw < 0.85 * raw_yaw  # measured 0.29 vs 0.41 deg


def test_exact_corrections_are_tracked():
    truth = straight_drive()
    smooth = run(noisy(truth, 7), corrections=truth, corr_cov=np.eye(3) * 1e-6)
    pos, yaw = rmse(smooth, truth)
    assert pos < 0.01 and yaw < 0.05


def test_yaw_wraps_through_pi_without_jumps():
    # Heading sweeps through +-pi (0.3 rad/s from 3.0 rad): the filter must not see a 2 pi step.
    truth = straight_drive(yaw_rate=0.3, start_yaw=3.0)
    smooth = run(noisy(truth, 3))
    assert np.all(smooth[:, 2] > -np.pi) and np.all(smooth[:, 2] <= np.pi)
    assert np.any(truth[:, 2] < 0) and np.any(truth[:, 2] > 3.0)  # it does cross
    err = np.degrees(np.abs(wrap_angle(smooth[10:, 2] - truth[10:, 2])))
    assert err.max() < 1.5


def test_deterministic_and_covariance_shrinks():
    truth = straight_drive(frames=30)
    reported = noisy(truth, 11)
    np.testing.assert_array_equal(run(reported), run(reported))
    sm = PoseSmoother(reported[0], REPORTED_COV)
    for t in range(1, 30):
        sm.step(reported[t], REPORTED_COV)
    assert np.all(np.diag(sm.covariance) < np.diag(REPORTED_COV))
    np.testing.assert_allclose(sm.velocity[:2], [10 * np.cos(np.radians(30)), 10 * np.sin(np.radians(30))], atol=1.5)
    assert sm.frames == 30


def test_predict_only_and_correction_only_frames():
    sm = PoseSmoother(np.zeros(3), REPORTED_COV)
    for t in range(1, 20):
        sm.step(np.array([t * 1.0, 0.0, 0.0]), REPORTED_COV, dt=DT)  # 10 m/s along x
    before = sm.pose
    predicted = sm.step(None, None, dt=DT)
    assert predicted[0] == pytest.approx(before[0] + 1.0, abs=0.1)
    corrected = sm.step(None, None, np.array([21.0, 0.0, 0.0]), np.eye(3) * 1e-8, dt=DT)
    np.testing.assert_allclose(corrected, [21.0, 0.0, 0.0], atol=1e-4)


def test_validation():
    with pytest.raises(ValueError, match=r"PoseSmootherConfig\.accel_std"):
        PoseSmootherConfig(accel_std=0.0)
    with pytest.raises(ValueError, match="first_pose"):
        PoseSmoother(np.array([np.nan, 0.0, 0.0]), REPORTED_COV)
    sm = PoseSmoother(np.zeros(3), REPORTED_COV)
    with pytest.raises(ValueError, match="reported_cov"):
        sm.step(np.zeros(3), np.ones((3, 2)))
    with pytest.raises(ValueError, match="correction_cov is required"):
        sm.step(np.zeros(3), REPORTED_COV, correction=np.zeros(3))
    with pytest.raises(ValueError, match="dt"):
        sm.step(np.zeros(3), REPORTED_COV, dt=-0.1)
