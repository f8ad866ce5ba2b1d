"""Geometry: rotation codes, rigid transforms, motions, box frame changes, hand-computed where possible."""

import numpy as np
import pytest

from runtime.core import geometry as g


def random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return g.quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_quat_matrix_round_trip():
    q = np.random.default_rng(1).normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1  # matrix_to_quat returns w >= 0
    for qi in q:
        np.testing.assert_allclose(g.matrix_to_quat(g.quat_to_matrix(qi)), qi, atol=1e-12)


def test_quat_of_90_degree_yaw_is_hand_computed():
    r = g.quat_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(g.quat_to_yaw(g.yaw_to_quat(np.array([2.5, -3.0]))), [2.5, -3.0], atol=1e-12)


def test_rotation_6d_round_trip():
    rots = random_rotations(100)
    d6 = g.rotation_to_6d(rots)  # [100, 6]
    assert d6.shape == (100, 6)
    np.testing.assert_array_equal(d6[:, :3], rots[:, :, 0])
    np.testing.assert_array_equal(d6[:, 3:], rots[:, :, 1])
    np.testing.assert_allclose(g.rotation_from_6d(d6), rots, atol=1e-12)


def test_rotation_from_6d_orthonormalises():
    r = g.rotation_from_6d(np.array([2.0, 0, 0, 1.0, 3.0, 0]))
    np.testing.assert_allclose(r, np.eye(3), atol=1e-12)


def test_rigid_to_9d_identity():
    np.testing.assert_array_equal(g.rigid_to_9d(np.eye(4)), [1, 0, 0, 0, 1, 0, 0, 0, 0])
    batch = g.rigid_to_9d(np.stack([np.eye(4), g.make_transform(np.eye(3), [1, 2, 3])]))  # [2, 9]
    np.testing.assert_array_equal(batch, [[1, 0, 0, 0, 1, 0, 0, 0, 0], [1, 0, 0, 0, 1, 0, 1, 2, 3]])


def test_compose_and_invert_by_hand():
    # A: yaw +90 deg then translate by (1, 2, 0); B: translate by (3, 0, 1).
    a = g.make_transform(g.yaw_to_matrix(np.pi / 2), [1.0, 2.0, 0.0])
    b = g.make_transform(np.eye(3), [3.0, 0.0, 1.0])
    ab = g.compose(a, b)  # B first: (3, 0, 1) -> rotated (0, 3, 1) -> + (1, 2, 0) = (1, 5, 1)
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 5], [0, 0, 1, 1], [0, 0, 0, 1]], dtype=float)
    np.testing.assert_allclose(ab, expected, atol=1e-12)
    np.testing.assert_allclose(g.transform_points(ab, np.array([[1.0, 0.0, 0.0]])), [[1, 6, 1]], atol=1e-12)
    np.testing.assert_allclose(g.invert_transform(ab), np.linalg.inv(expected), atol=1e-12)
    np.testing.assert_allclose(g.compose(g.invert_transform(ab), ab), np.eye(4), atol=1e-12)


def test_ego_motion_by_hand():
    # Ego at the origin, then 10 m forward and turned left by 90 deg: the world point 10 m ahead of the first
    # pose is the second pose's origin, and 5 m to the left of it is 5 m straight ahead of the second pose.
    e0 = np.eye(4)
    e1 = g.make_transform(g.yaw_to_matrix(np.pi / 2), [10.0, 0.0, 0.0])
    m = g.ego_motion(e0, e1)
    pts = g.transform_points(m, np.array([[10.0, 0.0, 0.0], [10.0, 5.0, 0.0]]))
    np.testing.assert_allclose(pts, [[0, 0, 0], [5, 0, 0]], atol=1e-12)


