"""`startrack render` and render_frame on hand-placed boxes: projected pixels, depth clipping, BEV placement
under an ego yaw, a readable mp4, and bad input refused with nothing written."""

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.core.errors import InputError
from runtime.core.geometry import make_transform, yaw_to_matrix, yaw_to_quat
from runtime.evaluation.submission import write_submission
from runtime.render.video import clip_to_depth, frame_layout, render_frame, render_video, track_colour
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Frame
from runtime.scenes.synth.rig import make_rig
from runtime.scenes.writer import SceneWriter

ROOT = Path(__file__).resolve().parents[3]
GREY = 128
# The rig of runtime/synth/rig.py at 320x180 is drawn in 388x218 tiles (1600 px wide in all: 3 tiles and a
# 2-tile-high square BEV, 3 * 388 + 436 = 1600); the BEV spans 2 x 55 m over 436 px.
TILE_W, TILE_H, BEV_X, BEV_SIDE = 388, 218, 1164, 436
TILES = {"CAM_FRONT_LEFT": (0, 0), "CAM_FRONT": (388, 0), "CAM_FRONT_RIGHT": (776, 0),
         "CAM_BACK_LEFT": (0, 218), "CAM_BACK": (388, 218), "CAM_BACK_RIGHT": (776, 218)}


def write_scene(path, poses, annotations=None):
    """The synthetic six-camera rig at 320x180 over flat grey lossless images, one frame a pose, 0.5 s apart."""
    cameras = make_rig(320, 180)
    with SceneWriter(path) as w:
        frames = [Frame(f"tok{i}", 1_000_000 + 500_000 * i, pose,
                        {n: w.write_image(f"img/{i}_{n}.png", np.full((180, 320, 3), GREY, np.uint8)) for n in cameras})
                  for i, pose in enumerate(poses)]
        w.set_scene("render-test", cameras, frames)
        if annotations is not None:
            w.set_annotations(annotations)
    return read_scene(path)


def track(token, tracking_id, centre, yaw=0.0, size=(2.0, 4.0, 1.6), velocity=(0.0, 0.0)):
    return {"sample_token": token, "translation": list(centre), "size": list(size),
            "rotation": yaw_to_quat(yaw).tolist(), "velocity": list(velocity), "tracking_id": tracking_id,
            "tracking_name": "car", "tracking_score": 0.9}


def tile(img, cam):
    x, y = TILES[cam]
    return img[y:y + TILE_H, x:x + TILE_W]


def mask_of(img, colour):
    return np.all(img == np.array(colour, np.uint8), axis=-1)


def front_pixel(x, y, z, hfov=70.0, cam=(1.70, 0.00, 1.51)):
    """Ego point -> pixel of the CAM_FRONT tile, by hand: camera x = -ego y, y = -ego z, z = ego x; the 320x180
    intrinsics (f = 160 / tan(hfov / 2), centre (160, 90)) scaled to the 388x218 tile."""
    f = 160.0 / math.tan(math.radians(hfov / 2))
    depth = x - cam[0]
    u = (f * -(y - cam[1]) / depth + 160.0) * TILE_W / 320
    v = (f * -(z - cam[2]) / depth + 90.0) * TILE_H / 180
    return round(u), round(v)


@pytest.fixture(scope="module")
def ego_scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("render") / "scene", [np.eye(4)])


def test_layout_is_three_by_two_tiles_beside_a_square_bev(ego_scene):
    layout = frame_layout(ego_scene)
    assert (layout.width, layout.height, layout.tile_width, layout.tile_height) == (1600, 436, TILE_W, TILE_H)
    assert layout.tiles == TILES
    assert (layout.bev_x, layout.bev_y, layout.bev_side) == (BEV_X, 0, BEV_SIDE)


def test_box_ahead_draws_at_its_projected_pixels_in_the_front_tile_only(ego_scene):
    frame = ego_scene.frames[0]
    img = render_frame(ego_scene, frame, [track(frame.token, "7", (12.0, 0.0, 0.8))])
    assert img.shape == (436, 1600, 3) and img.dtype == np.uint8
    colour = track_colour("7")
    front = mask_of(tile(img, "CAM_FRONT"), colour)
    # The face toward the camera is x = 10 m: its bottom corners (y = +-1) and the middle of its bottom edge.
    for point in ((10.0, 1.0, 0.0), (10.0, -1.0, 0.0), (10.0, 0.0, 0.0)):
        u, v = front_pixel(*point)
        assert front[v, u], point
    assert front.sum() > 200
    for cam in ("CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"):
        assert not mask_of(tile(img, cam), colour).any(), cam


