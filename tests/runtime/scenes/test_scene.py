"""The scene reader refuses every kind of bad input with an error naming the file and the field."""

import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.core.errors import InputError
from runtime.scenes.images import load_image
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter

CAMS = ("CAM_FRONT", "CAM_BACK")
W, H = 32, 24


def _write(root: Path, n_frames: int = 3) -> Path:
    k = np.array([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    cam_to_ego = np.array([[0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, 1.6], [0, 0, 0, 1.0]])
    cameras = {c: Camera(c, W, H, k, cam_to_ego) for c in CAMS}
    frames, ann = [], {}
    with SceneWriter(root) as w:
        for i in range(n_frames):
            imgs = {c: w.write_image(f"img/{i}_{c}.png", np.full((H, W, 3), 10 * i, np.uint8)) for c in CAMS}
            pose = np.eye(4)
            pose[0, 3] = i
            frames.append(Frame(f"tok{i}", 1_000_000 + 500_000 * i, pose, imgs))
            ann[f"tok{i}"] = [Box("inst-a", "car", np.array([5.0 + i, 0, 0.8]), np.array([1.9, 4.6, 1.7]),
                                  np.array([1.0, 0, 0, 0]), np.array([2.0, 0]), 100)]
        w.set_scene("unit", cameras, frames)
        w.set_annotations(ann)
    return root


@pytest.fixture
def scene_dir(tmp_path):
    return _write(tmp_path / "scene")


def _edit(path: Path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _expect(scene_dir, file: str, field: str, words: str):
    with pytest.raises(InputError) as e:
        read_scene(scene_dir)
    assert e.value.file == str(scene_dir / file)
    assert e.value.field == field
    assert words in e.value.problem


def test_valid_scene_round_trips(scene_dir):
    s = read_scene(scene_dir)
    assert s.name == "unit" and list(s.cameras) == list(CAMS)
    assert [f.token for f in s.frames] == ["tok0", "tok1", "tok2"]
    assert s.frames[2].ego_to_world[0, 3] == 2.0
    box = s.annotations["tok1"][0]
    assert box.instance == "inst-a" and box.translation.tolist() == [6.0, 0, 0.8] and box.num_pts == 100
    assert load_image(s, s.frames[1], "CAM_BACK")[0, 0].tolist() == [10, 10, 10]


def test_writer_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "half"
    with pytest.raises(RuntimeError):
        with SceneWriter(target) as w:
            w.write_image("a.png", np.zeros((4, 4, 3), np.uint8))
            raise RuntimeError("crash")
    assert not target.exists() and list(tmp_path.iterdir()) == []


def test_unknown_format_version(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d.update(format="startrack.scene/3"))
    _expect(scene_dir, "scene.json", "format", "unknown format 'startrack.scene/3'")


def test_the_writer_writes_version_2_with_the_lidar_extrinsic(scene_dir):
    data = json.loads((scene_dir / "scene.json").read_text())
    assert data["format"] == "startrack.scene/2"
    assert data["lidar_to_ego"] == np.eye(4).tolist()
    assert np.array_equal(read_scene(scene_dir).lidar_to_ego, np.eye(4))


def test_a_version_1_scene_is_still_read_without_a_lidar(scene_dir):
    def to_v1(d):
        d.update(format="startrack.scene/1")
        d.pop("lidar_to_ego")
    _edit(scene_dir / "scene.json", to_v1)
    scene = read_scene(scene_dir)
    assert scene.lidar_to_ego is None and len(scene.frames) == 3


def test_version_1_has_no_lidar_field(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d.update(format="startrack.scene/1"))
    _expect(scene_dir, "scene.json", "lidar_to_ego", "unknown field")


def test_version_2_needs_a_rigid_lidar_extrinsic(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d.pop("lidar_to_ego"))
    _expect(scene_dir, "scene.json", "lidar_to_ego", "missing")
    _edit(scene_dir / "scene.json", lambda d: d.update(lidar_to_ego=np.diag([2.0, 1, 1, 1]).tolist()))
    _expect(scene_dir, "scene.json", "lidar_to_ego", "rotation part is not orthonormal")


def test_invalid_json(scene_dir):
    (scene_dir / "scene.json").write_text("{\"format\": ")
    _expect(scene_dir, "scene.json", "json", "invalid JSON")


def test_missing_field(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][1].pop("ego_to_world"))
    _expect(scene_dir, "scene.json", "frames[1].ego_to_world", "missing")


def test_wrong_type(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_FRONT"].update(width="32"))
    _expect(scene_dir, "scene.json", "cameras.CAM_FRONT.width", "expected an integer")


def test_unknown_field(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][0].update(speed=3))
    _expect(scene_dir, "scene.json", "frames[0].speed", "unknown field")


def test_nan_pose(scene_dir):
    text = (scene_dir / "scene.json").read_text()
    data = json.loads(text)
    data["frames"][2]["ego_to_world"][0][3] = float("nan")
    (scene_dir / "scene.json").write_text(json.dumps(data))  # json writes NaN, which Python's reader accepts
    _expect(scene_dir, "scene.json", "frames[2].ego_to_world", "NaN")


def test_non_orthonormal_rotation(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][0]["ego_to_world"][0].__setitem__(0, 2.0))
    _expect(scene_dir, "scene.json", "frames[0].ego_to_world", "orthonormal")


def test_reflection_is_refused(scene_dir):
    def flip(d):
        d["cameras"]["CAM_BACK"]["cam_to_ego"][0][2] = -1  # det -1: a mirror, not a rotation
    _edit(scene_dir / "scene.json", flip)
    _expect(scene_dir, "scene.json", "cameras.CAM_BACK.cam_to_ego", "determinant +1")


def test_bad_intrinsics(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_FRONT"]["intrinsic"][0].__setitem__(0, -5))
    _expect(scene_dir, "scene.json", "cameras.CAM_FRONT.intrinsic", "focal lengths")
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_FRONT"]["intrinsic"][0].__setitem__(0, 20))
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_FRONT"]["intrinsic"][0].__setitem__(2, 500))
    _expect(scene_dir, "scene.json", "cameras.CAM_FRONT.intrinsic", "principal point")


def test_timestamps_must_increase(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][2].update(timestamp_us=d["frames"][1]["timestamp_us"]))
    _expect(scene_dir, "scene.json", "frames[2].timestamp_us", "increase strictly")


def test_duplicate_token(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][1].update(token="tok0"))
    _expect(scene_dir, "scene.json", "frames[1].token", "duplicate")


