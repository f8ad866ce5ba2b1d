"""Scene directories in format startrack.scene/1 (+ startrack.annotations/1): a validating reader and an atomic writer."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.atomic_io import atomic_dir
from runtime.errors import InputError
from runtime.fields import (ROOT_FIELD, Fields, key_name, load_json, open_regular_file, printable,
                            read_regular_file)
from runtime.image_header import ImageHeaderError, captured_stderr, image_header
from runtime.model_config import TRACKING_CLASSES

SCENE_FORMAT = "startrack.scene/1"
ANNOTATIONS_FORMAT = "startrack.annotations/1"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Declared image sizes are bounded before any file is read: a small PNG can declare 20000x20000 and cost
# gigabytes once decoded. 8192 a side and 40 megapixels hold any automotive camera (nuScenes: 1600x900).
MAX_IMAGE_SIDE = 8192
MAX_IMAGE_PIXELS = 40_000_000
MAX_PATH_BYTES = 4095  # PATH_MAX less its NUL; each name at most 255 bytes (NAME_MAX)
# The stored pixel grid is what the intrinsics describe, and what the header declares: an EXIF rotation
# would make the decoded size differ from both.
_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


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

    def image_field(self, frame: Frame, cam: str) -> str:
        """The field naming this image in scene.json: frames[i].images.CAM."""
        i = next((i for i, fr in enumerate(self.frames) if fr is frame or fr.token == frame.token), None)
        return f"frames[{i}].images.{key_name(cam)}"


def _read_camera(f: Fields, name: str, c) -> Camera:
    where = f"cameras.{key_name(name)}"
    c = f.mapping(c, where)
    f.no_extra(c, {"width", "height", "intrinsic", "cam_to_ego"}, where)
    width = f.integer(f.get(c, "width", where), f"{where}.width", minimum=1, maximum=MAX_IMAGE_SIDE)
    height = f.integer(f.get(c, "height", where), f"{where}.height", minimum=1, maximum=MAX_IMAGE_SIDE)
    if width * height > MAX_IMAGE_PIXELS:
        f.fail(where, f"{width}x{height} is {width * height / 1e6:.1f} megapixels, "
                      f"at most {MAX_IMAGE_PIXELS / 1e6:g} allowed")
    k = f.array(f.get(c, "intrinsic", where), f"{where}.intrinsic", (3, 3))
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        f.fail(f"{where}.intrinsic", "focal lengths must be positive")
    if not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
        f.fail(f"{where}.intrinsic", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if not (0 < k[0, 2] < width and 0 < k[1, 2] < height):
        f.fail(f"{where}.intrinsic", f"principal point ({k[0, 2]:g}, {k[1, 2]:g}) outside the {width}x{height} image")
    return Camera(name, width, height, k, f.rigid(f.get(c, "cam_to_ego", where), f"{where}.cam_to_ego"))


def _read_frame(f: Fields, i: int, fr, root: Path, cameras: dict, check_images: bool) -> Frame:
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
        field = f"{where}.images.{key_name(cam)}"
        _image_path(f, field, root, resolved_root, rel)
        if check_images:
            _check_image_file(root / rel, field, cameras[cam])
    return Frame(token, ts, pose, dict(images))


def _image_path(f: Fields, field: str, root: Path, resolved_root: Path, rel) -> Path:
    """The resolved path of an image named in scene.json: relative, inside the scene directory, a plain file."""
    f.string(rel, field)
    if not rel.isprintable():
        f.fail(field, f"path {rel!r} holds a control character")
    encoded = os.fsencode(rel)
    if len(encoded) > MAX_PATH_BYTES or any(len(part) > 255 for part in encoded.split(b"/")):
        f.fail(field, f"path of {len(encoded)} bytes is too long (a name holds 255 bytes, a path {MAX_PATH_BYTES})")
    if Path(rel).is_absolute():
        f.fail(field, f"absolute path {rel!r}; image paths are relative to the scene directory")
    try:
        p = (root / rel).resolve()
    except RuntimeError:  # Python 3.11 raises it for a symlink loop
        f.fail(field, f"path {rel!r} runs into a symlink loop")
    except OSError as e:
        f.fail(field, f"cannot resolve path {rel!r}: {e.strerror}")
    if resolved_root not in p.parents:
        f.fail(field, f"path {rel!r} leaves the scene directory")
    if p.suffix.lower() not in IMAGE_SUFFIXES:
        f.fail(field, f"{rel!r} is not a JPEG or PNG file name")
    try:
        found = p.is_file()
    except OSError as e:
        f.fail(field, f"cannot look up image {rel!r}: {e.strerror}")
    if not found:
        f.fail(field, f"image {rel!r} not found")
    return p


def _check_image_file(path: Path, field: str, camera: Camera) -> None:
    """Read only the image's header: the format by its magic bytes and the size, against the declared one."""
    with open_regular_file(path, field) as fh:
        def read(offset: int, n: int) -> bytes:
            fh.seek(offset)
            return fh.read(n)
        try:
            _check_header(path, field, read, camera)
        except OSError as e:
            raise InputError(path, field, f"cannot read image: {e.strerror}") from None


