"""What the tracker writes: decoded boxes in the world frame, their reported scores, submission boxes."""

from __future__ import annotations

import numpy as np

from runtime.core.geometry import atan2, boxes_ego_to_world, yaw_to_quat
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from runtime.tracking.track_table import TrackTable


def decoded_to_world(box: np.ndarray, ego_to_world: np.ndarray):
    """Box codes [N, 10] in the ego frame -> world (centre [N, 3], size [N, 3] w l h, yaw [N], velocity [N, 2])."""
    box = np.asarray(box, dtype=np.float64)
    yaw = atan2(box[:, 6], box[:, 7])  # not np.arctan2: its last bit depends on the heap (runtime.core.geometry.atan2)
    center, yaw, velocity = boxes_ego_to_world(ego_to_world, box[:, :3], yaw, box[:, 8:10])
    # np.exp has two loops as well, but a contiguous input always gets the same one
    return center, np.exp(np.ascontiguousarray(box[:, 3:6])), yaw, velocity


def reported_scores(tracks: TrackTable, score_range_scale: float = 0.0) -> np.ndarray:
    """The tracking_score written for each track row [T] float64: its score, times exp(-range / scale) when
    score_range_scale > 0 (range: the box centre's bird's-eye distance from the ego origin, metres)."""
    score = tracks.score.astype(np.float64)
    if score_range_scale > 0:
        x, y = (np.ascontiguousarray(tracks.box[:, i], dtype=np.float64) for i in (0, 1))
        # sqrt, * and + round exactly; exp gets a contiguous input (decoded_to_world): the same bytes every run
        score = score * np.exp(-np.sqrt(x * x + y * y) / score_range_scale)
    return score


def submission_boxes(tracks: TrackTable, ego_to_world: np.ndarray, sample_token: str,
                     score_range_scale: float = 0.0) -> list[dict]:
    """Track rows -> nuScenes tracking submission boxes in the world frame (scores as reported_scores)."""
    center, size, yaw, velocity = decoded_to_world(tracks.box, ego_to_world)
    score = reported_scores(tracks, score_range_scale)
    quat = yaw_to_quat(yaw)  # [N, 4]
    return [{"sample_token": sample_token,
             "translation": [float(x) for x in center[i]],
             "size": [float(x) for x in size[i]],
             "rotation": [float(x) for x in quat[i]],
             "velocity": [float(x) for x in velocity[i]],
             "tracking_id": str(int(tracks.id[i])),
             "tracking_name": TRACKING_CLASSES[int(tracks.label[i])],
             "tracking_score": float(score[i])}
            for i in range(len(tracks))]
