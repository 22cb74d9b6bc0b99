"""``EnvConfig.pose_check``'s match gate (issue 31): a collaborator is re-posed only where its boxes
fit the ego's better than at its report (:func:`hydra_env.collab.alignment.matched_boxes`,
:func:`hydra_env.env.suspicion.repose`), on hand-built scenes."""

from __future__ import annotations

import numpy as np

from hydra_env.collab.alignment import AGPGOConfig, matched_boxes
from hydra_env.core.detections import Detections
from hydra_env.env.suspicion import POSE_CHECK, repose
from hydra_env.geometry.transforms import se2_inverse, transform_boxes

# Eight cars of distinct spacing around the ego (ego frame): no shift maps the scene onto itself.
CENTRES = np.array([[8.0, 3.0], [15.0, -4.0], [-9.0, 6.5], [22.0, 9.0], [-17.0, -8.0], [4.0, -14.0],
                    [-3.0, 19.0], [30.0, -12.0]])


def _cars(centres: np.ndarray, yaw: float = 0.3, score: float = 0.9) -> Detections:
    boxes = np.zeros((len(centres), 7))
    boxes[:, :2] = centres
    boxes[:, 3:6] = (4.5, 1.9, 1.6)
    boxes[:, 6] = yaw
    return Detections(boxes, np.full(len(centres), score), np.zeros(len(centres), dtype=np.int64))


ANCHORS = _cars(CENTRES)
TRUE_POSE = np.array([10.0, -5.0, 0.4])  # the collaborator in the ego frame


def _seen_from(pose: np.ndarray) -> Detections:
    """The anchors as the collaborator at ``pose`` sees them (its frame)."""
    return Detections(transform_boxes(ANCHORS.boxes, se2_inverse(pose)), ANCHORS.scores, ANCHORS.labels)


def test_matched_boxes_counts_one_to_one_pairs_within_the_tight_gate() -> None:
    own = _seen_from(TRUE_POSE)
    assert matched_boxes(ANCHORS, own, TRUE_POSE) == 8
    off = TRUE_POSE + np.array([0.8, 0.0, 0.0])  # within the default 1 m re-match gate
    assert matched_boxes(ANCHORS, own, off) == 8
    assert matched_boxes(ANCHORS, own, TRUE_POSE + np.array([1.2, 0.0, 0.0])) == 0
    assert matched_boxes(ANCHORS, own, TRUE_POSE + np.array([1.2, 0.0, 0.0]), POSE_CHECK) == 8  # 1.5 m gate
    low = Detections(own.boxes, np.full(8, 0.1), own.labels)  # below min_score 0.2: not used
    assert matched_boxes(ANCHORS, low, TRUE_POSE) == 0
    other = Detections(own.boxes, own.scores, np.ones(8, dtype=np.int64))  # another class: no pair
    assert matched_boxes(ANCHORS, other, TRUE_POSE) == 0
    duplicated = Detections(np.concatenate([own.boxes, own.boxes[:1]]), np.full(9, 0.9), np.zeros(9, dtype=np.int64))
    assert matched_boxes(ANCHORS, duplicated, TRUE_POSE, AGPGOConfig()) == 8  # one-to-one


def test_a_liar_is_reposed_where_its_boxes_say() -> None:
    own = _seen_from(TRUE_POSE)
    lie = TRUE_POSE + np.array([2.0, 2.0, np.deg2rad(5.0)])  # the issue-31 pose liar
    assert matched_boxes(ANCHORS, own, lie, POSE_CHECK) < 8
    pose = repose(ANCHORS, own, lie, 1.5)
    assert pose is not None and np.hypot(*(pose[:2] - TRUE_POSE[:2])) < 0.05 and abs(pose[2] - TRUE_POSE[2]) < 1e-3


def test_an_honest_report_is_kept() -> None:
    own = _seen_from(TRUE_POSE)
    assert repose(ANCHORS, own, TRUE_POSE, 1.5) is None  # nothing to move
    noisy = TRUE_POSE + np.array([0.3, -0.2, 0.005])
    assert repose(ANCHORS, own, noisy, 1.5) is None  # moved by less than the limit


def test_a_fit_that_explains_no_more_boxes_is_refused(monkeypatch) -> None:  # noqa: ANN001
    """The gate alone: an agent sees two cars, and a copy of the pair lies 2.5 m away among the anchors.
    A fit onto the copy moves the report past the limit but pairs no more boxes, so the report is
    kept; a fit from a lie onto the true pair pairs more, so it is taken."""
    import hydra_env.env.suspicion as suspicion

    pair = np.array([[8.0, 3.0], [15.0, -4.0]])
    anchors = _cars(np.concatenate([pair, pair + np.array([2.5, 0.0])]))
    own = Detections(transform_boxes(_cars(pair).boxes, se2_inverse(TRUE_POSE)), np.full(2, 0.9),
                     np.zeros(2, dtype=np.int64))
    copy = TRUE_POSE + np.array([2.5, 0.0, 0.0])
    assert matched_boxes(anchors, own, TRUE_POSE, POSE_CHECK) == matched_boxes(anchors, own, copy, POSE_CHECK) == 2
    monkeypatch.setattr(suspicion, "checked_pose", lambda a, o, r: (copy, 2.5, 0.0))
    assert repose(anchors, own, TRUE_POSE, 1.5) is None  # honest: the wrong anchors explain no more
    lie = TRUE_POSE + np.array([-2.5, 3.0, 0.0])  # matches neither pair
    monkeypatch.setattr(suspicion, "checked_pose", lambda a, o, r: (TRUE_POSE, 3.9, 0.0))
    assert np.array_equal(repose(anchors, own, lie, 1.5), TRUE_POSE)
