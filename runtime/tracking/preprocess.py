"""Frame -> graph inputs, shared by every backend so eager and ONNX see identical bytes: V resized RGB
images (uint8; normalisation is inside the backbone graph) and the matching ego_to_img projections."""

from __future__ import annotations

import functools
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from runtime.core.errors import InputError
from runtime.core.geometry import invert_transform
from runtime.core.image_header import captured_stderr
from runtime.scenes.images import decode_image_unchecked, load_image
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.scene import Camera, Frame, Scene

# The V images of a frame are decoded and resized at once in this many threads (OpenCV releases the GIL).
DECODE_THREADS = max(1, min(len(CAMERA_NAMES), os.cpu_count() or 1))
# How a camera image is decoded: "reduced" takes libjpeg's half-size decode (DCT scaling) where half_decode
# allows it, then resizes; "exact" always decodes at full size. Training and inference default to the same.
DECODES = ("reduced", "exact")
DEFAULT_DECODE = "reduced"
_pools: dict[int, ThreadPoolExecutor] = {}  # by thread count, made on first use
_pools_lock = threading.Lock()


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


def half_decode(camera: Camera, width: int, height: int, decode: str) -> bool:
    """Whether the reduced decode applies to this camera at a model input of width x height: the image is at
    least twice the input on both axes (the half-size decode is then still larger than the input, and the resize
    shrinks it), and its sides are even, so that half-size pixel j covers exactly full-size pixels 2j and 2j + 1
    and the intrinsics stay exact. A PNG has no such decode and is read whole whatever this says."""
    if decode not in DECODES:
        raise ValueError(f"decode must be one of {DECODES}, got {decode!r}")
    return (decode == "reduced" and camera.width >= 2 * width and camera.height >= 2 * height
            and camera.width % 2 == 0 and camera.height % 2 == 0)


def model_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """A decoded BGR camera image -> the model's input image, RGB uint8 [height, width, 3]."""
    return cv2.cvtColor(resize_image(image, width, height), cv2.COLOR_BGR2RGB)


def check_camera_count(scene: Scene, num_cams: int) -> None:
    """The scene must have the model's camera count; else one InputError naming scene.json and its cameras."""
    if len(scene.cameras) != num_cams:
        raise InputError(scene.root / "scene.json", "cameras",
                         f"the model expects {num_cams} cameras, the scene has {len(scene.cameras)}")


def preprocess_frame(scene: Scene, frame: Frame, config: dict, threads: int | None = None,
                     decode: str = DEFAULT_DECODE) -> tuple[np.ndarray, np.ndarray]:
    """-> images uint8 [V, H, W, 3] RGB at (config image_height, image_width), model_to_img float32 [V, 4, 4].
    The images are decoded in `threads` threads (default DECODE_THREADS); 1 decodes them one after another.
    The bytes are the same either way. decode: one of DECODES (half_decode says where "reduced" applies)."""
    cams = camera_order(scene)
    check_camera_count(scene, config["num_cams"])
    width, height = config["image_width"], config["image_height"]
    threads = DECODE_THREADS if threads is None else threads
    halves = [half_decode(scene.cameras[cam], width, height, decode) for cam in cams]
    if threads > 1 and len(cams) > 1:
        images = _parallel_images(scene, frame, cams, halves, width, height, min(threads, len(cams)))
    else:
        images = [model_image(load_image(scene, frame, cam, half), width, height) for cam, half in zip(cams, halves)]
    return np.stack(images), frame_projections(scene, config)  # [V, H, W, 3], [V, 4, 4]


def frame_projections(scene: Scene, config: dict) -> np.ndarray:
    """model_to_img float32 [V, 4, 4] of the scene's cameras in camera_order, at the config's input size (the
    same for every frame of a scene; preprocess_frame returns it beside the images): the model frame (the
    ego's, or the LiDAR's) -> image."""
    width, height = config["image_width"], config["image_height"]
    to_ego = model_to_ego(scene, config)
    projections = [ego_to_img(scene.cameras[cam], width, height) @ to_ego for cam in camera_order(scene)]
    return np.stack(projections).astype(np.float32)


def model_to_ego(scene: Scene, config: dict) -> np.ndarray:
    """[4, 4] float64: the frame the model predicts in (config `frame`) -> ego. "ego": the identity; "lidar":
    the scene's LiDAR extrinsic. A /1 scene has none, and is refused: nuScenes' LIDAR_TOP is turned about 90
    degrees from the ego frame, so any guess would be silently wrong."""
    if config.get("frame", "ego") == "ego":
        return np.eye(4)
    if scene.lidar_to_ego is None:
        raise InputError(scene.root / "scene.json", "lidar_to_ego",
                         "missing (a startrack.scene/1 scene): this model predicts in the LiDAR frame; write the "
                         "scene as startrack.scene/2 with the LiDAR's extrinsic")
    return np.asarray(scene.lidar_to_ego, dtype=np.float64)


def model_to_world(scene: Scene, frame: Frame, config: dict) -> np.ndarray:
    """[4, 4] float64: the model frame -> world at this frame. The tracker takes it as its pose: the motion it
    derives between two frames, and the boxes it writes in the world, are then the model frame's."""
    return np.asarray(frame.ego_to_world, dtype=np.float64) @ model_to_ego(scene, config)


def _parallel_images(scene: Scene, frame: Frame, cams: list[str], halves: list[bool], width: int, height: int,
                     threads: int) -> list[np.ndarray]:
    """load_image + model_image for every camera at once. fd 2 belongs to the process, so one stderr capture
    covers the whole batch (one per thread would cross). Any refusal, or any line on stderr meanwhile, sends the
    frame through load_image one image at a time, which raises its usual one-line error; when that finds
    nothing wrong, the captured lines were not a refusal (another thread's, or a decoder's warning) and are
    written back to stderr. One frame at a time per process (track_scene prepares them in one thread)."""
    decode = functools.partial(_decode_unchecked, scene, frame, width=width, height=height)
    with captured_stderr() as messages:
        try:
            images = list(_decode_pool(threads).map(decode, cams, halves))
        except InputError:
            images = None
    if images is not None and not any(img is None for img in images) and not messages.text():
        return images
    images = [model_image(load_image(scene, frame, cam, half), width, height) for cam, half in zip(cams, halves)]
    if messages.text():
        sys.stderr.write(messages.text())
    return images


def _decode_unchecked(scene: Scene, frame: Frame, cam: str, half: bool, width: int,
                      height: int) -> np.ndarray | None:
    """decode_image_unchecked (the caller holds the stderr capture) + model_image; None where it gave None."""
    img = decode_image_unchecked(scene, frame, cam, half)
    return None if img is None else model_image(img, width, height)


def _decode_pool(threads: int) -> ThreadPoolExecutor:
    with _pools_lock:
        if threads not in _pools:
            _pools[threads] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="decode")
        return _pools[threads]


def _forget_pools() -> None:
    """In a forked child: the parent's pool threads are not there, so the child makes its own."""
    global _pools_lock
    _pools.clear()
    _pools_lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_pools)