def test_box_behind_the_ego_appears_in_the_back_tile_only(ego_scene):
    frame = ego_scene.frames[0]
    img = render_frame(ego_scene, frame, [track(frame.token, "behind", (-12.0, 0.0, 0.8))])
    colour = track_colour("behind")
    back = mask_of(tile(img, "CAM_BACK"), colour)
    # The box's front face (x = -10 m) faces CAM_BACK (at x = 0.03, z = 1.58, 110 degree FOV, looking along -x):
    # the middle of its bottom edge is straight below the image centre.
    f = 160.0 / math.tan(math.radians(55.0))
    u, v = round(160.0 * TILE_W / 320), round((f * 1.58 / 10.03 + 90.0) * TILE_H / 180)
    assert back[v, u]
    assert back.sum() > 200
    for cam in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"):
        assert not mask_of(tile(img, cam), colour).any(), cam


def test_clip_to_depth_cuts_each_segment_at_the_near_plane():
    a = np.array([[0.0, 0.0, -1.0], [1.0, 1.0, 2.0], [0.0, 0.0, -3.0]])
    b = np.array([[2.0, 4.0, 1.0], [3.0, 5.0, 4.0], [1.0, 1.0, -1.0]])
    keep, a2, b2 = clip_to_depth(a, b, near=0.1)
    assert keep.tolist() == [True, True, False]
    np.testing.assert_allclose(a2[0], [1.1, 2.2, 0.1])  # t = (0.1 + 1) / 2 along a -> b
    np.testing.assert_allclose(b2[0], b[0])
    np.testing.assert_allclose(np.stack([a2[1], b2[1]]), np.stack([a[1], b[1]]))  # wholly in front: unchanged


def test_box_straddling_the_camera_plane_draws_only_its_front_part(ego_scene):
    """A 10 m truck beside the ego spans CAM_FRONT's depth -5..5 m. Its part in front (x right of the camera)
    projects right of the image centre; projected unclipped, the part behind would land on the left half."""
    frame = ego_scene.frames[0]
    img = render_frame(ego_scene, frame, [track(frame.token, "side", (1.7, -3.0, 0.8), size=(2.0, 10.0, 1.6)),
                                          track(frame.token, "around", (0.0, 0.0, 1.0), size=(6.0, 12.0, 4.0))])
    front = mask_of(tile(img, "CAM_FRONT"), track_colour("side"))
    assert front.sum() > 100
    assert np.nonzero(front)[1].min() > TILE_W // 2
    # The near end is cut at depth 0.1 m, the far end (x = 6.7 m) shows at its projected pixel.
    u, v = front_pixel(6.7, -2.0, 0.0)
    assert front[v, u]


def test_bev_places_the_track_relative_to_the_yawed_ego(tmp_path):
    """Ego at (100, 50) heading +y (yaw 90 deg); a track 20 m ahead and 8 m to its left, at world (92, 70)."""
    pose = make_transform(yaw_to_matrix(math.pi / 2), [100.0, 50.0, 0.0])
    gt = Box("gt0", "car", np.array([100.0, 40.0, 0.8]), np.array([2.0, 4.0, 1.6]), yaw_to_quat(math.pi / 2),
             np.zeros(2), 5)  # 10 m behind the ego
    scene = write_scene(tmp_path / "scene", [pose], {"tok0": [gt]})
    frame = scene.frames[0]
    img = render_frame(scene, frame, [track(frame.token, "bev", (92.0, 70.0, 0.8), yaw=math.pi / 2)],
                       scene.annotations["tok0"])
    bev = img[:, BEV_X:BEV_X + BEV_SIDE]
    hit = mask_of(bev, track_colour("bev"))
    scale = BEV_SIDE / 110.0  # px per metre; forward is up, left is left, the ego at the centre (218, 218)
    u, v = round(218 - 8.0 * scale), round(218 - 20.0 * scale)  # (186, 139)
    assert hit[v, u]  # the heading tick starts at the centre ...
    assert hit[round(218 - 21.0 * scale), u]  # ... and points forward (the box faces the ego's heading)
    assert hit[round(218 - 20.0 * scale), round(218 - 7.0 * scale)]  # right side of the 2 m wide footprint
    assert not hit[round(218 + 8.0 * scale) - 5:round(218 + 8.0 * scale) + 6,
                   round(218 - 20.0 * scale) - 5:round(218 - 20.0 * scale) + 6].any()  # where ignoring the yaw puts it
    # Ground truth 10 m behind: its back edge, 12 m behind the ego, in grey.
    assert mask_of(bev, (150, 150, 150))[round(218 + 12.0 * scale), 218]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "runtime", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module")
