"""Tests for ``hydra_env.geometry.iou``: hand-computed edge cases, shapely cross-checks, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import box as shapely_box

from hydra_env.geometry.iou import bev_intersection_area, bev_iou, box_corners_bev, iou_3d, nms_bev

SQRT2 = math.sqrt(2.0)


def box(x=0.0, y=0.0, l=2.0, w=1.0, yaw=0.0, z=0.0, h=1.0, dtype=np.float64) -> np.ndarray:
    """One box as a ``(1, 7)`` array."""
    return np.array([[x, y, z, l, w, h, yaw]], dtype=dtype)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """BEV IoU of two single boxes, checking it is the same both ways round."""
    forward, backward = bev_iou(a, b)[0, 0], bev_iou(b, a)[0, 0]
    assert forward == pytest.approx(backward, abs=1e-12)
    return float(forward)


def random_boxes(rng: np.random.Generator, n: int, span: float) -> np.ndarray:
    """``n`` boxes with centres in a ``span``-wide square: cars, pedestrians, trucks and odd shapes."""
    sizes = np.array([[4.0, 1.8, 1.6], [0.7, 0.7, 1.7], [8.0, 2.6, 3.2]])
    out = np.empty((n, 7))
    out[:, :2] = rng.uniform(-span / 2, span / 2, (n, 2))
    out[:, 2] = rng.uniform(-1.0, 1.0, n)
    out[:, 3:6] = sizes[rng.integers(0, 3, n)] * rng.uniform(0.8, 1.2, (n, 3))
    odd = rng.random(n) < 0.3
    out[odd, 3:6] = rng.uniform(0.05, 10.0, (odd.sum(), 3))
    out[:, 6] = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    return out


def shapely_polygons(boxes: np.ndarray) -> np.ndarray:
    """Footprints built independently of ``box_corners_bev``: axis box, rotate by yaw, translate."""
    polygons = []
    for x, y, _, l, w, _, yaw in boxes:
        footprint = affinity.rotate(shapely_box(-l / 2, -w / 2, l / 2, w / 2), yaw, origin=(0, 0), use_radians=True)
        polygons.append(affinity.translate(footprint, x, y))
    return np.array(polygons, dtype=object)


def shapely_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return shapely.area(shapely.intersection(shapely_polygons(a)[:, None], shapely_polygons(b)[None, :]))


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    pa, pb = shapely_polygons(a)[:, None], shapely_polygons(b)[None, :]
    return shapely.area(shapely.intersection(pa, pb)) / shapely.area(shapely.union(pa, pb))


# ---------------------------------------------------------------------------------------------
# Corners


def test_box_corners_bev_hand_values_counter_clockwise():
    corners = box_corners_bev(np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2], [0, 0, 0, 2, 1, 1, 0]]))
    assert corners.shape == (2, 4, 2)
    np.testing.assert_allclose(corners[0], [[2, 4], [0, 4], [0, 0], [2, 0]], atol=1e-12)
    np.testing.assert_allclose(corners[1], [[1, -0.5], [1, 0.5], [-1, 0.5], [-1, -0.5]], atol=1e-12)
    x, y = corners[..., 0], corners[..., 1]
    shoelace = 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)
    np.testing.assert_allclose(shoelace, [8.0, 2.0])  # positive: counter-clockwise


def test_box_corners_bev_empty():
    assert box_corners_bev(np.zeros((0, 7))).shape == (0, 4, 2)


# ---------------------------------------------------------------------------------------------
# Hand-computed edge cases


@pytest.mark.parametrize(
    "b",
    [
        box(),
        box(yaw=np.pi / 4),
        box(x=1e4, y=-1e4, l=4.2, w=1.8, yaw=0.7),
        box(x=1e4, y=1e4, yaw=np.pi / 4, dtype=np.float32),
        box(x=-3.0, y=5.0, l=8.0, w=2.6, yaw=-2.5),
    ],
)
def test_identical_boxes_iou_one(b):
    assert iou(b, b) == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "a, b",
    [
        (box(), box(x=2.0)),  # shared short edge
        (box(), box(y=1.0)),  # shared long edge
        (box(yaw=0.5), box(x=2 * math.cos(0.5), y=2 * math.sin(0.5), yaw=0.5)),
        (box(l=2, w=2), box(x=2, y=2, l=2, w=2)),  # corners touching
        (box(l=2, w=2), box(x=1 + SQRT2, l=2, w=2, yaw=np.pi / 4)),  # diamond tip on an edge
        (box(), box(x=50.0)),  # far apart
    ],
)
def test_touching_or_disjoint_boxes_iou_zero(a, b):
    assert iou(a, b) == pytest.approx(0.0, abs=1e-12)
    assert bev_intersection_area(a, b)[0, 0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    "a, b, expected",
    [
        (box(), box(x=1.0), 1 / 3),  # collinear half overlap along l
        (box(yaw=0.5), box(x=math.cos(0.5), y=math.sin(0.5), yaw=0.5), 1 / 3),
        (box(l=2, w=2), box(y=1.0, l=2, w=2), 1 / 3),
        (box(l=4, w=2), box(x=0.5, y=0.3, l=1, w=1), 1 / 8),  # containment
        (box(l=4, w=4), box(x=0.5, l=1, w=1, yaw=np.pi / 4), 1 / 16),  # rotated box inside
        (box(l=2, w=2), box(l=2, w=2, yaw=np.pi / 4), (8 * SQRT2 - 8) / (16 - 8 * SQRT2)),  # octagon
        (box(l=4, w=1), box(l=4, w=1, yaw=np.pi / 2), 1 / 7),  # cross
        (box(l=4, w=1.8, yaw=0.3), box(l=1.8, w=4, yaw=0.3 + np.pi / 2), 1.0),  # l/w swapped, yaw + 90 deg
        (box(l=4, w=1.8, yaw=0.3), box(l=1.8, w=4, yaw=0.3 - np.pi / 2), 1.0),
        (box(l=4, w=1.8, yaw=0.3), box(l=4, w=1.8, yaw=0.3 + np.pi), 1.0),  # same rectangle
        (box(l=4, w=1.8, yaw=0.3), box(l=4, w=1.8, yaw=0.3 - 4 * np.pi), 1.0),
        (box(x=1e4, y=-1e4, yaw=0.7), box(x=1e4 + math.cos(0.7), y=-1e4 + math.sin(0.7), yaw=0.7), 1 / 3),
    ],
)
def test_hand_computed_iou(a, b, expected):
    assert iou(a, b) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    "a, b, expected",
    [
        (box(l=1e-4, w=1e-4), box(l=1e-4, w=1e-4), 1.0),
        (box(l=2e-4, w=1e-4, yaw=0.3), box(l=2e-4, w=1e-4, yaw=0.3 + np.pi), 1.0),
        (box(l=2e-4, w=1e-4), box(x=1e-4, l=2e-4, w=1e-4), 1 / 3),
        (box(l=2e-4, w=2e-4), box(x=2e-5, l=1e-4, w=1e-4, yaw=0.4), 0.25),
        (box(l=1e-4, w=1e-4), box(x=1e-4, l=1e-4, w=1e-4), 0.0),
    ],
)
def test_tiny_boxes(a, b, expected):
    assert iou(a, b) == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    "a, b",
    [
        (box(l=0, w=0), box(l=0, w=0)),
        (box(l=0, w=1), box(l=0, w=1)),
        (box(l=2, w=0, yaw=0.3), box(l=2, w=0, yaw=0.3)),
        (box(l=0, w=0), box(l=4, w=2)),
        (box(l=0, w=1), box(l=4, w=2, yaw=1.0)),
    ],
)
def test_zero_size_boxes_iou_zero_no_nan(a, b):
    assert iou(a, b) == 0.0
    assert bev_intersection_area(a, b)[0, 0] == 0.0
    assert iou_3d(a, b)[0, 0] == 0.0


def test_zero_height_3d_iou_zero():
    assert iou_3d(box(h=0.0), box(h=0.0))[0, 0] == 0.0
    assert iou_3d(box(h=0.0), box(h=2.0))[0, 0] == 0.0


def test_near_identical_float32_boxes():
    a = box(x=1000.0, y=-500.0, l=4.2, w=1.8, yaw=0.7, dtype=np.float32)
    b = a.copy()
    b[0, 6] = np.float32(0.7 + 1e-7)
    b[0, 0] = np.nextafter(a[0, 0], np.float32(np.inf))
    assert b[0, 6] != a[0, 6] and b[0, 0] != a[0, 0]
    assert iou(a, b) > 0.999
    c = box(l=4.2, w=1.8, yaw=1.3, dtype=np.float32)
    d = c.copy()
    d[0, 6] = np.nextafter(c[0, 6], np.float32(np.inf))
    assert iou(c, d) > 0.999999


def test_3d_hand_values():
    a = box(l=2, w=1, z=0.0, h=2.0)
    assert iou_3d(a, box(l=2, w=1, z=1.0, h=2.0))[0, 0] == pytest.approx(1 / 3)  # half height overlap
    assert iou_3d(a, box(l=2, w=1, z=2.0, h=2.0))[0, 0] == 0.0  # touching in z
    assert iou_3d(a, box(l=2, w=1, z=5.0, h=2.0))[0, 0] == 0.0
    assert iou_3d(a, box(x=1.0, l=2, w=1, z=1.0, h=2.0))[0, 0] == pytest.approx(1 / 7)  # (1 x 1) / (4 + 4 - 1)
    assert iou_3d(box(l=4, w=4, h=4), box(l=1, w=1, h=1, yaw=0.3))[0, 0] == pytest.approx(1 / 64)


# ---------------------------------------------------------------------------------------------
# Shapes, dtypes, validation


@pytest.mark.parametrize("fn", [bev_iou, iou_3d, bev_intersection_area])
@pytest.mark.parametrize("n, m", [(0, 5), (5, 0), (0, 0), (3, 4)])
def test_output_shape_and_dtype(fn, n, m):
    rng = np.random.default_rng(n * 10 + m)
    out = fn(random_boxes(rng, n, 5.0).astype(np.float32), random_boxes(rng, m, 5.0))
    assert out.shape == (n, m) and out.dtype == np.float64


def test_float16_and_extra_columns_accepted():
    boxes = random_boxes(np.random.default_rng(1), 6, 6.0)
    extra = np.hstack([boxes, np.ones((6, 2))])
    np.testing.assert_array_equal(bev_iou(extra, extra), bev_iou(boxes, boxes))
    half = boxes.astype(np.float16)
    np.testing.assert_allclose(bev_iou(half, half), bev_iou(half.astype(np.float64), half.astype(np.float64)))


@pytest.mark.parametrize("fn", [bev_iou, iou_3d, bev_intersection_area])
def test_bad_shapes_raise_naming_argument(fn):
    good = np.zeros((2, 7))
    with pytest.raises(ValueError, match=r"^a must have shape .*got shape \(3, 6\)"):
        fn(np.zeros((3, 6)), good)
    with pytest.raises(ValueError, match=r"^b must have shape .*got shape \(7,\)"):
        fn(good, np.zeros(7))
    with pytest.raises(ValueError, match=r"^b must have shape .*got shape \(1, 2, 7\)"):
        fn(good, np.zeros((1, 2, 7)))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_raises_naming_argument(bad):
    boxes = np.ones((3, 7))
    broken = boxes.copy()
    broken[1, 4] = bad
    with pytest.raises(ValueError, match=r"^b contains NaN"):
        bev_iou(boxes, broken)
    with pytest.raises(ValueError, match=r"^a contains NaN"):
        iou_3d(broken, boxes)
    with pytest.raises(ValueError, match=r"^boxes contains NaN"):
        box_corners_bev(broken)
    with pytest.raises(ValueError, match=r"^scores contains NaN"):
        nms_bev(boxes, np.array([0.5, bad, 0.1]), 0.5)


def test_negative_size_raises():
    with pytest.raises(ValueError, match=r"^a has negative sizes"):
        bev_iou(box(l=-1.0), box())


# ---------------------------------------------------------------------------------------------
# Against shapely


def test_matches_shapely_random_rectangular():
    rng = np.random.default_rng(20261214)
    # Rows: 40 boxes in a 6 m square (mostly overlapping), 20 spread over 60 m; columns likewise.
    a = np.vstack([random_boxes(rng, 40, 6.0), random_boxes(rng, 20, 60.0)])
    b = np.vstack([random_boxes(rng, 50, 6.0), random_boxes(rng, 25, 60.0)])
    ours, ref = bev_iou(a, b), shapely_iou(a, b)
    assert ours.shape == (60, 75)
    assert (ref > 0).sum() > 1000 and (ref == 0).sum() > 1000  # a real mix of overlapping and apart
    assert np.abs(ours - ref).max() <= 1e-9
    np.testing.assert_allclose(bev_intersection_area(a, b), shapely_intersection(a, b), rtol=0, atol=1e-9)


def test_matches_shapely_on_grid_aligned_boxes():
    """Snapped centres, sizes and yaws: many shared, collinear and touching edges and corners."""
    rng = np.random.default_rng(7)
    n = 70
    boxes = np.zeros((n, 7))
    boxes[:, :2] = rng.integers(-6, 7, (n, 2)) * 0.5
    boxes[:, 3:5] = rng.integers(1, 5, (n, 2))
    boxes[:, 5] = 1.0
    boxes[:, 6] = rng.integers(-4, 5, n) * (np.pi / 2)
    boxes[: n // 4, 6] += np.pi / 4
    ours, ref = bev_iou(boxes, boxes), shapely_iou(boxes, boxes)
    assert (ref == 0).sum() > 100 and (ref > 0).sum() > 1000
    assert np.abs(ours - ref).max() <= 1e-9


def test_matches_shapely_on_nearly_parallel_boxes():
    """Yaws within 1e-9..1e-3 rad of each other and small offsets: near-singular edge crossings."""
    rng = np.random.default_rng(11)
    n = 60
    boxes = np.tile([0.0, 0.0, 0.0, 4.2, 1.8, 1.6, 0.4], (n, 1))
    boxes[:, 6] += rng.choice([0.0, 1.0, -1.0], n) * 10.0 ** rng.uniform(-9, -3, n)
    boxes[:, :2] += rng.choice([0.0, 1.0], (n, 1)) * rng.normal(0, 0.5, (n, 2))
    assert np.abs(bev_iou(boxes, boxes) - shapely_iou(boxes, boxes)).max() <= 1e-9


def test_large_coordinates_same_as_at_origin():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 30, 8.0), random_boxes(rng, 30, 8.0)
    far_a, far_b = a.copy(), b.copy()
    far_a[:, :2] += [1e4, -1e4]
    far_b[:, :2] += [1e4, -1e4]
    assert np.abs(bev_iou(far_a, far_b) - bev_iou(a, b)).max() <= 1e-9


def test_iou_3d_matches_shapely_area_times_height_overlap():
    rng = np.random.default_rng(5)
    a, b = random_boxes(rng, 40, 6.0), random_boxes(rng, 45, 6.0)
    area = shapely_intersection(a, b)
    top = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    bottom = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    inter = area * np.clip(top - bottom, 0, None)
    volume_a, volume_b = np.prod(a[:, 3:6], axis=1), np.prod(b[:, 3:6], axis=1)
    expected = inter / (volume_a[:, None] + volume_b[None, :] - inter)
    assert (expected > 0).sum() > 300
    assert np.abs(iou_3d(a, b) - expected).max() <= 1e-9


# ---------------------------------------------------------------------------------------------
# NMS


def reference_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    """Textbook greedy NMS: visit by descending score (stable), keep if no kept box overlaps too much."""
    overlap = bev_iou(boxes, boxes)
    keep: list[int] = []
    for i in sorted(range(len(scores)), key=lambda k: -scores[k]):
        if all(overlap[i, k] <= threshold for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.3, 0.5, 0.7, 1.0])
def test_nms_matches_reference(threshold):
    rng = np.random.default_rng(int(threshold * 10))
    boxes = random_boxes(rng, 120, 25.0)
    scores = np.round(rng.random(120), 1)  # many ties
    kept = nms_bev(boxes, scores, threshold)
    assert kept.dtype == np.int64
    assert kept.tolist() == reference_nms(boxes, scores, threshold)


def test_nms_hand_case_and_threshold_is_strict():
    boxes = np.vstack([box(), box(x=1.0), box(x=30.0)])  # boxes 0 and 1 have IoU exactly 1/3
    scores = np.array([0.9, 0.8, 0.95])
    assert nms_bev(boxes, scores, 0.3).tolist() == [2, 0]
    assert nms_bev(boxes, scores, 0.5).tolist() == [2, 0, 1]
    assert nms_bev(boxes, scores, 1 / 3).tolist() == [2, 0, 1]  # IoU == threshold is kept


def test_nms_ties_keep_earlier_index():
    boxes = np.vstack([box(x=5.0), box(), box(), box(x=5.0)])
    assert nms_bev(boxes, np.full(4, 0.5), 0.5).tolist() == [0, 1]
    assert nms_bev(boxes, np.array([0.5, 0.7, 0.7, 0.5]), 0.5).tolist() == [1, 0]


def test_nms_empty_and_bad_scores():
    kept = nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5)
    assert kept.shape == (0,) and kept.dtype == np.int64
    with pytest.raises(ValueError, match=r"^scores must have shape \(2,\).*got shape \(3,\)"):
        nms_bev(np.ones((2, 7)), np.ones(3), 0.5)


# ---------------------------------------------------------------------------------------------
# Properties

coordinate = st.floats(-6.0, 6.0)
size = st.floats(0.05, 10.0)
angle = st.floats(-2 * np.pi, 2 * np.pi)
box_rows = st.tuples(coordinate, coordinate, st.floats(-2.0, 2.0), size, size, st.floats(0.1, 3.0), angle)
box_sets = st.lists(box_rows, min_size=1, max_size=5).map(lambda rows: np.array(rows, dtype=np.float64))
property_settings = settings(max_examples=200, deadline=None)


@property_settings
@given(box_sets, box_sets)
def test_property_symmetric(a, b):
    np.testing.assert_allclose(bev_iou(a, b), bev_iou(b, a).T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(iou_3d(a, b), iou_3d(b, a).T, rtol=0, atol=1e-12)


def with_zero_lengths(boxes: np.ndarray) -> np.ndarray:
    """Zero the length of the boxes whose x <= 0 (about half of them)."""
    out = boxes.copy()
    out[out[:, 0] <= 0, 3] = 0.0
    return out


@property_settings
@given(box_sets, box_sets.map(with_zero_lengths))
def test_property_in_unit_interval(a, b):
    for values in (bev_iou(a, b), iou_3d(a, b)):
        assert np.isfinite(values).all()
        assert (values >= 0.0).all() and (values <= 1.0).all()
    area = bev_intersection_area(a, b)
    assert (area <= np.minimum.outer(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])).all()


@property_settings
@given(box_sets)
def test_property_self_iou_is_one(a):
    np.testing.assert_allclose(np.diag(bev_iou(a, a)), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.diag(iou_3d(a, a)), 1.0, rtol=0, atol=1e-12)


def rigid_motion(boxes: np.ndarray, angle: float, tx: float, ty: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = boxes.copy()
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + tx
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + ty
    out[:, 6] = boxes[:, 6] + angle
    return out


@property_settings
@given(box_sets, box_sets, angle, st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
def test_property_rigid_motion_invariant(a, b, phi, tx, ty):
    moved = bev_iou(rigid_motion(a, phi, tx, ty), rigid_motion(b, phi, tx, ty))
    np.testing.assert_allclose(moved, bev_iou(a, b), rtol=0, atol=1e-9)


@property_settings
@given(box_sets, box_sets, st.integers(-3, 3))
def test_property_yaw_plus_pi_is_same_rectangle(a, b, turns):
    flipped = a.copy()
    flipped[:, 6] += turns * np.pi
    np.testing.assert_allclose(bev_iou(flipped, b), bev_iou(a, b), rtol=0, atol=1e-9)
    np.testing.assert_allclose(iou_3d(flipped, b), iou_3d(a, b), rtol=0, atol=1e-9)
