"""Tests for hydra_env.world.lidar (ray casting) and hydra_env.world.domains (sensor registry)."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from hydra_env.world import lidar
from hydra_env.world.domains import DOMAINS, UnknownDomainError, domain_names, get_domain
from hydra_env.world.lidar import (
    DEFAULT_BOX_REFLECTIVITY,
    GROUND_ID,
    GROUND_REFLECTIVITY,
    INCIDENCE_FLOOR,
    LidarScan,
    LidarSpec,
    cast_scan,
)

# Five beams at -30, -20, -10, 0, +10 deg; one ray per degree; no noise.
CLEAN = LidarSpec("clean", channels=5, fov_up_deg=10.0, fov_down_deg=-30.0, azimuth_steps=360,
                  max_range=100.0)
SENSOR = np.array([0.0, 0.0, 1.0, 0.0])
# A 2 m deep, 4 m wide, 4 m tall box whose front face is at x = 9 m.
WALL = np.array([[10.0, 0.0, 2.0, 2.0, 4.0, 4.0, 0.0]])


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def returns_from(scan: LidarScan, box_id: int) -> int:
    """Number of returns of ``scan`` that hit box ``box_id``."""
    return int(np.count_nonzero(scan.hit_ids == box_id))


def ranges(scan: LidarScan) -> np.ndarray:
    return np.linalg.norm(scan.points[:, :3].astype(np.float64), axis=1)


def azimuth_deg(scan: LidarScan) -> np.ndarray:
    return np.degrees(np.arctan2(scan.points[:, 1], scan.points[:, 0]))


# --------------------------------------------------------------------------------------------------
# Independent brute-force reference: every ray against every box, own slab arithmetic.


def brute_force(spec: LidarSpec, pose, boxes, ids, exclude=(), offset: float = 0.0):
    """Nearest hit per ray over all boxes and the ground; returns (xyz (N,3), ids (N,)) by ray."""
    x, y, z, yaw = (float(v) for v in pose)
    elev = spec.elevations()
    az = spec.azimuths(offset)
    e, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    best_id = np.full(len(d), GROUND_ID, dtype=np.int64)
    for box, bid in zip(np.asarray(boxes, float), ids):
        if bid in set(int(v) for v in exclude):
            continue
        rel_yaw = box[6] - yaw
        # Box centre in the sensor frame, then sensor origin and rays in the box frame.
        cw, sw = math.cos(yaw), math.sin(yaw)
        c_s = np.array([cw * (box[0] - x) + sw * (box[1] - y), -sw * (box[0] - x) + cw * (box[1] - y),
                        box[2] - z])
        rot = np.array([[math.cos(rel_yaw), -math.sin(rel_yaw), 0.0],
                        [math.sin(rel_yaw), math.cos(rel_yaw), 0.0], [0.0, 0.0, 1.0]])
        o = rot.T @ (-c_s)
        dl = d @ rot  # rows: rot.T @ d
        half = box[3:6] / 2.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / dl
            t2 = (half - o) / dl
        tn = np.max(np.minimum(t1, t2), axis=1)
        tf = np.min(np.maximum(t1, t2), axis=1)
        better = (tn <= tf) & (tn > 1e-6) & (tn < best)
        best[better] = tn[better]
        best_id[better] = bid
    with np.errstate(divide="ignore"):
        tg = np.where(d[:, 2] < 0, -z / d[:, 2], np.inf)
    ground = tg < best
    best[ground] = tg[ground]
    best_id[ground] = GROUND_ID
    keep = (best >= spec.min_range) & (best <= spec.max_range)
    return d[keep] * best[keep, None], best_id[keep]


def random_scene(seed: int, m: int = 30, pose=(0.0, 0.0, 1.8, 0.0)):
    """Boxes all around the sensor at ``pose`` (behind it, across its +-pi azimuth seam, right next
    to it, and one gantry over it)."""
    g = np.random.default_rng(seed)
    r = np.concatenate([g.uniform(0.5, 4.0, m // 3), g.uniform(3.0, 70.0, m - m // 3)])
    ang = g.uniform(-math.pi, math.pi, m)
    ang[:4] = [math.pi - 0.01, -math.pi + 0.02, math.pi, 0.5 * math.pi]  # the seam, and beside
    boxes = np.zeros((m, 7))
    boxes[:, 0], boxes[:, 1] = r * np.cos(ang), r * np.sin(ang)
    boxes[:, 3] = g.uniform(0.3, 12.0, m)
    boxes[:, 4] = g.uniform(0.2, 3.0, m)
    boxes[:, 5] = g.uniform(0.5, 4.0, m)
    boxes[:, 2] = boxes[:, 5] / 2 + g.choice([0.0, 0.0, 0.0, 2.5], m)  # some float (signs, gantries)
    boxes[:, 6] = g.uniform(-4.0, 4.0, m)
    # A gantry over the sensor (footprint contains it, bottom above the sensor).
    boxes[4] = [0.3, 0.2, 3.5, 1.0, 8.0, 0.6, 0.4]
    # Boxes straddling the +-pi seam, one near (on the ground) and one farther.
    boxes[0] = [-2.6, 0.05, 0.8, 0.6, 1.2, 1.6, 0.1]
    boxes[1] = [-9.0, -0.3, 1.0, 2.0, 4.0, 2.0, -0.2]
    # From sensor-relative to world coordinates.
    x0, y0, _, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    boxes[:, 0], boxes[:, 1] = x0 + c * boxes[:, 0] - s * boxes[:, 1], y0 + s * boxes[:, 0] + c * boxes[:, 1]
    boxes[:, 6] += yaw
    ids = g.permutation(1000)[:m]
    return boxes, ids


# --------------------------------------------------------------------------------------------------
# Hand-computed geometry


def test_single_box_ahead_ranges_and_ids():
    scan = cast_scan(CLEAN, SENSOR, WALL, np.array([7]), rng())
    box = scan.hit_ids == 7
    # Beams 0 and +10 deg see the front face over azimuths -12..12 deg (atan(2/9) = 12.5 deg);
    # beam -10 deg reaches the ground at 1/tan(10 deg) = 5.67 m, before the box.
    assert box.sum() == 2 * 25
    az = azimuth_deg(scan)[box]
    assert np.all(np.abs(az) <= 12.0 + 1e-6)
    np.testing.assert_allclose(scan.points[box, 0], 9.0, atol=1e-5)
    elev = np.degrees(np.arcsin(scan.points[box, 2] / ranges(scan)[box]))
    np.testing.assert_allclose(np.sort(np.unique(np.round(elev, 4))), [0.0, 10.0], atol=1e-4)
    ahead = box & (np.abs(scan.points[:, 1]) < 1e-6)
    np.testing.assert_allclose(np.sort(ranges(scan)[ahead]), [9.0, 9.0 / math.cos(math.radians(10))],
                               rtol=1e-6)
    assert scan.points.dtype == np.float32 and scan.hit_ids.dtype == np.int64
    assert scan.points.shape == (scan.num_points, 4)


def test_ground_returns_hand_computed():
    h = 1.0
    scan = cast_scan(CLEAN, SENSOR, WALL, np.array([7]), rng())
    ground = scan.hit_ids == GROUND_ID
    assert ground.sum() == 3 * 360  # the three downward beams, all the way round
    np.testing.assert_allclose(scan.points[ground, 2], -h, atol=1e-6)
    expected = sorted(h / math.sin(math.radians(e)) for e in (30, 20, 10))
    got = np.unique(np.round(ranges(scan)[ground], 5))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # Sensor higher: ranges scale with the height.
    scan2 = cast_scan(CLEAN, [0, 0, 2.5, 0], np.zeros((0, 7)), np.zeros(0, np.int64), rng())
    np.testing.assert_allclose(scan2.points[:, 2], -2.5, atol=1e-6)
    np.testing.assert_allclose(np.unique(np.round(ranges(scan2), 4)),
                               sorted(2.5 / math.sin(math.radians(e)) for e in (30, 20, 10)), rtol=1e-5)


def test_intensity_model_hand_computed():
    refl = np.array([0.8])
    scan = cast_scan(CLEAN, SENSOR, WALL, np.array([7]), rng(), reflectivity=refl)
    falloff = CLEAN.intensity_falloff_m
    ahead = (scan.hit_ids == 7) & (np.abs(scan.points[:, 1]) < 1e-6) & (np.abs(scan.points[:, 2]) < 1e-6)
    assert ahead.sum() == 1  # normal incidence: |cos| = 1
    np.testing.assert_allclose(scan.points[ahead, 3], 0.8 * math.exp(-9.0 / falloff), rtol=1e-6)
    steep = (scan.hit_ids == GROUND_ID) & (np.abs(ranges(scan) - 2.0) < 1e-4)  # -30 deg: cos = 0.5
    want = GROUND_REFLECTIVITY * (INCIDENCE_FLOOR + (1 - INCIDENCE_FLOOR) * 0.5) * math.exp(-2.0 / falloff)
    np.testing.assert_allclose(scan.points[steep, 3], want, rtol=1e-5)
    default = cast_scan(CLEAN, SENSOR, WALL, np.array([7]), rng())
    np.testing.assert_allclose(default.points[default.hit_ids == 7, 3] / DEFAULT_BOX_REFLECTIVITY,
                               scan.points[scan.hit_ids == 7, 3] / 0.8, rtol=1e-5)
    noisy = cast_scan(LidarSpec("n", 5, 10, -30, 360, 100, intensity_noise_std=0.5, intensity_gain=2.0),
                      SENSOR, WALL, np.array([7]), rng())
    assert noisy.points[:, 3].min() >= 0.0 and noisy.points[:, 3].max() <= 1.0


def test_occlusion_by_nearer_box():
    big = np.array([10.0, 0.0, 2.0, 1.0, 6.0, 4.0, 0.0])
    small = np.array([20.0, 0.0, 1.0, 1.0, 2.0, 2.0, 0.0])
    alone = cast_scan(CLEAN, SENSOR, small[None], np.array([2]), rng())
    assert returns_from(alone, 2) > 0
    both = cast_scan(CLEAN, SENSOR, np.stack([big, small]), np.array([1, 2]), rng())
    assert returns_from(both, 2) == 0
    assert returns_from(both, 1) > 0
    # Partial occlusion: a narrow pole in front hides only some of the wall's columns.
    pole = np.array([5.0, 0.0, 2.0, 0.2, 0.2, 4.0, 0.0])
    part = cast_scan(CLEAN, SENSOR, np.stack([pole, WALL[0]]), np.array([3, 7]), rng())
    n_wall = returns_from(part, 7)
    assert 0 < n_wall < 50 and returns_from(part, 3) > 0


def test_exclude_ids_own_vehicle():
    own = np.array([0.0, 0.0, 0.75, 4.5, 2.0, 1.5, 0.0])  # roof at 1.5 m, sensor at 1.8 m above it
    world = np.stack([own, WALL[0]])
    ids = np.array([0, 7])
    pose = [0.0, 0.0, 1.8, 0.0]
    seen = cast_scan(CLEAN, pose, world, ids, rng())
    assert returns_from(seen, 0) > 0  # the roof blocks the steep beams
    scan = cast_scan(CLEAN, pose, world, ids, rng(), exclude_ids=[0])
    assert returns_from(scan, 0) == 0
    assert returns_from(scan, 7) > 0
    np.testing.assert_allclose(scan.points[scan.hit_ids == GROUND_ID, 2], -1.8, atol=1e-6)
    nothing_own = cast_scan(CLEAN, pose, WALL, np.array([7]), rng())
    assert np.array_equal(scan.points, nothing_own.points)
    assert np.array_equal(scan.hit_ids, nothing_own.hit_ids)


def test_sensor_inside_a_box_sees_the_world_anyway():
    enclosing = np.array([0.2, -0.1, 1.2, 4.5, 2.0, 2.4, 0.3])  # contains the sensor at 1.8 m
    pose = [0.0, 0.0, 1.8, 0.0]
    with_box = cast_scan(CLEAN, pose, np.stack([enclosing, WALL[0]]), np.array([0, 7]), rng())
    without = cast_scan(CLEAN, pose, WALL, np.array([7]), rng())
    assert returns_from(with_box, 0) == 0
    assert np.array_equal(with_box.points, without.points)
    assert np.array_equal(with_box.hit_ids, without.hit_ids)


def test_range_cut():
    spec = LidarSpec("cut", 5, 10.0, -30.0, 360, max_range=8.0, min_range=3.0)
    scan = cast_scan(spec, SENSOR, WALL, np.array([7]), rng())
    assert returns_from(scan, 7) == 0  # the face is 9 m away
    r = ranges(scan)
    assert np.all((r >= 3.0) & (r <= 8.0))
    # Only the -10 deg ring (5.76 m) survives; -30 (2 m) and -20 (2.92 m) are too close.
    np.testing.assert_allclose(r, 1.0 / math.sin(math.radians(10)), rtol=1e-5)
    assert scan.num_points == 360


def test_dropout_fraction_and_range_noise_statistics():
    base = LidarSpec("b", 32, 10.0, -30.0, 1024, 100.0)
    scene = cast_scan(base, [0, 0, 1.8, 0], np.zeros((0, 7)), np.zeros(0, np.int64), rng())
    drop = LidarSpec("d", 32, 10.0, -30.0, 1024, 100.0, dropout=0.3)
    kept = [cast_scan(drop, [0, 0, 1.8, 0], np.zeros((0, 7)), np.zeros(0, np.int64), rng(s)).num_points
            for s in range(3)]
    frac = 1.0 - np.mean(kept) / scene.num_points
    assert abs(frac - 0.3) < 0.01
    noisy = LidarSpec("r", 32, 10.0, -30.0, 1024, 100.0, range_noise_std=0.05)
    scan = cast_scan(noisy, [0, 0, 1.8, 0], np.zeros((0, 7)), np.zeros(0, np.int64), rng(4))
    err = ranges(scan) - ranges(scene)  # no dropout: same rays, same order
    assert abs(err.mean()) < 0.003 and abs(err.std() - 0.05) < 0.003
    # Noise is along the ray: directions are unchanged.
    u0 = scene.points[:, :3] / ranges(scene)[:, None]
    u1 = scan.points[:, :3] / ranges(scan)[:, None]
    np.testing.assert_allclose(u0, u1, atol=1e-5)


def test_determinism_same_seed_identical_different_seed_differs():
    boxes, ids = random_scene(3)
    spec = get_domain("d2")  # dropout, range and intensity noise, and azimuth jitter
    a = cast_scan(spec, [1.0, 2.0, 1.8, 0.4], boxes, ids, rng(11))
    b = cast_scan(spec, [1.0, 2.0, 1.8, 0.4], boxes, ids, rng(11))
    assert a.points.tobytes() == b.points.tobytes()
    assert a.hit_ids.tobytes() == b.hit_ids.tobytes()
    c = cast_scan(spec, [1.0, 2.0, 1.8, 0.4], boxes, ids, rng(12))
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    # Noise-free specs draw nothing and need no particular generator state.
    g = rng(5)
    state = g.bit_generator.state
    cast_scan(CLEAN, SENSOR, WALL, np.array([7]), g)
    assert g.bit_generator.state == state


# --------------------------------------------------------------------------------------------------
# Culling is exact


@pytest.mark.parametrize("seed", range(4))
def test_culled_equals_brute_force(seed):
    spec = LidarSpec("t", 16, 12.0, -28.0, 400, max_range=60.0, min_range=0.3)
    g = np.random.default_rng(100 + seed)
    pose = [g.uniform(-3, 3), g.uniform(-3, 3), g.uniform(1.2, 2.5), g.uniform(-math.pi, math.pi)]
    boxes, ids = random_scene(seed, pose=pose)
    scan = cast_scan(spec, pose, boxes, ids, rng(), exclude_ids=[ids[7]])
    xyz, ref_ids = brute_force(spec, pose, boxes, ids, exclude=[ids[7]])
    assert np.array_equal(scan.hit_ids, ref_ids)
    np.testing.assert_allclose(scan.points[:, :3], xyz, atol=2e-5, rtol=1e-6)
    # The library's own exhaustive path agrees bit for bit.
    full = cast_scan(spec, pose, boxes, ids, rng(), exclude_ids=[ids[7]], cull=False)
    assert np.array_equal(scan.points, full.points) and np.array_equal(scan.hit_ids, full.hit_ids)
    # The scene really exercises the culling: many boxes hit, behind the sensor too.
    is_box = scan.hit_ids != GROUND_ID
    assert len(set(scan.hit_ids[is_box].tolist())) >= 6
    assert np.any(is_box & (scan.points[:, 0] < 0))


def test_culled_equals_brute_force_dense_floating_boxes_at_the_range_limit():
    """Many small boxes at all heights (culling windows' lower and upper elevation edges matter)
    and at distances around max_range (the range cull must be exact)."""
    g = np.random.default_rng(42)
    m = 150
    r = np.sqrt(g.uniform(0.5**2, 34.0**2, m))
    ang = g.uniform(-math.pi, math.pi, m)
    boxes = np.stack([r * np.cos(ang), r * np.sin(ang), g.uniform(0.0, 7.0, m), g.uniform(0.2, 2.5, m),
                      g.uniform(0.2, 2.5, m), g.uniform(0.2, 2.0, m), g.uniform(-4, 4, m)], 1)
    boxes[:, 2] = np.maximum(boxes[:, 2], boxes[:, 5] / 2)
    spec = LidarSpec("dense", 32, 25.0, -30.0, 512, max_range=30.0, min_range=0.2)
    pose = [0.0, 0.0, 2.0, 0.3]
    ids = np.arange(m)
    scan = cast_scan(spec, pose, boxes, ids, rng())
    xyz, ref_ids = brute_force(spec, pose, boxes, ids)
    assert np.array_equal(scan.hit_ids, ref_ids)
    np.testing.assert_allclose(scan.points[:, :3], xyz, atol=2e-5, rtol=1e-6)
    assert len(set(scan.hit_ids.tolist())) > 60


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_box_across_the_azimuth_seam(yaw):
    """A box straight behind the sensor spans azimuths on both sides of +-pi (column 0 is ahead,
    the seam is behind); another one sits just beside the sensor, whose footprint nearly touches it."""
    spec = LidarSpec("s", 8, 5.0, -25.0, 720, max_range=50.0)
    c, s = math.cos(yaw), math.sin(yaw)
    rel = np.array([[-6.0, 0.1, 1.0, 1.0, 3.0, 2.0, 0.2], [0.3, 1.2, 1.0, 3.0, 2.0, 2.0, 0.0]])
    boxes = rel.copy()
    boxes[:, 0], boxes[:, 1] = c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]
    boxes[:, 6] += yaw
    pose = [0.0, 0.0, 1.5, yaw]
    scan = cast_scan(spec, pose, boxes, np.array([1, 2]), rng())
    az = azimuth_deg(scan)
    behind = scan.hit_ids == 1
    assert np.any(behind & (az > 170)) and np.any(behind & (az < -170))
    assert returns_from(scan, 2) > 0
    xyz, ref_ids = brute_force(spec, pose, boxes, np.array([1, 2]))
    assert np.array_equal(scan.hit_ids, ref_ids)
    np.testing.assert_allclose(scan.points[:, :3], xyz, atol=2e-5, rtol=1e-6)


def test_culled_equals_brute_force_with_azimuth_jitter():
    spec = LidarSpec("j", 8, 5.0, -25.0, 180, max_range=50.0, azimuth_jitter=True)
    boxes, ids = random_scene(9, pose=[0.5, -0.5, 1.7, 2.0])
    scan = cast_scan(spec, [0.5, -0.5, 1.7, 2.0], boxes, ids, rng(21))
    offset = rng(21).uniform(0.0, spec.azimuth_step)  # the single draw cast_scan makes
    assert 0.0 < offset < spec.azimuth_step
    xyz, ref_ids = brute_force(spec, [0.5, -0.5, 1.7, 2.0], boxes, ids, offset=offset)
    assert np.array_equal(scan.hit_ids, ref_ids)
    np.testing.assert_allclose(scan.points[:, :3], xyz, atol=2e-5, rtol=1e-6)


def test_culled_equals_exhaustive_on_default_domain():
    boxes, ids = random_scene(5, m=60)
    spec = get_domain("d0")
    a = cast_scan(spec, [0, 0, 1.8, 0.7], boxes, ids, rng(1))
    b = cast_scan(spec, [0, 0, 1.8, 0.7], boxes, ids, rng(1), cull=False)
    assert a.points.tobytes() == b.points.tobytes() and np.array_equal(a.hit_ids, b.hit_ids)


def test_block_size_does_not_change_the_result(monkeypatch):
    """Pairs are processed in blocks of whole rows; tiny blocks (many block edges) agree exactly."""
    boxes, ids = random_scene(6, m=40)
    spec = get_domain("d1")
    ref = cast_scan(spec, [0, 0, 1.8, -0.3], boxes, ids, rng(2))
    monkeypatch.setattr(lidar, "_PAIR_CHUNK", 777)
    small = cast_scan(spec, [0, 0, 1.8, -0.3], boxes, ids, rng(2))
    assert small.points.tobytes() == ref.points.tobytes()
    assert np.array_equal(small.hit_ids, ref.hit_ids)


def test_scratch_buffers_do_not_leak_into_results_or_threads():
    boxes, ids = random_scene(7)
    spec = get_domain("d0")
    first = cast_scan(spec, [0, 0, 1.8, 0], boxes, ids, rng(1))
    kept = (first.points.copy(), first.hit_ids.copy())
    cast_scan(get_domain("d1"), [3, 1, 1.5, 1], boxes[::-1], ids[::-1], rng(2))  # reuses buffers
    assert np.array_equal(first.points, kept[0]) and np.array_equal(first.hit_ids, kept[1])
    poses = [[0, 0, 1.8, 0.1 * k] for k in range(6)]
    serial = [cast_scan(spec, p, boxes, ids, rng(k)) for k, p in enumerate(poses)]
    with ThreadPoolExecutor(max_workers=3) as pool:
        parallel = list(pool.map(lambda kp: cast_scan(spec, kp[1], boxes, ids, rng(kp[0])), enumerate(poses)))
    for a, b in zip(serial, parallel):
        assert a.points.tobytes() == b.points.tobytes() and np.array_equal(a.hit_ids, b.hit_ids)


# --------------------------------------------------------------------------------------------------
# Frames


def test_points_are_in_the_sensor_frame():
    spec = LidarSpec("r", 5, 10.0, -30.0, 360, 100.0)  # 360 columns: a 90 deg turn maps rays onto rays
    boxes = np.stack([WALL[0], [-4.0, 6.0, 1.0, 3.0, 1.5, 2.0, 0.3]])
    ids = np.array([7, 8])
    a = cast_scan(spec, SENSOR, boxes, ids, rng())
    b = cast_scan(spec, [0.0, 0.0, 1.0, math.pi / 2], boxes, ids, rng())
    # The box straight ahead of the unrotated sensor is on the rotated sensor's right (-y).
    assert np.all(a.points[a.hit_ids == 7, 0] > 8.9)
    assert np.all(b.points[b.hit_ids == 7, 1] < -8.9)
    assert a.num_points == b.num_points
    rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # R(-90 deg)
    a_rot = np.c_[a.points[:, :2] @ rot.T, a.points[:, 2]]
    dist, idx = cKDTree(a_rot).query(b.points[:, :3])
    assert dist.max() < 1e-4
    assert np.array_equal(a.hit_ids[idx], b.hit_ids)


_SCENE_BOXES, _SCENE_IDS = random_scene(17, m=20)
_INV_SPEC = LidarSpec("inv", 8, 10.0, -30.0, 256, max_range=60.0, min_range=0.5)


@settings(max_examples=8, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), tx=st.floats(-100.0, 100.0), ty=st.floats(-100.0, 100.0))
def test_rigid_motion_leaves_sensor_frame_points_unchanged(theta, tx, ty):
    pose = np.array([0.7, -0.4, 1.8, 0.25])
    c, s = math.cos(theta), math.sin(theta)

    def move_xy(xy):
        return np.stack([c * xy[..., 0] - s * xy[..., 1] + tx, s * xy[..., 0] + c * xy[..., 1] + ty], -1)

    boxes = _SCENE_BOXES.copy()
    boxes[:, :2] = move_xy(_SCENE_BOXES[:, :2])
    boxes[:, 6] += theta
    moved_pose = np.r_[move_xy(pose[:2]), pose[2], pose[3] + theta]
    a = cast_scan(_INV_SPEC, pose, _SCENE_BOXES, _SCENE_IDS, rng())
    b = cast_scan(_INV_SPEC, moved_pose, boxes, _SCENE_IDS, rng())
    assert np.array_equal(a.hit_ids, b.hit_ids)
    np.testing.assert_allclose(a.points, b.points, atol=1e-4)


# --------------------------------------------------------------------------------------------------
# API details


def test_spec_angles():
    np.testing.assert_allclose(np.degrees(CLEAN.elevations()), [-30, -20, -10, 0, 10], atol=1e-12)
    az = CLEAN.azimuths()
    assert az.shape == (360,) and az[0] == 0.0 and az[-1] < 2 * math.pi
    np.testing.assert_allclose(np.diff(az), math.radians(1.0))
    one = LidarSpec("one", 1, 0.0, 0.0, 8, 10.0)
    np.testing.assert_allclose(one.elevations(), [0.0])


@pytest.mark.parametrize(
    "field, value",
    [("channels", 0), ("channels", 2.5), ("azimuth_steps", 0), ("fov_up_deg", 95.0),
     ("fov_down_deg", 20.0), ("max_range", -1.0), ("max_range", float("inf")), ("min_range", 200.0),
     ("min_range", -0.1), ("range_noise_std", -0.01), ("dropout", 1.0), ("dropout", -0.1),
     ("intensity_noise_std", -1.0), ("intensity_gain", 0.0), ("intensity_falloff_m", 0.0),
     ("azimuth_jitter", "yes")],
)
def test_spec_validation_names_field_and_value(field, value):
    kwargs = dict(name="bad", channels=32, fov_up_deg=10.0, fov_down_deg=-30.0, azimuth_steps=1024,
                  max_range=100.0)
    kwargs[field] = value
    with pytest.raises(ValueError) as err:
        LidarSpec(**kwargs)
    msg = str(err.value)
    assert "'bad'" in msg and (field in msg or "fov_" in msg) and repr(value) in msg


def test_spec_validation_name_and_cast_inputs():
    with pytest.raises(ValueError, match="name"):
        LidarSpec("", 32, 10.0, -30.0, 1024, 100.0)
    with pytest.raises(ValueError, match="sensor_pose"):
        cast_scan(CLEAN, [0, 0, -1.0, 0], WALL, [7], rng())
    with pytest.raises(ValueError, match="boxes"):
        cast_scan(CLEAN, SENSOR, np.zeros((2, 6)), [1, 2], rng())
    with pytest.raises(ValueError, match="box_ids"):
        cast_scan(CLEAN, SENSOR, WALL, [-1], rng())
    with pytest.raises(ValueError, match="reflectivity"):
        cast_scan(CLEAN, SENSOR, WALL, [7], rng(), reflectivity=np.array([1.5]))


def test_domains_registry():
    assert set(DOMAINS) >= {"d0", "d1", "d2"} and domain_names() == tuple(sorted(DOMAINS))
    for name, spec in DOMAINS.items():
        assert isinstance(spec, LidarSpec) and spec.name == name and get_domain(name) is spec
    d0, d1, d2 = (get_domain(n) for n in ("d0", "d1", "d2"))
    assert (d0.channels, d0.fov_up_deg, d0.fov_down_deg, d0.azimuth_steps) == (32, 10.0, -30.0, 1024)
    assert (d1.channels, d1.fov_up_deg, d1.fov_down_deg) == (64, 2.0, -24.9)
    assert d2.channels == 16 and d2.dropout > d0.dropout
    assert 90.0 <= d0.max_range <= 110.0
    with pytest.raises(KeyError) as err:
        get_domain("d9")
    assert "d0" in str(err.value) and "d1" in str(err.value) and "d2" in str(err.value)
    with pytest.raises(ValueError):
        get_domain("carla")
    with pytest.raises(UnknownDomainError):
        get_domain(None)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        DOMAINS["d3"] = d0  # type: ignore[index]
    # Domains produce clearly different clouds of the same world.
    boxes, ids = random_scene(1)
    n = [cast_scan(get_domain(k), [0, 0, 1.8, 0], boxes, ids, rng()).num_points for k in ("d0", "d1", "d2")]
    assert n[1] > n[0] > n[2]
