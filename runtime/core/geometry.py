"""Rigid-body geometry in float64 numpy: quaternions (w first), 4x4 transforms, the 6D rotation code,
the ego and object motions of paper Eq. 1-3, box frame changes and pc_range normalisation."""

from __future__ import annotations

import math

import numpy as np

REF_EPS = 1e-5  # reference points stay strictly inside (0, 1) so inverse_sigmoid stays finite


def atan2(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """np.arctan2 of float64 arrays, value by value with the C library's atan2, so that the result depends
    on the values alone. numpy's float64 arctan2 has two loops, SIMD (SVML) and the C library's, which differ
    in the last bit or two; it takes the second whenever the output buffer lies within the address span of a
    strided input (a column such as box[:, 6]), and where a fresh output lands depends on the heap: the same
    boxes gave other bytes from run to run."""
    y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    values = map(math.atan2, y.ravel().tolist(), x.ravel().tolist())
    return np.fromiter(values, dtype=np.float64, count=y.size).reshape(y.shape)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) [..., 4] (w, x, y, z) -> rotation matrices [..., 3, 3]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)  # [..., 3, 3]


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] -> unit quaternion [4] (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def yaw_to_quat(yaw: np.ndarray) -> np.ndarray:
    """Yaw(s) [...] about +z -> quaternions [..., 4] (w, x, y, z)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zeros, zeros, np.sin(yaw / 2)], axis=-1)  # [..., 4]


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) [..., 4] -> yaw [...]: the heading of the rotated x axis in the xy plane (as nuScenes)."""
    rot = quat_to_matrix(q)
    return atan2(rot[..., 1, 0], rot[..., 0, 0])


def yaw_to_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Rotation(s) [..., 3, 3] and translation(s) [..., 3] -> homogeneous transforms [..., 4, 4]."""
    rot = np.asarray(rot, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def invert_transform(tf: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) [..., 4, 4], exact for rigid motions: [R^T, -R^T t]."""
    tf = np.asarray(tf, dtype=np.float64)
    rot_t = np.swapaxes(tf[..., :3, :3], -1, -2)  # [..., 3, 3]
    return make_transform(rot_t, -np.einsum("...ij,...j->...i", rot_t, tf[..., :3, 3]))


def compose(*tfs: np.ndarray) -> np.ndarray:
    """compose(A, B, C) = A @ B @ C: apply C first. Broadcasts over leading dimensions."""
    out = np.asarray(tfs[0], dtype=np.float64)
    for tf in tfs[1:]:
        out = out @ np.asarray(tf, dtype=np.float64)
    return out


def transform_points(tf: np.ndarray, points: np.ndarray) -> np.ndarray:
    """tf [4, 4] or [N, 4, 4] applied to points [N, 3] -> [N, 3]."""
    tf = np.asarray(tf, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return np.einsum("...ij,...j->...i", tf[..., :3, :3], points) + tf[..., :3, 3]


def rotation_to_6d(rot: np.ndarray) -> np.ndarray:
    """Rotation(s) [..., 3, 3] -> [..., 6] = first column then second column (Zhou et al. 2019)."""
    rot = np.asarray(rot, dtype=np.float64)
    return np.concatenate([rot[..., :, 0], rot[..., :, 1]], axis=-1)  # [..., 6]


def rotation_from_6d(d6: np.ndarray) -> np.ndarray:
    """[..., 6] -> rotation(s) [..., 3, 3] by Gram-Schmidt on the two columns; the third is their cross product."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)  # columns -> [..., 3, 3]


def rigid_to_9d(tf: np.ndarray) -> np.ndarray:
    """Rigid transform(s) [..., 4, 4] -> [..., 9] = 6D rotation + translation in metres (the LMM's `transform`)."""
    tf = np.asarray(tf, dtype=np.float64)
    return np.concatenate([rotation_to_6d(tf[..., :3, :3]), tf[..., :3, 3]], axis=-1)  # [..., 9]


def ego_motion(ego_to_world_prev: np.ndarray, ego_to_world_next: np.ndarray) -> np.ndarray:
    """T_{e_{t+1} <- e_t} (paper Eq. 1): maps points in the ego frame of t into the ego frame of t+1."""
    return compose(invert_transform(ego_to_world_next), ego_to_world_prev)


def object_motion(velocity: np.ndarray, dt: float) -> np.ndarray:
    """T_{e'_t <- e_t} per track (paper Eq. 2, no turn rate): velocity [T, 2] m/s in ego_t, dt s -> [T, 4, 4]."""
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1, 2)
    trans = np.zeros((len(velocity), 3))
    trans[:, :2] = velocity * dt
    return make_transform(np.broadcast_to(np.eye(3), (len(velocity), 3, 3)), trans)


def boxes_to_frame(tf: np.ndarray, center: np.ndarray, yaw: np.ndarray,
                   velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move gravity-aligned boxes by the rigid tf [4, 4]: centre [N, 3] moves, the heading and the
    velocity [N, 2] only rotate (a velocity is a direction). The new yaw is the rotated heading's angle
    in the xy plane, as nuScenes reads yaw from a quaternion."""
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    yaw = np.ascontiguousarray(np.asarray(yaw, dtype=np.float64).reshape(-1))  # [N], see atan2: never strided
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1, 2)
    rot = np.asarray(tf, dtype=np.float64)[:3, :3]
    # The x and y rows of rot applied to (cos, sin, 0) and (vx, vy, 0), written out rather than as `@ rot.T`:
    # a matmul's last bit depends on the number of rows (BLAS takes gemv for one, gemm for more), and a box
    # must come out the same whatever other boxes share its frame.
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy = velocity[:, 0], velocity[:, 1]
    heading_x, heading_y = rot[0, 0] * c + rot[0, 1] * s, rot[1, 0] * c + rot[1, 1] * s  # [N], [N]
    moved = np.stack([rot[0, 0] * vx + rot[0, 1] * vy, rot[1, 0] * vx + rot[1, 1] * vy], axis=-1)  # [N, 2]
    return transform_points(tf, center), atan2(heading_y, heading_x), moved


def boxes_ego_to_world(ego_to_world: np.ndarray, center: np.ndarray, yaw: np.ndarray, velocity: np.ndarray):
    """Ego-frame boxes -> world frame: (centre [N, 3], yaw [N], velocity [N, 2])."""
    return boxes_to_frame(ego_to_world, center, yaw, velocity)


def boxes_world_to_ego(ego_to_world: np.ndarray, center: np.ndarray, yaw: np.ndarray, velocity: np.ndarray):
    """World-frame boxes -> ego frame: (centre [N, 3], yaw [N], velocity [N, 2])."""
    return boxes_to_frame(invert_transform(ego_to_world), center, yaw, velocity)


def normalize_points(points: np.ndarray, pc_range) -> np.ndarray:
    """Metres [..., 3] -> [0, 1] over pc_range = (x0, y0, z0, x1, y1, z1)."""
    lo, hi = np.asarray(pc_range[:3], dtype=np.float64), np.asarray(pc_range[3:], dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - lo) / (hi - lo)


def denormalize_points(points: np.ndarray, pc_range) -> np.ndarray:
    """[0, 1] over pc_range [..., 3] -> metres."""
    lo, hi = np.asarray(pc_range[:3], dtype=np.float64), np.asarray(pc_range[3:], dtype=np.float64)
    return np.asarray(points, dtype=np.float64) * (hi - lo) + lo


def move_reference_points(ref: np.ndarray, object_tf: np.ndarray, ego_tf: np.ndarray, pc_range,
                          eps: float = REF_EPS) -> np.ndarray:
    """Paper Eq. 3: r_{e_{t+1}} = T_{e_{t+1} <- e'_t} T_{e'_t <- e_t} r_{e_t}.

    ref [T, 3] normalised, object_tf [T, 4, 4], ego_tf [4, 4] -> [T, 3] normalised, clipped to (eps, 1 - eps).
    """
    metres = denormalize_points(ref, pc_range)
    moved = transform_points(ego_tf, transform_points(object_tf, metres))
    return np.clip(normalize_points(moved, pc_range), eps, 1.0 - eps)
