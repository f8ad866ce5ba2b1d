"""Scene directories in format startrack.scene/1 (+ startrack.annotations/1): a validating reader and an atomic writer."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.atomic_io import atomic_dir
from runtime.errors import InputError
from runtime.fields import Fields, load_json
from runtime.model_config import TRACKING_CLASSES

SCENE_FORMAT = "startrack.scene/1"
ANNOTATIONS_FORMAT = "startrack.annotations/1"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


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

    def image_path(self, frame: Frame, cam: str) -> Path:
        return self.root / frame.images[cam]


def _read_camera(f: Fields, name: str, c) -> Camera:
    where = f"cameras.{name}"
    c = f.mapping(c, where)
    f.no_extra(c, {"width", "height", "intrinsic", "cam_to_ego"}, where)
    width = f.integer(f.get(c, "width", where), f"{where}.width", minimum=1)
    height = f.integer(f.get(c, "height", where), f"{where}.height", minimum=1)
    k = f.array(f.get(c, "intrinsic", where), f"{where}.intrinsic", (3, 3))
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        f.fail(f"{where}.intrinsic", "focal lengths must be positive")
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        f.fail(f"{where}.intrinsic", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if not (0 < k[0, 2] < width and 0 < k[1, 2] < height):
        f.fail(f"{where}.intrinsic", f"principal point ({k[0, 2]:g}, {k[1, 2]:g}) outside the {width}x{height} image")
    return Camera(name, width, height, k, f.rigid(f.get(c, "cam_to_ego", where), f"{where}.cam_to_ego"))


def _read_frame(f: Fields, i: int, fr, root: Path, cameras: dict) -> Frame:
    where = f"frames[{i}]"
    fr = f.mapping(fr, where)
    f.no_extra(fr, {"token", "timestamp_us", "ego_to_world", "images"}, where)
    token = f.string(f.get(fr, "token", where), f"{where}.token")
    ts = f.integer(f.get(fr, "timestamp_us", where), f"{where}.timestamp_us", minimum=0)
    pose = f.rigid(f.get(fr, "ego_to_world", where), f"{where}.ego_to_world")
    images = f.mapping(f.get(fr, "images", where), f"{where}.images")
    if set(images) != set(cameras):
        missing, extra = sorted(set(cameras) - set(images)), sorted(set(images) - set(cameras))
        f.fail(f"{where}.images", f"cameras differ from scene cameras (missing {missing}, unknown {extra})")
    resolved_root = root.resolve()
    for cam, rel in images.items():
        field = f"{where}.images.{cam}"
        f.string(rel, field)
        if Path(rel).is_absolute():
            f.fail(field, f"absolute path {rel!r}; image paths are relative to the scene directory")
        p = (root / rel).resolve()
        if resolved_root not in p.parents:
            f.fail(field, f"path {rel!r} leaves the scene directory")
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            f.fail(field, f"{rel!r} is not a JPEG or PNG file name")
        if not p.is_file():
            f.fail(field, f"image {rel!r} not found")
    return Frame(token, ts, pose, dict(images))


def _read_box(f: Fields, where: str, b) -> Box:
    b = f.mapping(b, where)
    keys = ("instance", "category", "translation", "size", "rotation", "velocity", "num_pts")
    f.no_extra(b, set(keys), where)
    instance = f.string(f.get(b, "instance", where), f"{where}.instance")
    category = f.get(b, "category", where)
    if category not in TRACKING_CLASSES:
        f.fail(f"{where}.category", f"unknown class {category!r}, expected one of {list(TRACKING_CLASSES)}")
    t = f.array(f.get(b, "translation", where), f"{where}.translation", (3,))
    size = f.array(f.get(b, "size", where), f"{where}.size", (3,))
    if np.any(size <= 0):
        f.fail(f"{where}.size", "sizes must be positive")
    q = f.array(f.get(b, "rotation", where), f"{where}.rotation", (4,))
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        f.fail(f"{where}.rotation", f"quaternion norm {np.linalg.norm(q):.4f} is not 1")
    v = f.array(f.get(b, "velocity", where), f"{where}.velocity", (2,))
    n = f.integer(f.get(b, "num_pts", where), f"{where}.num_pts", minimum=0)
    return Box(instance, category, t, size, q, v, n)


def _read_annotations(path: Path, tokens: list) -> dict:
    f = Fields(path)
    data = f.mapping(load_json(path), "")
    f.no_extra(data, {"format", "frames"}, "")
    fmt = f.get(data, "format", "")
    if fmt != ANNOTATIONS_FORMAT:
        f.fail("format", f"unknown format {fmt!r}, expected {ANNOTATIONS_FORMAT!r}")
    frames = f.mapping(f.get(data, "frames", ""), "frames")
    known = set(tokens)
    for token in frames:
        if token not in known:
            f.fail(f"frames.{token}", "names a frame that is not in scene.json")
    out = {}
    for token in tokens:
        boxes = frames.get(token, [])
        if not isinstance(boxes, list):
            f.fail(f"frames.{token}", "expected a list of boxes")
        out[token] = [_read_box(f, f"frames.{token}[{j}]", b) for j, b in enumerate(boxes)]
    return out


def read_scene(path: str | Path, check_images: bool = True) -> Scene:
    """Read and validate a scene directory; with check_images every image is decoded and its size checked."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "directory", "not a scene directory")
    file = root / "scene.json"
    f = Fields(file)
    data = f.mapping(load_json(file), "")
    f.no_extra(data, {"format", "name", "cameras", "frames"}, "")
    fmt = f.get(data, "format", "")
    if fmt != SCENE_FORMAT:
        f.fail("format", f"unknown format {fmt!r}, expected {SCENE_FORMAT!r}")
    name = f.string(f.get(data, "name", ""), "name")
    cams = f.mapping(f.get(data, "cameras", ""), "cameras")
    if not cams:
        f.fail("cameras", "no cameras")
    cameras = {n: _read_camera(f, n, c) for n, c in cams.items()}
    frames_raw = f.get(data, "frames", "")
    if not isinstance(frames_raw, list) or not frames_raw:
        f.fail("frames", "expected a non-empty list")
    frames = [_read_frame(f, i, fr, root, cameras) for i, fr in enumerate(frames_raw)]
    seen = set()
    for i, fr in enumerate(frames):
        if fr.token in seen:
            f.fail(f"frames[{i}].token", f"duplicate token {fr.token!r}")
        seen.add(fr.token)
        if i and fr.timestamp_us <= frames[i - 1].timestamp_us:
            f.fail(f"frames[{i}].timestamp_us", "timestamps must increase strictly")
    ann_path = root / "annotations.json"
    annotations = _read_annotations(ann_path, [fr.token for fr in frames]) if ann_path.exists() else None
    scene = Scene(root, name, cameras, frames, annotations)
    if check_images:
        for fr in frames:
            for cam in cameras:
                load_image(scene, fr, cam)
    return scene