def test_object_motion_is_velocity_times_dt():
    tf = g.object_motion(np.array([[2.0, -1.0], [0.0, 0.0]]), 0.5)  # [2, 4, 4]
    np.testing.assert_allclose(tf[0], g.make_transform(np.eye(3), [1.0, -0.5, 0.0]))
    np.testing.assert_allclose(tf[1], np.eye(4))
    np.testing.assert_allclose(g.rigid_to_9d(tf)[0], [1, 0, 0, 0, 1, 0, 1.0, -0.5, 0.0])


def test_box_and_its_reference_point_move_together():
    pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    center = np.array([[12.0, -7.0, 0.5], [-3.0, 20.0, -1.0]])
    velocity = np.array([[4.0, 1.0], [-2.0, 0.0]])
    dt = 0.5
    ego = g.make_transform(g.yaw_to_matrix(0.3), [2.0, 0.5, 0.1])
    obj = g.object_motion(velocity, dt)  # [2, 4, 4]
    ref = g.normalize_points(center, pc_range)
    moved_ref = g.move_reference_points(ref, obj, ego, pc_range)
    moved_box, _, _ = g.boxes_to_frame(ego, center + np.c_[velocity * dt, np.zeros(2)], np.zeros(2), velocity)
    np.testing.assert_allclose(g.denormalize_points(moved_ref, pc_range), moved_box, atol=1e-9)


def test_reference_points_are_clipped_inside_unit_cube():
    pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    ref = np.array([[0.99, 0.5, 0.5]])
    out = g.move_reference_points(ref, g.object_motion(np.array([[100.0, 0.0]]), 1.0), np.eye(4), pc_range)
    np.testing.assert_allclose(out, [[1 - g.REF_EPS, 0.5, 0.5]])


def test_normalize_by_hand():
    pc_range = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    np.testing.assert_allclose(g.normalize_points(np.array([0.0, 25.6, -1.0]), pc_range), [0.5, 0.75, 0.5])
    np.testing.assert_allclose(g.denormalize_points(np.array([0.0, 1.0, 0.25]), pc_range), [-51.2, 51.2, -3.0])


def test_box_world_ego_round_trip():
    rng = np.random.default_rng(3)
    center = rng.normal(size=(5, 3)) * 20
    yaw = rng.uniform(-np.pi, np.pi, 5)
    velocity = rng.normal(size=(5, 2))
    # any rigid pose brings the centre back exactly
    tilted = g.make_transform(random_rotations(1, seed=4)[0], [100.0, -40.0, 2.0])
    ec, _, _ = g.boxes_world_to_ego(tilted, *g.boxes_ego_to_world(tilted, center, yaw, velocity))
    np.testing.assert_allclose(ec, center, atol=1e-9)
    # with a gravity-aligned pose the yaw shifts by the pose's yaw and the velocity only rotates
    planar = g.make_transform(g.yaw_to_matrix(0.7), [100.0, -40.0, 2.0])
    wc, wy, wv = g.boxes_ego_to_world(planar, center, yaw, velocity)
    np.testing.assert_allclose(np.angle(np.exp(1j * (wy - yaw - 0.7))), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(wv, axis=1), np.linalg.norm(velocity, axis=1), atol=1e-12)
    ec, ey, ev = g.boxes_world_to_ego(planar, wc, wy, wv)
    np.testing.assert_allclose(ec, center, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (ey - yaw))), 0, atol=1e-12)
    np.testing.assert_allclose(ev, velocity, atol=1e-12)


def test_box_to_world_by_hand():
    pose = g.make_transform(g.yaw_to_matrix(np.pi / 2), [10.0, 0.0, 0.0])
    c, y, v = g.boxes_ego_to_world(pose, np.array([[1.0, 2.0, 3.0]]), np.array([0.25]), np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(c, [[8.0, 1.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(y, [0.25 + np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(v, [[0.0, 1.0]], atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.0, 3.1])
def test_yaw_quaternion_matches_matrix(yaw):
    np.testing.assert_allclose(g.quat_to_matrix(g.yaw_to_quat(yaw)), g.yaw_to_matrix(yaw), atol=1e-12)
