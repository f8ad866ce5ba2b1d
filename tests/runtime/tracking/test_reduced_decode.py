"""The reduced decode: a JPEG at least twice the model input on both axes (even sides) is decoded by libjpeg at half
size and then resized; anything else, and decode="exact", is decoded whole. Hand-built scenes with textured images,
so that the two paths give different pixels."""

import cv2
import numpy as np
import pytest
from damage import corrupt_jpeg
from test_preprocess import six_cameras

from runtime.core.errors import InputError
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.preprocess import half_decode, model_image, preprocess_frame

CONFIG = {"num_cams": 6, "image_width": 32, "image_height": 16}


def textured_scene(path, width=64, height=36, suffix=".jpg", frames=1):
    cams = six_cameras(width, height)
    rng = np.random.default_rng(7)
    with SceneWriter(path) as w:
        frame_list = []
        for f in range(frames):
            images = {c.name: w.write_image(f"img/{f}_{c.name}{suffix}",
                                            rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
                      for c in cams}
            frame_list.append(Frame(f"tok{f}", 1000 + 500000 * f, np.eye(4), images))
        w.set_scene("textured", {c.name: c for c in cams}, frame_list)
    return read_scene(path)


def by_hand(scene, flag):
    """cv2's own decode with `flag`, then the model's resize and colour order, camera by camera."""
    frame = scene.frames[0]
    return np.stack([model_image(cv2.imdecode(np.fromfile(scene.image_path(frame, cam), np.uint8),
                                              flag | cv2.IMREAD_IGNORE_ORIENTATION), 32, 16)
                     for cam in scene.cameras])


@pytest.mark.parametrize("width, height, decode, half", [
    (800, 450, "reduced", True), (704, 384, "reduced", True),  # exactly twice 352 x 192
    (702, 384, "reduced", False), (704, 382, "reduced", False),  # short of twice on one axis
    (1600, 901, "reduced", False), (1601, 900, "reduced", False),  # an odd side: pixel 2j, 2j+1 would not hold
    (800, 450, "exact", False)])
def test_where_the_half_size_decode_applies(width, height, decode, half):
    cam = six_cameras(width, height)[0]
    assert half_decode(cam, 352, 192, decode) is half


def test_an_unknown_decode_is_a_programming_error():
    with pytest.raises(ValueError, match="decode must be one of"):
        half_decode(six_cameras()[0], 32, 16, "fast")


def test_reduced_is_libjpegs_half_size_decode_then_the_resize_and_exact_the_full_decode(tmp_path):
    scene = textured_scene(tmp_path / "s")
    reduced, proj_r = preprocess_frame(scene, scene.frames[0], CONFIG, decode="reduced")
    exact, proj_e = preprocess_frame(scene, scene.frames[0], CONFIG, decode="exact")
    np.testing.assert_array_equal(reduced, by_hand(scene, cv2.IMREAD_REDUCED_COLOR_2))
    np.testing.assert_array_equal(exact, by_hand(scene, cv2.IMREAD_COLOR))
    assert not np.array_equal(reduced, exact)
    np.testing.assert_array_equal(proj_r, proj_e)  # the same field of view: the intrinsics do not change
    np.testing.assert_array_equal(preprocess_frame(scene, scene.frames[0], CONFIG)[0], reduced)  # the default


def test_the_reduced_decode_gives_the_same_bytes_in_one_thread_or_six(tmp_path):
    scene = textured_scene(tmp_path / "s")
    one = preprocess_frame(scene, scene.frames[0], CONFIG, threads=1, decode="reduced")[0]
    six = preprocess_frame(scene, scene.frames[0], CONFIG, threads=6, decode="reduced")[0]
    np.testing.assert_array_equal(one, six)


def test_images_under_twice_the_input_and_pngs_are_decoded_whole_either_way(tmp_path):
    small = textured_scene(tmp_path / "small", width=62)  # 62 < 2 x 32
    png = textured_scene(tmp_path / "png", suffix=".png")  # PNG has no DCT scaling
    for scene in (small, png):
        np.testing.assert_array_equal(preprocess_frame(scene, scene.frames[0], CONFIG, decode="reduced")[0],
                                      preprocess_frame(scene, scene.frames[0], CONFIG, decode="exact")[0])


@pytest.mark.parametrize("threads", [1, 6])
def test_a_corrupt_jpeg_is_refused_by_the_reduced_decode_too(tmp_path, threads):
    scene = textured_scene(tmp_path / "s", width=256, height=128)
    path = scene.image_path(scene.frames[0], "CAM_BACK")
    corrupt_jpeg(path)
    with pytest.raises(InputError) as e:
        preprocess_frame(scene, scene.frames[0], CONFIG, threads=threads, decode="reduced")
    assert e.value.file == str(path) and e.value.field == "frames[0].images.CAM_BACK"
    assert e.value.problem.startswith("image data is corrupt (Corrupt JPEG data")