def test_missing_image(scene_dir):
    (scene_dir / "img" / "1_CAM_BACK.png").unlink()
    _expect(scene_dir, "scene.json", "frames[1].images.CAM_BACK", "not found")


def test_corrupt_image_data_is_one_line_naming_frames_i(scene_dir, capfd):
    """A PNG with a valid header and a damaged IDAT chunk: read_scene reads headers only and accepts it;
    decoding refuses it naming frames[i] (not the token), and libpng's own line never reaches stderr."""
    png = (scene_dir / "img" / "1_CAM_FRONT.png").read_bytes()
    idat = png.index(b"IDAT")
    (scene_dir / "img" / "1_CAM_FRONT.png").write_bytes(png[:idat + 6] + bytes([png[idat + 6] ^ 0xFF]) + png[idat + 7:])
    scene = read_scene(scene_dir)
    with pytest.raises(InputError) as e:
        load_image(scene, scene.frames[1], "CAM_FRONT")
    assert e.value.file == str(scene_dir / "img" / "1_CAM_FRONT.png")
    assert e.value.field == "frames[1].images.CAM_FRONT"
    assert e.value.problem.startswith("image data does not decode (libpng error: IDAT: ")  # libpng's words
    assert capfd.readouterr().err == ""


def test_corrupt_jpeg_data_is_refused_not_decoded_grey(tmp_path):
    """libjpeg decodes on past damaged entropy data, fills in grey and only warns: that is refused too."""
    rng = np.random.default_rng(0)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    data = bytearray(buf.tobytes())
    sos = data.index(b"\xff\xda")
    for i in range(sos + 40, len(data) - 10, 37):
        data[i] ^= 0x55
    scene_dir = _write(tmp_path / "scene", n_frames=1)
    (scene_dir / "img" / "0_CAM_BACK.png").write_bytes(bytes(data))  # a JPEG under a .png name is fine
    scene = read_scene(scene_dir)
    with pytest.raises(InputError) as e:
        load_image(scene, scene.frames[0], "CAM_BACK")
    assert e.value.field == "frames[0].images.CAM_BACK"
    assert e.value.problem.startswith("image data is corrupt (Corrupt JPEG data:")


def _png_header(width: int, height: int) -> bytes:
    """A PNG signature and a valid IHDR chunk declaring width x height (8-bit RGB), then no image data."""
    ihdr = b"IHDR" + struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr))


def test_image_size_is_read_from_the_header_before_any_decoding(scene_dir):
    """A decompression bomb declares 20000x20000 in its header: refused by the header's size, whether the scene
    is read with its images checked or the image is loaded later (the old code decoded it first)."""
    bomb = scene_dir / "img" / "2_CAM_BACK.png"
    bomb.write_bytes(_png_header(20000, 20000) + b"\0" * 1000)
    _expect(scene_dir, "img/2_CAM_BACK.png", "frames[2].images.CAM_BACK",
            "image is 20000x20000, scene.json declares 32x24")
    scene = read_scene(scene_dir, check_images=False)
    with pytest.raises(InputError) as e:
        load_image(scene, scene.frames[2], "CAM_BACK")
    assert e.value.problem == "image is 20000x20000, scene.json declares 32x24"


