"""The validating reader of scene directories: scene.json, annotations.json and each image's header."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.core.errors import InputError
from runtime.core.fields import ROOT_FIELD, Fields, key_name
from runtime.core.strict_json import load_json
from runtime.scenes.images import check_image_file
from runtime.scenes.nuscenes_names import TRACKING_CLASSES
from runtime.scenes.scene import (
    ANNOTATIONS_FORMAT,
    IMAGE_SUFFIXES,
    MAX_IMAGE_PIXELS,
    MAX_IMAGE_SIDE,
    MAX_PATH_BYTES,
    SCENE_FORMATS,
    Box,
    Camera,
    Frame,
    Scene,
)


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
            check_image_file(root / rel, field, cameras[cam])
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
    fmt = f.get(data, "format", "")
    if fmt not in SCENE_FORMATS:
        f.fail("format", f"unknown format {fmt!r}, expected one of {list(SCENE_FORMATS)}")
    v1 = fmt == SCENE_FORMATS[0]
    f.no_extra(data, {"format", "name", "cameras", "frames"} | (set() if v1 else {"lidar_to_ego"}), "")
    lidar_to_ego = None if v1 else f.rigid(f.get(data, "lidar_to_ego", ""), "lidar_to_ego")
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
    return Scene(root, name, cameras, frames, annotations, lidar_to_ego)