def _check_header(path: Path, field: str, read, camera: Camera) -> str:
    """-> "JPEG" or "PNG"; refuses another format, a corrupt header, or a size other than the declared one."""
    try:
        kind, width, height = image_header(read)
    except ImageHeaderError as e:
        raise InputError(path, field, str(e)) from None
    if (width, height) != (camera.width, camera.height):
        raise InputError(path, field, f"image is {width}x{height}, scene.json declares {camera.width}x{camera.height}")
    return kind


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
    data = f.mapping(load_json(path), ROOT_FIELD)
    f.no_extra(data, {"format", "frames"}, "")
    fmt = f.get(data, "format", "")
    if fmt != ANNOTATIONS_FORMAT:
        f.fail("format", f"unknown format {fmt!r}, expected {ANNOTATIONS_FORMAT!r}")
    frames = f.mapping(f.get(data, "frames", ""), "frames")
    known = set(tokens)
    for token in frames:
        if token not in known:
            f.fail(f"frames.{key_name(token)}", "names a frame that is not in scene.json")
    out = {}
    for token in tokens:
        boxes = frames.get(token, [])
        if not isinstance(boxes, list):
            f.fail(f"frames.{key_name(token)}", "expected a list of boxes")
        out[token] = [_read_box(f, f"frames.{key_name(token)}[{j}]", b) for j, b in enumerate(boxes)]
    return out


def read_scene(path: str | Path, check_images: bool = True) -> Scene:
    """Read and validate a scene directory; with check_images every image's header is read: really JPEG or PNG,
    of the declared size. Images are decoded only by load_image, once per use."""
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "directory", "not a scene directory")
    file = root / "scene.json"
    f = Fields(file)
    data = f.mapping(load_json(file), ROOT_FIELD)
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
    frames = [_read_frame(f, i, fr, root, cameras, check_images) for i, fr in enumerate(frames_raw)]
    seen = set()
    for i, fr in enumerate(frames):
        if fr.token in seen:
            f.fail(f"frames[{i}].token", f"duplicate token {fr.token!r}")
        seen.add(fr.token)
        if i and fr.timestamp_us <= frames[i - 1].timestamp_us:
            f.fail(f"frames[{i}].timestamp_us", "timestamps must increase strictly")
    ann_path = root / "annotations.json"
    present = ann_path.exists() or ann_path.is_symlink()  # a dangling link is reported, not taken for absence
    annotations = _read_annotations(ann_path, [fr.token for fr in frames]) if present else None
    return Scene(root, name, cameras, frames, annotations)


def _read_checked(scene: Scene, frame: Frame, cam: str) -> tuple[Path, str, bytes, str]:
    """-> (path, field, file bytes, "JPEG" | "PNG"), the header checked (format and the declared size)."""
    path = scene.image_path(frame, cam)
    field = scene.image_field(frame, cam)
    data = read_regular_file(path, field)
    return path, field, data, _check_header(path, field, lambda offset, n: data[offset:offset + n],
                                            scene.cameras[cam])


def _decode(data: bytes) -> np.ndarray | None:
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _IMREAD_FLAGS)


def decode_image_unchecked(scene: Scene, frame: Frame, cam: str) -> np.ndarray | None:
    """load_image without its stderr capture, for a caller that holds one around several decodes: the header is
    checked the same way (an InputError), but a decode that fails or disagrees with the header gives None, and
    the decoder's own complaints are left on stderr for the caller to judge (then redo it with load_image)."""
    _, _, data, _ = _read_checked(scene, frame, cam)
    img = _decode(data)
    c = scene.cameras[cam]
    return None if img is None or img.shape[:2] != (c.height, c.width) else img


def load_image(scene: Scene, frame: Frame, cam: str) -> np.ndarray:
    """Decode one camera image as uint8 [H, W, 3] BGR. Its header is checked first (JPEG or PNG, the declared
    size), so nothing larger than the declared size is ever decoded; corrupt data is refused in one line."""
    path, field, data, kind = _read_checked(scene, frame, cam)
    c = scene.cameras[cam]
    # libpng and libjpeg print their own complaints on stderr; they belong in our one line instead.
    with captured_stderr() as messages:
        img = _decode(data)
    lines = [printable(line.strip())[:200] for line in messages.text().splitlines() if line.strip()]
    # libpng's and libjpeg's own words rather than OpenCV's "[ WARN:0@...]" around them
    complaint = next((line for line in lines if not line.startswith("[")), lines[0] if lines else "")
    if img is None:
        raise InputError(path, field, f"image data does not decode ({complaint or 'corrupt ' + kind})")
    if kind == "JPEG" and ("Corrupt JPEG data" in complaint or "Premature end" in complaint):
        # libjpeg decodes on past damaged data, filling in grey, and only warns.
        raise InputError(path, field, f"image data is corrupt ({complaint})")
    if img.shape[:2] != (c.height, c.width):  # the header said otherwise: a decoder disagreeing with it
        raise InputError(path, field, f"image decodes to {img.shape[1]}x{img.shape[0]}, its header and "
                                      f"scene.json say {c.width}x{c.height}")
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