def load_image(scene: Scene, frame: Frame, cam: str) -> np.ndarray:
    """Decode one camera image as uint8 [H, W, 3] BGR, checking that it decodes and has the declared size."""
    path = scene.image_path(frame, cam)
    field = f"frames[{frame.token}].images.{cam}"
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise InputError(path, field, f"cannot read image: {e.strerror}") from None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise InputError(path, field, "image does not decode (corrupt or not a JPEG/PNG)")
    c = scene.cameras[cam]
    if img.shape[:2] != (c.height, c.width):
        raise InputError(path, field, f"image is {img.shape[1]}x{img.shape[0]}, scene.json declares {c.width}x{c.height}")
    return img


def _box_json(b: Box) -> dict:
    return {"instance": b.instance, "category": b.category,
            "translation": [float(x) for x in b.translation], "size": [float(x) for x in b.size],
            "rotation": [float(x) for x in b.rotation], "velocity": [float(x) for x in b.velocity],
            "num_pts": int(b.num_pts)}


class SceneWriter:
    """Write a scene directory into a temp folder beside `out_dir`; it appears under its name only when complete."""

    def __init__(self, out_dir: str | Path):
        self.out_dir = Path(out_dir)
        self._scene = None
        self._annotations = None

    def __enter__(self) -> "SceneWriter":
        self._ctx = atomic_dir(self.out_dir)
        self._tmp = self._ctx.__enter__()
        return self

    def write_image(self, rel_path: str, image: np.ndarray, jpeg_quality: int = 90) -> str:
        suffix = Path(rel_path).suffix.lower()
        assert suffix in IMAGE_SUFFIXES, rel_path
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if suffix != ".png" else []
        ok, buf = cv2.imencode(suffix, image, params)
        assert ok, rel_path
        target = self._tmp / rel_path
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(buf.tobytes())
        return rel_path

    def copy_image(self, rel_path: str, src_path: str | Path) -> str:
        """Copy an already-encoded JPEG/PNG byte for byte (re-encoding a JPEG would lose quality)."""
        assert Path(rel_path).suffix.lower() in IMAGE_SUFFIXES, rel_path
        target = self._tmp / rel_path
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src_path, target)
        return rel_path

    def set_scene(self, name: str, cameras: dict, frames: list) -> None:
        self._scene = {
            "format": SCENE_FORMAT, "name": name,
            "cameras": {n: {"width": int(c.width), "height": int(c.height),
                            "intrinsic": np.asarray(c.intrinsic, dtype=float).tolist(),
                            "cam_to_ego": np.asarray(c.cam_to_ego, dtype=float).tolist()}
                        for n, c in cameras.items()},
            "frames": [{"token": fr.token, "timestamp_us": int(fr.timestamp_us),
                        "ego_to_world": np.asarray(fr.ego_to_world, dtype=float).tolist(),
                        "images": dict(fr.images)} for fr in frames],
        }

    def set_annotations(self, annotations: dict) -> None:
        self._annotations = {"format": ANNOTATIONS_FORMAT,
                             "frames": {tok: [_box_json(b) for b in boxes] for tok, boxes in annotations.items()}}

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            assert self._scene is not None, "SceneWriter: set_scene() was never called"
            (self._tmp / "scene.json").write_text(json.dumps(self._scene, indent=1))
            if self._annotations is not None:
                (self._tmp / "annotations.json").write_text(json.dumps(self._annotations, indent=1))
        return self._ctx.__exit__(exc_type, exc, tb)
