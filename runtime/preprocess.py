"""Frame -> graph inputs, shared by every backend so eager and ONNX see identical bytes: V resized RGB
images (uint8; normalisation is inside the backbone graph) and the matching ego_to_img projections."""

from __future__ import annotations

import cv2
import numpy as np

from runtime.errors import InputError
from runtime.geometry import invert_transform
from runtime.model_config import CAMERA_NAMES
from runtime.scene import Camera, Frame, Scene, load_image


def camera_order(scene: Scene) -> list[str]:
    """The camera order the model sees (index v of images and ego_to_img). The model weights its samples per
    camera, so a nuScenes rig is always fed in CAMERA_NAMES order whatever order scene.json lists it in;
    any other rig keeps the file's order."""
    if set(scene.cameras) == set(CAMERA_NAMES):
        return list(CAMERA_NAMES)
    return list(scene.cameras)


def scaled_intrinsic(intrinsic: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """Intrinsics [3, 3] of an image resized from width x height to new_width x new_height."""
    k = np.asarray(intrinsic, dtype=np.float64).copy()
    k[0] *= new_width / width  # fx, skew, cx
    k[1] *= new_height / height  # fy, cy
    return k


def ego_to_img(camera: Camera, new_width: int, new_height: int) -> np.ndarray:
    """[4, 4] float64: K_scaled (embedded in 4x4) @ inv(cam_to_ego); rows 0-2 give (u*d, v*d, d)."""
    k4 = np.eye(4)
    k4[:3, :3] = scaled_intrinsic(camera.intrinsic, camera.width, camera.height, new_width, new_height)
    return k4 @ invert_transform(camera.cam_to_ego)


def resize_image(image: np.ndarray, new_width: int, new_height: int) -> np.ndarray:
    """cv2.resize with INTER_AREA when shrinking (no aliasing), INTER_LINEAR otherwise."""
    h, w = image.shape[:2]
    if (w, h) == (new_width, new_height):
        return image
    shrink = new_width <= w and new_height <= h
    return cv2.resize(image, (new_width, new_height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def preprocess_frame(scene: Scene, frame: Frame, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """-> images uint8 [V, H, W, 3] RGB at (config image_height, image_width), ego_to_img float32 [V, 4, 4]."""
    cams = camera_order(scene)
    if len(cams) != config["num_cams"]:
        raise InputError(scene.root / "scene.json", "cameras",
                         f"the model expects {config['num_cams']} cameras, the scene has {len(cams)}")
    width, height = config["image_width"], config["image_height"]
    images = np.stack([cv2.cvtColor(resize_image(load_image(scene, frame, cam), width, height), cv2.COLOR_BGR2RGB)
                       for cam in cams])  # [V, H, W, 3]
    projections = np.stack([ego_to_img(scene.cameras[cam], width, height) for cam in cams])  # [V, 4, 4]
    return images, projections.astype(np.float32)