def moving_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("render_cli")
    poses = [make_transform(yaw_to_matrix(0.1 * i), [2.0 * i, 0.0, 0.0]) for i in range(3)]
    scene = write_scene(root / "scene", poses)
    results = {fr.token: [track(fr.token, "1", (15.0 + i, 2.0, 0.8), velocity=(2.0, 0.0))]
               for i, fr in enumerate(scene.frames)}
    results["tok1"] = []
    return root, scene, results


def read_video(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def test_cli_writes_a_readable_mp4(moving_scene, tmp_path):
    root, scene, results = moving_scene
    write_submission(tmp_path / "tracks.json", results)
    out = tmp_path / "video" / "tracks.mp4"
    r = cli("render", "--scene", str(scene.root), "--tracks", str(tmp_path / "tracks.json"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    frames = read_video(out)
    assert len(frames) == 3
    assert frames[0].shape == (436, 1600, 3)
    assert sorted(p.name for p in out.parent.iterdir()) == ["tracks.mp4"]  # no temp file left beside it

    part = tmp_path / "part.mp4"
    r = cli("render", "--scene", str(scene.root), "--tracks", str(tmp_path / "tracks.json"), "--out", str(part),
            "--frames", "1:", "--fps", "5", "--no-gt")
    assert r.returncode == 0, r.stderr
    assert len(read_video(part)) == 2


def _drop_frame(results):
    return {k: v for k, v in results.items() if k != "tok1"}


def _bad_score(results):
    bad = json.loads(json.dumps(results))
    bad["tok2"][0]["tracking_score"] = 1.5
    return bad


@pytest.mark.parametrize("spoil, field", [(_drop_frame, "results.tok1"),
                                          (_bad_score, "results.tok2[0].tracking_score")])
def test_cli_refuses_bad_tracks_in_one_line_and_writes_nothing(moving_scene, tmp_path, spoil, field):
    root, scene, results = moving_scene
    tracks = tmp_path / "tracks.json"
    tracks.write_text(json.dumps({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                           "use_map": False, "use_external": False}, "results": spoil(results)}))
    out = tmp_path / "out" / "video.mp4"
    r = cli("render", "--scene", str(scene.root), "--tracks", str(tracks), "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], r.stderr
    assert not out.parent.exists() or not any(out.parent.iterdir())


def copy_scene(scene, target):
    for p in scene.root.rglob("*"):
        if p.is_file():
            dest = target / p.relative_to(scene.root)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(p.read_bytes())
    return target


def test_cli_refuses_a_corrupt_image_in_one_line_and_writes_nothing(moving_scene, tmp_path):
    root, scene, results = moving_scene
    broken = copy_scene(scene, tmp_path / "scene")
    (broken / scene.frames[2].images["CAM_BACK"]).write_bytes(b"not an image")
    write_submission(tmp_path / "tracks.json", results)
    out = tmp_path / "out" / "video.mp4"
    r = cli("render", "--scene", str(broken), "--tracks", str(tmp_path / "tracks.json"), "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "CAM_BACK" in lines[0], r.stderr
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_an_image_failing_mid_video_leaves_no_partial_file(moving_scene, tmp_path):
    """Frames 0 and 1 are written before frame 2's image fails to decode: the temp file must go too."""
    root, scene, results = moving_scene
    broken = read_scene(copy_scene(scene, tmp_path / "scene"), check_images=False)
    (broken.root / scene.frames[2].images["CAM_BACK"]).write_bytes(b"not an image")
    out = tmp_path / "out" / "video.mp4"
    with pytest.raises(InputError) as e:
        render_video(broken, results, out)
    assert e.value.field == "frames[2].images.CAM_BACK"
    assert sorted(p.name for p in out.parent.iterdir()) == []


@pytest.mark.parametrize("extra, out_name, field", [(["--frames", "3:"], "video.mp4", "--frames"),
                                                    (["--frames", "a:b"], "video.mp4", "--frames"),
                                                    (["--fps", "0"], "video.mp4", "--fps"),
                                                    ([], "video.avi", "--out")])
def test_cli_refuses_bad_options_in_one_line(moving_scene, tmp_path, extra, out_name, field):
    root, scene, results = moving_scene
    write_submission(tmp_path / "tracks.json", results)
    r = cli("render", "--scene", str(scene.root), "--tracks", str(tmp_path / "tracks.json"),
            "--out", str(tmp_path / "out" / out_name), *extra)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], r.stderr
    assert not (tmp_path / "out").exists()
