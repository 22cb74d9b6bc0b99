"""Ray-casting shapes: two-box vehicles and trucks inside their GT box, front and back distinct."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_env.geometry import bev_intersection_area, box_corners_bev
from hydra_env.world.shapes import object_parts


def test_parts_hand_values():
    boxes = np.array([
        [0.0, 0.0, 0.75, 4.0, 2.0, 1.5, 0.0],   # car heading +x
        [10.0, 0.0, 1.5, 10.0, 2.5, 3.0, 0.0],  # truck heading +x
        [0.0, 5.0, 0.9, 0.6, 0.6, 1.8, 0.0],    # pedestrian
        [0.0, 9.0, 2.0, 9.0, 1.0, 4.0, 0.3],    # clutter
    ])
    parts, owner = object_parts(boxes, np.array([0, 2, 1, -1]))
    np.testing.assert_array_equal(np.sort(owner), [0, 0, 1, 1, 2, 3])
    body, cabin = parts[owner == 0]
    np.testing.assert_allclose(body, [0, 0, 0.45, 4.0, 2.0, 0.9, 0.0])
    np.testing.assert_allclose(cabin, [-0.48, 0, 1.2, 2.0, 1.8, 0.6, 0.0])  # set back: the bonnet is in front
    cab, cargo = parts[owner == 1]
    np.testing.assert_allclose(cab, [13.85, 0, 1.2, 2.3, 2.5, 2.4, 0.0])
    np.testing.assert_allclose(cargo, [8.75, 0, 1.5, 7.5, 2.5, 3.0, 0.0])
    np.testing.assert_allclose(parts[owner == 2][0], boxes[2])


@settings(max_examples=100, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4), st.sampled_from([0, 2]),
       st.floats(3.5, 12.0), st.floats(1.6, 2.6), st.floats(1.4, 3.8))
def test_parts_stay_inside_their_box(x, y, yaw, label, l, w, h):
    box = np.array([[x, y, h / 2, l, w, h, yaw]])
    parts, _ = object_parts(box, np.array([label]))
    area = bev_intersection_area(parts, box)[:, 0]
    np.testing.assert_allclose(area, parts[:, 3] * parts[:, 4], rtol=1e-6)  # footprint inside
    assert np.all(parts[:, 2] - parts[:, 5] / 2 >= -1e-9) and np.all(parts[:, 2] + parts[:, 5] / 2 <= h + 1e-9)
    # rotating by pi changes the shape (front != back): the parts' centres move
    flipped, _ = object_parts(box + np.array([0, 0, 0, 0, 0, 0, np.pi]), np.array([label]))
    assert np.abs(np.sort(flipped[:, 0]) - np.sort(parts[:, 0])).max() + \
        np.abs(np.sort(flipped[:, 1]) - np.sort(parts[:, 1])).max() > 0.1
    assert box_corners_bev(parts).shape == (2, 4, 2)
