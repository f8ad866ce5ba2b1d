"""The nuScenes vocabulary every part shares: the six camera names in nuScenes order, the lidar channel and
the seven tracking classes."""

from __future__ import annotations

TRACKING_CLASSES = ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR_NAME = "LIDAR_TOP"  # the keyframe sweep a scene takes its ego poses and lidar_to_ego from
