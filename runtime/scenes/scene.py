"""A scene in memory (format startrack.scene/1 + startrack.annotations/1): cameras, frames, boxes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.core.fields import key_name

SCENE_FORMAT = "startrack.scene/2"  # what the writer writes: /1 + the LiDAR's extrinsic
SCENE_FORMATS = ("startrack.scene/1", SCENE_FORMAT)  # what the reader reads
ANNOTATIONS_FORMAT = "startrack.annotations/1"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Declared image sizes are bounded before any file is read: a small PNG can declare 20000x20000 and cost
# gigabytes once decoded. 8192 a side and 40 megapixels hold any automotive camera (nuScenes: 1600x900).
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_PIXELS = 40_000_000
MAX_PATH_BYTES = 4095  # PATH_MAX less its NUL; each name at most 255 bytes (NAME_MAX)


@dataclass(frozen=True)
class Camera:
    name: str
    width: int
    height: int
    intrinsic: np.ndarray  # [3, 3]
    cam_to_ego: np.ndarray  # [4, 4]


@dataclass(frozen=True)
class Frame:
    token: str
    timestamp_us: int
    ego_to_world: np.ndarray  # [4, 4]
    images: dict  # camera name -> path relative to the scene directory


@dataclass(frozen=True)
class Box:
    instance: str
    category: str
    translation: np.ndarray  # [3] world
    size: np.ndarray  # [3] w, l, h
    rotation: np.ndarray  # [4] qw, qx, qy, qz world
    velocity: np.ndarray  # [2] world
    num_pts: int


@dataclass(frozen=True)
class Scene:
    root: Path
    name: str
    cameras: dict  # name -> Camera, in file order
    frames: list  # [Frame] in time order
    annotations: dict | None  # token -> [Box]
    # [4, 4] LIDAR_TOP -> ego, the frame of a model that predicts relative to the LiDAR; None in a /1 scene
    lidar_to_ego: np.ndarray | None = None

    def image_path(self, frame: Frame, cam: str) -> Path:
        return self.root / frame.images[cam]

    def image_field(self, frame: Frame, cam: str) -> str:
        """The field naming this image in scene.json: frames[i].images.CAM."""
        i = next((i for i, fr in enumerate(self.frames) if fr is frame or fr.token == frame.token), None)
        return f"frames[{i}].images.{key_name(cam)}"