def test_only_jpeg_and_png_are_accepted_whatever_the_name(scene_dir):
    img = cv2.imread(str(scene_dir / "img" / "0_CAM_FRONT.png"))
    (scene_dir / "img" / "0_CAM_FRONT.png").write_bytes(cv2.imencode(".bmp", img)[1].tobytes())
    _expect(scene_dir, "img/0_CAM_FRONT.png", "frames[0].images.CAM_FRONT",
            "not a JPEG or PNG image (the file starts with 42 4d")
    (scene_dir / "img" / "0_CAM_FRONT.png").write_bytes(b"\x89PNG\r\n garbage")  # a damaged signature
    _expect(scene_dir, "img/0_CAM_FRONT.png", "frames[0].images.CAM_FRONT", "not a JPEG or PNG image")
    (scene_dir / "img" / "0_CAM_FRONT.png").write_bytes(cv2.imencode(".jpg", img)[1].tobytes())
    assert read_scene(scene_dir).frames[0].images["CAM_FRONT"] == "img/0_CAM_FRONT.png"  # a JPEG named .png


@pytest.mark.parametrize("width, height, field, words", [
    (8193, 24, "cameras.CAM_FRONT.width", "expected an integer <= 8192, got 8193"),
    (32, 20000, "cameras.CAM_FRONT.height", "expected an integer <= 8192, got 20000"),
    (8000, 6000, "cameras.CAM_FRONT", "8000x6000 is 48.0 megapixels, at most 40 allowed"),
])
def test_declared_image_size_is_bounded(scene_dir, width, height, field, words):
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_FRONT"].update(width=width, height=height))
    _expect(scene_dir, "scene.json", field, words)


@pytest.mark.parametrize("rel, words", [
    ("img/" + "a" * 300 + ".png", "path of 308 bytes is too long"),
    ("img/a\x00.png", "holds a control character"),
    ("img/a\nb.png", "holds a control character"),
])
def test_image_paths_that_the_file_system_cannot_take(scene_dir, rel, words):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][1]["images"].update(CAM_BACK=rel))
    _expect(scene_dir, "scene.json", "frames[1].images.CAM_BACK", words)


def test_image_of_wrong_size(scene_dir):
    cv2.imwrite(str(scene_dir / "img" / "2_CAM_FRONT.png"), np.zeros((H, W + 1, 3), np.uint8))
    with pytest.raises(InputError) as e:
        read_scene(scene_dir)
    assert "33x24" in e.value.problem and "32x24" in e.value.problem


def test_path_leaving_scene_directory(scene_dir, tmp_path):
    shutil.copy(scene_dir / "img" / "0_CAM_FRONT.png", tmp_path / "outside.png")
    _edit(scene_dir / "scene.json", lambda d: d["frames"][0]["images"].update(CAM_FRONT="../outside.png"))
    _expect(scene_dir, "scene.json", "frames[0].images.CAM_FRONT", "leaves the scene directory")


def test_absolute_image_path(scene_dir):
    _edit(scene_dir / "scene.json",
          lambda d: d["frames"][0]["images"].update(CAM_FRONT=str(scene_dir / "img" / "0_CAM_FRONT.png")))
    _expect(scene_dir, "scene.json", "frames[0].images.CAM_FRONT", "absolute path")


def test_cameras_differ_between_frames(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][1]["images"].pop("CAM_BACK"))
    _expect(scene_dir, "scene.json", "frames[1].images", "missing ['CAM_BACK']")


def test_annotation_unknown_frame(scene_dir):
    _edit(scene_dir / "annotations.json", lambda d: d["frames"].update(nope=[]))
    _expect(scene_dir, "annotations.json", "frames.nope", "not in scene.json")


def test_annotation_unknown_class(scene_dir):
    _edit(scene_dir / "annotations.json", lambda d: d["frames"]["tok1"][0].update(category="tram"))
    _expect(scene_dir, "annotations.json", "frames.tok1[0].category", "unknown class 'tram'")


def test_annotation_bad_quaternion(scene_dir):
    _edit(scene_dir / "annotations.json", lambda d: d["frames"]["tok0"][0].update(rotation=[2, 0, 0, 0]))
    _expect(scene_dir, "annotations.json", "frames.tok0[0].rotation", "norm")


def test_annotation_format_version(scene_dir):
    _edit(scene_dir / "annotations.json", lambda d: d.update(format="startrack.annotations/9"))
    _expect(scene_dir, "annotations.json", "format", "unknown format")


