"""Preprocessing: intrinsics scaling by hand, projection invariance under resizing, image layout and order."""

import dataclasses

import numpy as np
import pytest

from runtime.core import geometry as g
from runtime.core.errors import InputError
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.preprocess import camera_order, ego_to_img, preprocess_frame, resize_image, scaled_intrinsic

# OpenCV camera axes (x right, y down, z forward) expressed in the ego frame (x forward, y left, z up)
CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
K = np.array([[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]])


def camera(name="CAM_FRONT", yaw=0.0, width=1600, height=900, intrinsic=K):
    cam_to_ego = g.make_transform(g.yaw_to_matrix(yaw) @ CAM_AXES, [1.5, 0.0, 1.6])
    return Camera(name, width, height, intrinsic, cam_to_ego)


def project(p, point):
    uvd = p @ np.append(point, 1.0)  # [4]
    return uvd[:2] / uvd[2]


def test_scaled_intrinsic_by_hand():
    k = scaled_intrinsic(K, 1600, 900, 352, 192)
    np.testing.assert_allclose(k, [[220.0, 0.0, 176.0], [0.0, 1000 * 192 / 900, 96.0], [0, 0, 1]], atol=1e-12)


def test_ego_to_img_projects_the_camera_axis_to_the_principal_point():
    cam = camera()
    np.testing.assert_allclose(project(ego_to_img(cam, 1600, 900), [11.5, 0.0, 1.6]), [800.0, 450.0], atol=1e-9)
    # 1 m to the ego's left at 10 m depth is 100 px left of centre (fx = 1000)
    np.testing.assert_allclose(project(ego_to_img(cam, 1600, 900), [11.5, 1.0, 1.6]), [700.0, 450.0], atol=1e-9)


def test_point_lands_on_same_relative_pixel_after_resize():
    k = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    cam = camera(yaw=0.3, intrinsic=k)
    points = np.array([[20.0, 3.0, 0.5], [8.0, 2.5, -1.0], [40.0, 0.0, 3.0]])
    for p in points:
        u, v = project(ego_to_img(cam, 1600, 900), p)
        u2, v2 = project(ego_to_img(cam, 352, 192), p)
        np.testing.assert_allclose([u2 / 352, v2 / 192], [u / 1600, v / 900], atol=1e-12)


def test_resize_uses_area_averaging_when_shrinking():
    row = np.tile(np.array([255, 0, 0, 0], np.uint8), 4)  # 16 columns
    img = np.repeat(np.repeat(row[None, :, None], 4, axis=0), 3, axis=2)  # [4, 16, 3]
    small = resize_image(img, 4, 1)
    np.testing.assert_array_equal(small, np.full((1, 4, 3), 64, np.uint8))  # 255 / 4, not a sampled 0 or 255
    assert resize_image(img, 16, 4) is img


def write_scene(path, cams, frames_colors, size=(64, 36)):
    """frames_colors[f][v]: BGR colour of camera v in frame f, images as lossless PNG."""
    width, height = size
    cameras = {c.name: c for c in cams}
    frames = []
    with SceneWriter(path) as w:
        for f, colors in enumerate(frames_colors):
            images = {}
            for c, color in zip(cams, colors):
                images[c.name] = w.write_image(f"img/{f}_{c.name}.png",
                                               np.full((height, width, 3), color, np.uint8))
            frames.append(Frame(f"tok{f}", 1000 + 500000 * f, np.eye(4), images))
        w.set_scene("tiny", cameras, frames)
    return read_scene(path)


def six_cameras(width=64, height=36):
    k = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]])
    yaws = [0.0, -1.0, 1.0, np.pi, 2.0, -2.0]
    return [camera(n, y, width, height, k) for n, y in zip(CAMERA_NAMES, yaws)]


CONFIG = {"num_cams": 6, "image_width": 32, "image_height": 16}


def test_preprocess_frame_layout(tmp_path):
    cams = six_cameras()
    colors = [(10 * v, 100, 200 + v) for v in range(6)]  # BGR
    scene = write_scene(tmp_path / "s", cams, [colors])
    images, proj = preprocess_frame(scene, scene.frames[0], CONFIG)
    assert images.dtype == np.uint8 and images.shape == (6, 16, 32, 3)
    assert proj.dtype == np.float32 and proj.shape == (6, 4, 4)
    for v, (b, gr, r) in enumerate(colors):
        np.testing.assert_array_equal(images[v], np.broadcast_to([r, gr, b], (16, 32, 3)))  # RGB
        np.testing.assert_allclose(proj[v], ego_to_img(cams[v], 32, 16), rtol=1e-6)
    assert camera_order(scene) == list(CAMERA_NAMES)


def test_a_nuscenes_rig_is_fed_in_canonical_order_whatever_the_file_order(tmp_path):
    cams = six_cameras()[::-1]  # scene.json lists CAM_BACK_RIGHT first
    scene = write_scene(tmp_path / "s", cams, [[(v, v, v) for v in range(6)]])
    images, proj = preprocess_frame(scene, scene.frames[0], CONFIG)
    assert list(scene.cameras) == list(CAMERA_NAMES)[::-1]
    assert camera_order(scene) == list(CAMERA_NAMES)
    np.testing.assert_array_equal(images[:, 0, 0, 0], np.arange(6)[::-1])
    np.testing.assert_allclose(proj[0], ego_to_img(cams[5], 32, 16), rtol=1e-6)


def test_another_rig_keeps_the_file_order(tmp_path):
    cams = [dataclasses.replace(c, name=f"C{5 - v}") for v, c in enumerate(six_cameras())]
    scene = write_scene(tmp_path / "s", cams, [[(v, v, v) for v in range(6)]])
    images, _ = preprocess_frame(scene, scene.frames[0], CONFIG)
    assert camera_order(scene) == ["C5", "C4", "C3", "C2", "C1", "C0"]
    np.testing.assert_array_equal(images[:, 0, 0, 0], np.arange(6))


def test_preprocess_refuses_wrong_camera_count(tmp_path):
    scene = write_scene(tmp_path / "s", six_cameras()[:5], [[(0, 0, 0)] * 5])
    with pytest.raises(InputError) as e:
        preprocess_frame(scene, scene.frames[0], CONFIG)
    assert e.value.field == "cameras"


def test_each_image_is_decoded_once_per_frame(tmp_path, monkeypatch):
    """Reading the scene checks headers only; preprocessing decodes each camera image once (the old code also
    decoded every image while reading the scene). The real decoder runs; the wrapper only counts."""
    import cv2
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: decoded.append(len(buf)) or real(buf, flags))
    cams = six_cameras()
    scene = write_scene(tmp_path / "s", cams, [[(f, v, 0) for v in range(6)] for f in range(3)])
    assert decoded == []
    for frame in scene.frames:
        preprocess_frame(scene, frame, CONFIG)
    assert len(decoded) == 3 * 6
