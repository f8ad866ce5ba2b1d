"""The six-camera rig: nuScenes layout (yaws, mounting points), pinhole intrinsics from a horizontal FOV."""

from __future__ import annotations

import numpy as np

from runtime.core.geometry import make_transform
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.scene import Camera

# name: (yaw deg, horizontal FOV deg, x, y, z) in the ego frame; positions as nuScenes' calibration,
# the back camera wider like nuScenes' CAM_BACK; adjacent views overlap by 15-20 degrees.
CAMERA_LAYOUT = {
    "CAM_FRONT": (0.0, 70.0, 1.70, 0.00, 1.51),
    "CAM_FRONT_RIGHT": (-55.0, 70.0, 1.55, -0.49, 1.50),
    "CAM_FRONT_LEFT": (55.0, 70.0, 1.52, 0.49, 1.51),
    "CAM_BACK": (180.0, 110.0, 0.03, 0.00, 1.58),
    "CAM_BACK_LEFT": (110.0, 70.0, 1.04, 0.49, 1.59),
    "CAM_BACK_RIGHT": (-110.0, 70.0, 1.05, -0.49, 1.59),
}
assert tuple(CAMERA_LAYOUT) == CAMERA_NAMES


def cam_rotation(yaw: float) -> np.ndarray:
    """OpenCV camera axes (x right, y down, z forward) as columns in the ego frame, for a level camera."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])


def make_camera(name: str, width: int, height: int) -> Camera:
    yaw_deg, hfov_deg, x, y, z = CAMERA_LAYOUT[name]
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)  # square pixels
    k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name, width, height, k, make_transform(cam_rotation(np.radians(yaw_deg)), [x, y, z]))


def make_rig(width: int, height: int) -> dict:
    """All six cameras, in CAMERA_NAMES order."""
    return {name: make_camera(name, width, height) for name in CAMERA_NAMES}
