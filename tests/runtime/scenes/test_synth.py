"""The synthetic world: deterministic bytes, ground truth that matches the pixels, plausible statistics."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from runtime.cli.main import main
from runtime.core.geometry import compose, invert_transform, quat_to_matrix, yaw_to_matrix
from runtime.scenes.images import load_image
from runtime.scenes.nuscenes_names import CAMERA_NAMES, TRACKING_CLASSES
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import build_scene, render_frame
from runtime.scenes.synth.render import assemble, place_mesh, rasterise, shade
from runtime.scenes.synth.rig import make_rig
from runtime.scenes.synth.shapes import Style, actor_mesh

W, H = 200, 112
TYPICAL = {"car": (1.9, 4.6, 1.7), "pedestrian": (0.7, 0.7, 1.8), "bus": (2.9, 11.0, 3.5), "truck": (2.5, 7.0, 3.0),
           "trailer": (2.9, 12.0, 3.8), "motorcycle": (0.8, 2.1, 1.5), "bicycle": (0.6, 1.8, 1.3)}


def _synth(out: Path, seed: int, scenes: int = 2, frames: int = 4, w: int = W, h: int = H):
    r = CliRunner().invoke(main, ["synth", "--out", str(out), "--scenes", str(scenes), "--frames", str(frames),
                                  "--seed", str(seed), "--width", str(w), "--height", str(h)])
    assert r.exit_code == 0, r.output
    return sorted(p for p in out.iterdir() if p.is_dir())


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("synth") / "a", seed=3)


def test_same_seed_gives_the_same_bytes_and_another_seed_differs(written, tmp_path):
    assert [p.name for p in written] == ["synth-s3-000", "synth-s3-001"]
    again = _synth(tmp_path / "b", seed=3)
    first, second = _files(written[0].parent), _files(again[0].parent)
    assert len(first) == 2 * (2 + 4 * 6)  # scene.json, annotations.json and 24 images per scene
    assert first == second
    other = _files(_synth(tmp_path / "c", seed=4)[0].parent)
    renamed = {k.replace("synth-s4", "synth-s3"): v for k, v in other.items()}
    assert renamed.keys() == first.keys()
    assert all(renamed[k] != first[k] for k in first if k.endswith("scene.json") or k.endswith(".jpg"))


def test_written_scenes_read_back_with_six_cameras_every_half_second(written):
    for path in written:
        scene = read_scene(path)
        assert tuple(scene.cameras) == CAMERA_NAMES
        assert all((c.width, c.height) == (W, H) for c in scene.cameras.values())
        times = np.array([f.timestamp_us for f in scene.frames])
        assert np.all(np.diff(times) == 500_000)
        assert set(scene.annotations) == {f.token for f in scene.frames}
        assert load_image(scene, scene.frames[0], "CAM_FRONT").shape == (H, W, 3)


def test_cli_refuses_bad_arguments_with_one_line(tmp_path):
    for args in (["--scenes", "0"], ["--frames", "0"], ["--width", "20"], ["--height", "10"], ["--seed", "-1"]):
        r = CliRunner().invoke(main, ["synth", "--out", str(tmp_path / "x"), *args])
        assert r.exit_code == 2, args
        assert len(r.output.strip().splitlines()) == 1 and args[0] in r.output
    assert not (tmp_path / "x").exists()


def _corners(box) -> np.ndarray:
    w, l, h = box.size
    local = np.array([[x, y, z] for x in (-l / 2, l / 2) for y in (-w / 2, w / 2) for z in (-h / 2, h / 2)])
    return local @ quat_to_matrix(box.rotation).T + box.translation  # [8, 3] world


def test_visible_pixels_lie_inside_the_projected_annotated_box_and_num_pts_counts_them(tmp_path):
    """The id buffer of the renderer against the box read back from annotations.json and the cameras of
    scene.json: a wrong size order, yaw sign, camera axis or intrinsic puts pixels outside the hull."""
    seed, frames, w, h = 11, 5, 320, 180
    path = _synth(tmp_path, seed=seed, scenes=1, frames=frames, w=w, h=h)[0]
    scene = read_scene(path)
    synth = build_scene(seed, 0, frames, w, h)
    index = {synth.instance_token(i): i + 1 for i in range(len(synth.world.actors))}
    checked = 0
    for k, frame in enumerate(scene.frames):
        views = render_frame(synth, k)
        for name, cam in scene.cameras.items():
            jpeg = load_image(scene, frame, name).astype(np.float64)
            assert np.abs(jpeg - views[name][0]).mean() < 4.0  # the file holds the rendered image
        for box in scene.annotations[frame.token]:
            ids = {name: views[name][1] == index[box.instance] for name in CAMERA_NAMES}
            assert box.num_pts == sum(int(m.sum()) for m in ids.values())
            for name, cam in scene.cameras.items():
                world_to_cam = invert_transform(compose(frame.ego_to_world, cam.cam_to_ego))
                pts = _corners(box) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
                if not ids[name].any() or pts[:, 2].min() < 0.5:
                    continue
                px = (pts @ cam.intrinsic.T)[:, :2] / pts[:, 2:3]
                hull = np.zeros((h, w), np.uint8)
                cv2.fillConvexPoly(hull, np.round(cv2.convexHull(px.astype(np.float32))[:, 0] * 16).astype(np.int32),
                                   1, cv2.LINE_8, 4)
                hull = cv2.dilate(hull, np.ones((3, 3), np.uint8))
                assert not (ids[name] & (hull == 0)).any(), (box.category, name)
                checked += 1
    assert checked >= 30


def _single_view(objects, cam_name="CAM_FRONT", w=320, h=180):
    """Render actors [(category, size, x, y, yaw)] given in the ego frame (ego at the world origin)."""
    cam = make_rig(w, h)[cam_name]
    style = Style((0.2, 0.3, 0.8), (0.5, 0.5, 0.5), (0.6, 0.6, 0.6), "plain", True, 0.5)
    items = []
    for i, (cat, size, x, y, yaw) in enumerate(objects):
        mesh = actor_mesh(cat, size, style)
        verts, normals = place_mesh(mesh, yaw_to_matrix(yaw), np.array([x, y, size[2] / 2]))
        items.append((mesh, verts, normals, i + 1))
    draw = assemble(items)
    colours = shade(draw, cam.cam_to_ego[:3, 3], np.array([0.0, 0.0, 1.0]), 1.0, 0.3, np.zeros(3), 1e9)
    _, ids = rasterise(cam.intrinsic, invert_transform(cam.cam_to_ego), draw, colours, np.zeros((h, w, 3), np.uint8))
    return cam, ids


def test_a_box_ahead_fills_the_projection_of_its_front_face():
    size = (2.0, 4.0, 3.0)  # a truck's shape fills its box's rear face from the side of the camera
    cam, ids = _single_view([("truck", size, 20.0, 0.0, np.pi)])
    ys, xs = np.nonzero(ids == 1)
    near = np.array([[20.0 - 2.0, y, z] for y in (-1.0, 1.0) for z in (0.0, 3.0)])  # ego frame
    pts = near @ invert_transform(cam.cam_to_ego)[:3, :3].T + invert_transform(cam.cam_to_ego)[:3, 3]
    px = (pts @ cam.intrinsic.T)[:, :2] / pts[:, 2:3]
    assert abs(xs.min() - px[:, 0].min()) <= 3 and abs(xs.max() - px[:, 0].max()) <= 3
    assert abs(ys.min() - px[:, 1].min()) <= 3 and abs(ys.max() - px[:, 1].max()) <= 3
    assert xs.mean() == pytest.approx(cam.intrinsic[0, 2], abs=1.0)  # straight ahead: centred


def test_an_object_behind_another_is_hidden_and_reappears_alone():
    bus, ped = ("bus", (2.9, 11.0, 3.5), 25.0, 0.0, 0.0), ("pedestrian", (0.7, 0.7, 1.8), 40.0, 0.3, 0.0)
    _, ids = _single_view([bus, ped])
    assert (ids == 1).sum() > 500 and (ids == 2).sum() == 0
    _, ids = _single_view([ped])
    assert (ids == 1).sum() > 20
    _, ids = _single_view([ped], cam_name="CAM_BACK")
    assert (ids == 1).sum() == 0  # out of the back camera's view


def test_world_statistics_are_in_range():
    sizes = {c: [] for c in TRACKING_CLASSES}
    parked = moving = partial = look_alikes = 0
    for index in range(6):
        synth = build_scene(5, index, 12, 64, 36)
        world = synth.world
        assert 10 <= len(world.actors) <= 40
        keys = [world.grid_index(k) for k in range(12)]
        for a in world.actors:
            sizes[a.category].append(a.size)
            near = [j for j in keys if a.alive[j] and np.hypot(*(a.xy[j] - world.ego_xy[j])) <= 60.0]
            assert near  # every actor is annotated in some frame
            partial += len(near) < len(keys)  # enters or leaves: spawns, despawns, drives out of range
            if np.all(np.hypot(*np.diff(a.xy[keys], axis=0).T) == 0):
                assert all(np.all(a.velocity(j) == 0) for j in keys)  # parked: velocity exactly zero
                parked += 1
            else:
                moving += 1
        travel = np.hypot(*(world.ego_xy[keys[-1]] - world.ego_xy[keys[0]]))
        assert travel > 3.0
        sun = world.weather.sun_dir[keys]
        assert np.ptp(world.weather.sun[keys]) > 0.0 and np.degrees(np.arccos(np.clip(sun[0] @ sun[-1], -1, 1))) > 0.5
        primaries = {}
        for a in world.actors:
            primaries.setdefault(a.category, []).append(np.array(a.style.primary))
        look_alikes += sum(np.abs(p - q).max() < 0.08 for ps in primaries.values()
                           for i, p in enumerate(ps) for q in ps[i + 1:])
    assert parked > 5 and moving > 5 and partial > 5
    assert look_alikes > 3  # instances of a class with almost the same colour
    for cat, typical in TYPICAL.items():
        assert sizes[cat], cat
        mean = np.mean(sizes[cat], axis=0)
        assert np.all(np.abs(mean / np.array(typical) - 1) < 0.25), (cat, mean)


def test_some_boxes_are_hidden_and_velocities_match_finite_differences(written):
    hidden = shown = 0
    errors = []
    for path in written:
        scene = read_scene(path, check_images=False)
        tracks = {}
        for f in scene.frames:
            for b in scene.annotations[f.token]:
                hidden += b.num_pts == 0
                shown += b.num_pts > 0
                tracks.setdefault(b.instance, []).append(b)
        for boxes in tracks.values():
            for a, b, c in zip(boxes, boxes[1:], boxes[2:]):
                errors.append(np.abs((c.translation[:2] - a.translation[:2]) / 1.0 - b.velocity).max())
    assert hidden > 0 and shown > hidden
    assert np.median(errors) < 0.05


def test_adjacent_cameras_overlap():
    rig = make_rig(W, H)
    bounds = {}
    for name, cam in rig.items():
        axis = cam.cam_to_ego[:3, 2]
        yaw = np.degrees(np.arctan2(axis[1], axis[0]))
        half = np.degrees(np.arctan(cam.intrinsic[0, 2] / cam.intrinsic[0, 0]))
        bounds[name] = (yaw - half, yaw + half)
    order = sorted(bounds, key=lambda n: bounds[n][0] % 360)
    for a, b in zip(order, order[1:] + order[:1]):
        lo_a, hi_a = bounds[a]
        lo_b = bounds[b][0] + (360 if bounds[b][0] % 360 < lo_a % 360 else 0)
        lo_b -= 360 * ((lo_b - lo_a) // 360)
        assert hi_a - lo_b >= 10.0, (a, b)
        mid = np.radians((hi_a + lo_b) / 2)  # a point at 20 m between the two is seen by both
        point = np.array([20 * np.cos(mid), 20 * np.sin(mid), 1.0, 1.0])
        for name in (a, b):
            cam = rig[name]
            p = (invert_transform(cam.cam_to_ego) @ point)[:3]
            u, v = (cam.intrinsic @ p)[:2] / p[2]
            assert p[2] > 0 and 0 <= u < W and 0 <= v < H, (name, a, b)
