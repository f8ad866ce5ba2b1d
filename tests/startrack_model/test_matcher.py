"""ClipMatcher: hand-built costs with a known optimum, L1 in metres, track queries keep their instance,
a vanished instance gives its track a "no object" target."""

import math

import numpy as np

from startrack_model.clip_dataset import FrameTargets
from startrack_model.matcher import NO_OBJECT, HungarianMatcher, assign_targets, focal_cost


def code(cx, cy=0.0, label_size=(1.0, 1.0, 1.0)):
    """Box code with centre (cx, cy, 0), given sizes, yaw 0, no velocity."""
    return [cx, cy, 0.0, *np.log(label_size), 0.0, 1.0, 0.0, 0.0]


def targets(xs, instances, labels=None):
    return FrameTargets(np.array([code(x) for x in xs], np.float32),
                        np.array(labels if labels is not None else [0] * len(xs), np.int64), tuple(instances))


def test_focal_cost_by_hand():
    p = 0.8
    logit = math.log(p / (1 - p))
    expected = -math.log(p) * 0.25 * (1 - p) ** 2 + math.log(1 - p) * 0.75 * p ** 2
    np.testing.assert_allclose(focal_cost(np.array([[logit, 0.0]]), np.array([0, 1, 0])),
                               [[expected, -0.125 * math.log(2), expected]], rtol=1e-9)


def test_optimal_assignment_where_greedy_is_wrong():
    # Objects A at x = 0 and B at x = 3 m; queries at x = 1, -2, 20 with identical logits (p = 0.5), so the
    # L1 term alone differs: 0.25 * |dx| metres. Greedy takes q0-A (1 m) and leaves q1-B (5 m): 6 m in all;
    # the optimum is q1-A (2 m) + q0-B (2 m) = 4 m.
    m = HungarianMatcher()
    logits = np.zeros((3, 7))
    boxes = np.array([code(1.0), code(-2.0), code(20.0)])
    gt = targets([0.0, 3.0], ["A", "B"])
    cost = m.cost(logits, boxes, gt.labels, gt.boxes)
    focal_half = 2.0 * -0.125 * math.log(2)  # cost_class * focal cost at p = 0.5
    np.testing.assert_allclose(cost, focal_half + 0.25 * np.array([[1.0, 2.0], [2.0, 5.0], [20.0, 17.0]]), rtol=1e-6)
    rows, cols = m(logits, boxes, gt.labels, gt.boxes)
    np.testing.assert_array_equal(rows, [0, 1])
    np.testing.assert_array_equal(cols, [1, 0])


def test_velocity_stays_out_of_the_cost_and_class_decides_a_tie():
    m = HungarianMatcher()
    boxes = np.array([code(0.0), code(0.0)])
    boxes[0, 8:10] = [30.0, 30.0]  # a wild velocity does not change the matching cost
    logits = np.full((2, 7), -4.0)
    logits[1, 2] = 4.0  # query 1 is confident in class 2
    gt = targets([0.0], ["A"], labels=[2])
    cost = m.cost(logits, boxes, gt.labels, gt.boxes)
    assert cost[1, 0] < cost[0, 0]
    np.testing.assert_allclose(m.cost(logits[:1], boxes[:1, :8], gt.labels, gt.boxes[:, :8]), cost[:1])
    rows, cols = m(logits, boxes, gt.labels, gt.boxes)
    assert rows.tolist() == [1] and cols.tolist() == [0]


def test_track_queries_keep_their_instance_and_detections_take_the_rest():
    # Q = 2 detection rows then one track row carrying instance "b". Detection 0 sits exactly on b, yet b stays
    # the track's: detections may only take a.
    logits = np.zeros((3, 7))
    boxes = np.array([code(10.0), code(1.0), code(30.0)])
    gt = targets([0.0, 10.0], ["a", "b"])
    target = assign_targets(HungarianMatcher(), logits, boxes, 2, ["b"], gt)
    np.testing.assert_array_equal(target, [NO_OBJECT, 0, 1])


def test_vanished_instance_and_false_positive_tracks_get_no_object():
    logits = np.zeros((4, 7))
    boxes = np.array([code(0.0), code(50.0), code(0.0), code(0.0)])
    gt = targets([0.0], ["a"])
    # Track rows: "gone" left the scene, "" is a false-positive track; both must predict nothing,
    # and the object a goes to the nearest detection.
    target = assign_targets(HungarianMatcher(), logits, boxes, 2, ["gone", ""], gt)
    np.testing.assert_array_equal(target, [0, NO_OBJECT, NO_OBJECT, NO_OBJECT])


def test_empty_frame_and_no_free_objects():
    m = HungarianMatcher()
    empty = targets([], [])
    assert assign_targets(m, np.zeros((2, 7)), np.zeros((2, 10)), 2, [], empty).tolist() == [NO_OBJECT] * 2
    gt = targets([5.0], ["a"])
    target = assign_targets(m, np.zeros((3, 7)), np.array([code(5.0)] * 3), 2, ["a"], gt)
    assert target.tolist() == [NO_OBJECT, NO_OBJECT, 0]