def test_annotation_negative_points(scene_dir):
    _edit(scene_dir / "annotations.json", lambda d: d["frames"]["tok2"][0].update(num_pts=-1))
    _expect(scene_dir, "annotations.json", "frames.tok2[0].num_pts", ">= 0")


def test_not_a_directory(tmp_path):
    with pytest.raises(InputError) as e:
        read_scene(tmp_path / "missing")
    assert e.value.field == "directory"


def test_atomic_outputs_get_ordinary_permissions(tmp_path):
    import os

    from runtime.core.atomic_io import write_json_atomic
    write_json_atomic(tmp_path / "a.json", {"x": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~mask
    scene = _write(tmp_path / "s", n_frames=1)
    assert scene.stat().st_mode & 0o777 == 0o777 & ~mask


def _replace(path: Path, old: str, new: str):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_duplicate_key_is_refused(scene_dir, tmp_path):
    _replace(scene_dir / "scene.json", '"name": "unit"', '"name": "unit", "name": "other"')
    _expect(scene_dir, "scene.json", "name", "duplicate key")
    other = _write(tmp_path / "other")
    _replace(other / "annotations.json", '"num_pts": 100', '"num_pts": 100, "num_pts": 0')
    _expect(other, "annotations.json", "frames.tok0[0].num_pts", "duplicate key")


@pytest.mark.parametrize("file", ["scene.json", "annotations.json"])
def test_deep_nesting_is_one_line_not_a_recursion_error(scene_dir, file):
    (scene_dir / file).write_text("[" * 200_000 + "]" * 200_000)
    _expect(scene_dir, file, "json", "nested deeper than 64 levels at line 1")


def test_integers_beyond_64_bits_are_refused(scene_dir, tmp_path):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][1]["ego_to_world"][2].__setitem__(3, "HUGE"))
    _replace(scene_dir / "scene.json", '"HUGE"', "1" + "0" * 400)
    _expect(scene_dir, "scene.json", "frames[1].ego_to_world",
            "[2][3] integer 10000000000000000000... (401 digits) is out of the 64-bit range")
    other = _write(tmp_path / "other")
    _edit(other / "annotations.json", lambda d: d["frames"]["tok1"][0].update(num_pts="HUGE"))
    _replace(other / "annotations.json", '"HUGE"', str(2 ** 63))
    _expect(other, "annotations.json", "frames.tok1[0].num_pts", "out of the 64-bit range")


def test_a_number_must_be_a_json_number_not_a_string(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["cameras"]["CAM_BACK"]["intrinsic"][0].__setitem__(0, "571"))
    _expect(scene_dir, "scene.json", "cameras.CAM_BACK.intrinsic",
            "expected numbers of shape [3, 3]: the string '571' is not a number")


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["cameras"]["CAM_FRONT"]["intrinsic"][0].__setitem__(0, 1e308), "cameras.CAM_FRONT.intrinsic"),
    (lambda d: d["cameras"]["CAM_BACK"]["cam_to_ego"][1].__setitem__(3, -1e308), "cameras.CAM_BACK.cam_to_ego"),
    (lambda d: d["frames"][2]["ego_to_world"][0].__setitem__(3, 1e39), "frames[2].ego_to_world"),
])
def test_numbers_that_overflow_float32_are_refused(scene_dir, edit, field):
    """1e308 is a finite double but inf in float32, the graphs' dtype."""
    _edit(scene_dir / "scene.json", edit)
    _expect(scene_dir, "scene.json", field, "is beyond +-1e+09")


def test_the_top_level_is_named_root(scene_dir, tmp_path):
    (scene_dir / "scene.json").write_text("[]")
    _expect(scene_dir, "scene.json", "<root>", "expected an object, got list")
    other = _write(tmp_path / "other")
    (other / "annotations.json").write_text('"text"')
    _expect(other, "annotations.json", "<root>", "expected an object, got str")


def test_annotations_that_are_a_directory_are_not_a_file(scene_dir):
    (scene_dir / "annotations.json").unlink()
    (scene_dir / "annotations.json").mkdir()
    _expect(scene_dir, "annotations.json", "file", "not a file (a directory)")


def test_annotations_that_are_a_fifo_are_refused_without_blocking(scene_dir):
    (scene_dir / "annotations.json").unlink()
    os.mkfifo(scene_dir / "annotations.json")
    _expect(scene_dir, "annotations.json", "file", "not a regular file")


def test_an_unknown_key_with_a_newline_stays_one_line(scene_dir):
    _edit(scene_dir / "scene.json", lambda d: d["frames"][0].update({"a\nb": 1}))
    with pytest.raises(InputError) as e:
        read_scene(scene_dir)
    assert e.value.field == "frames[0].a\\nb" and "\n" not in str(e.value)
