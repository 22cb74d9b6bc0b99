"""SE(2)/SE(3) transforms: hand-computed values and hypothesis properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_env.geometry import (
    matrix_to_se2,
    se2_compose,
    se2_inverse,
    se2_relative,
    se2_to_matrix,
    se2_transform_points,
    se3_compose,
    se3_from_pose,
    se3_inverse,
    se3_transform_points,
    transform_boxes,
    wrap_angle,
)

coord = st.floats(-200, 200, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
pose_st = st.tuples(coord, coord, angle).map(np.array)


def test_wrap_angle_range_and_pi_convention():
    a = wrap_angle(np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 7.0]))
    np.testing.assert_allclose(a[:6], [0.0, np.pi, np.pi, np.pi, np.pi, 0.0], atol=1e-12)
    assert a[6] == pytest.approx(7.0 - 2 * np.pi)
    assert np.all(a > -np.pi) and np.all(a <= np.pi)


def test_compose_hand_value():
    # B in A: translate (1, 0), rotate 90 deg. C in B: (1, 0, 0). So C in A is (1, 1, 90 deg).
    out = se2_compose(np.array([1.0, 0.0, np.pi / 2]), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(out, [1.0, 1.0, np.pi / 2], atol=1e-12)


def test_transform_points_and_boxes_hand_value():
    pose = np.array([10.0, -2.0, np.pi / 2])
    pts = se2_transform_points(pose, np.array([[1.0, 0.0, 5.0]]))
    np.testing.assert_allclose(pts, [[10.0, -1.0, 5.0]], atol=1e-12)
    box = np.array([[1.0, 0.0, 0.8, 4.0, 2.0, 1.5, np.pi * 0.75, 0.9]])
    out = transform_boxes(box, pose)
    np.testing.assert_allclose(out[0, :3], [10.0, -1.0, 0.8], atol=1e-12)
    np.testing.assert_allclose(out[0, 3:6], [4.0, 2.0, 1.5])
    assert out[0, 6] == pytest.approx(-0.75 * np.pi)  # 0.75 pi + 0.5 pi wraps to -0.75 pi
    assert out[0, 7] == 0.9  # extra columns pass through


def test_bad_shapes_raise_with_names():
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., 3\)"):
        se2_compose(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="boxes"):
        transform_boxes(np.zeros((3, 6)), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        se2_inverse(np.array([np.nan, 0.0, 0.0]))


@settings(max_examples=200, deadline=None)
@given(pose_st, pose_st)
def test_compose_matches_matrices(a, b):
    expected = matrix_to_se2(se2_to_matrix(a) @ se2_to_matrix(b))
    got = se2_compose(a, b)
    np.testing.assert_allclose(got[:2], expected[:2], atol=1e-9)
    assert abs(wrap_angle(got[2] - expected[2])) < 1e-9


@settings(max_examples=200, deadline=None)
@given(pose_st)
def test_inverse_roundtrip(p):
    ident = se2_compose(p, se2_inverse(p))
    np.testing.assert_allclose(ident, [0.0, 0.0, 0.0], atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(pose_st, pose_st)
def test_relative_pose_maps_frames(ref, other):
    rel = se2_relative(ref, other)
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    via_world = se2_transform_points(se2_inverse(ref), se2_transform_points(other, pts))
    np.testing.assert_allclose(se2_transform_points(rel, pts), via_world, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(pose_st, st.floats(0.1, 10), st.floats(0.1, 5), angle)
def test_box_transform_preserves_corners(pose, l, w, yaw):
    box = np.array([[3.0, -1.0, 0.5, l, w, 1.0, yaw]])
    out = transform_boxes(box, pose)
    assert -np.pi < out[0, 6] <= np.pi
    # the +l/2 front-centre point moves rigidly with the box
    front = box[0, :2] + 0.5 * l * np.array([np.cos(yaw), np.sin(yaw)])
    moved = se2_transform_points(pose, front[None])[0]
    np.testing.assert_allclose(out[0, :2] + 0.5 * l * np.array([np.cos(out[0, 6]), np.sin(out[0, 6])]), moved, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(coord, coord, coord, angle, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_se3_inverse_and_points(x, y, z, yaw, pitch, roll):
    t = se3_from_pose(x, y, z, yaw, pitch, roll)
    np.testing.assert_allclose(se3_compose(t, se3_inverse(t)), np.eye(4), atol=1e-9)
    pts = np.array([[1.0, 2.0, 3.0, 0.7]])
    back = se3_transform_points(se3_inverse(t), se3_transform_points(t, pts))
    np.testing.assert_allclose(back, pts, atol=1e-8)


def test_se3_yaw_only_matches_se2():
    t = se3_from_pose(4.0, 5.0, 1.8, 0.3)
    pts = np.array([[1.0, -2.0, 0.5]])
    out = se3_transform_points(t, pts)
    np.testing.assert_allclose(out[:, :2], se2_transform_points(np.array([4.0, 5.0, 0.3]), pts[:, :2]), atol=1e-12)
    assert out[0, 2] == pytest.approx(2.3)
