"""The nuScenes bridge both ways: a hand-built scene -> nuScenes tables -> import gives the same scene back
(cameras, frames, poses, boxes, image bytes), and the devkit loads the tables as its own."""

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.core.geometry import make_transform, yaw_to_quat
from runtime.evaluation.nuscenes_tables import SPLIT_NAME, VERSION, build_tables, instance_token
from runtime.scenes.nuscenes_import import import_scene, load_nuscenes
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter

N_FRAMES = 5
W, H = 24, 16


def _rot(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def _boxes(f: int, t: float) -> list:
    """Constant-velocity tracks, so the devkit's finite-difference velocity equals the written one."""
    out = []
    for inst, cls, p, v, pts in (("car-1", "car", (12.0, 3.0, 0.8), (4.0, -1.0), 30),
                                 ("ped-1", "pedestrian", (-6.0, 8.0, 0.9), (0.0, 1.2), 5),
                                 ("bike-1", "bicycle", (3.0, -9.0, 0.7), (2.0, 2.0), 0),
                                 ("truck-1", "truck", (30.0, 0.0, 1.5), (-3.0, 0.0), 12)):
        if inst == "ped-1" and f == 2:
            continue  # a gap: prev/next link across it
        out.append(Box(inst, cls, np.array([p[0] + v[0] * t + 500.0, p[1] + v[1] * t - 300.0, p[2]]),
                       np.array([1.8, 4.2, 1.5]), yaw_to_quat(0.3 + 0.1 * f), np.array(v), pts))
    if f == 3:  # seen once: the devkit cannot estimate its velocity (NaN), the importer writes 0
        out.append(Box("parked-1", "bus", np.array([480.0, -290.0, 1.6]), np.array([2.9, 11.0, 3.2]),
                       yaw_to_quat(-1.0), np.zeros(2), 40))
    return out


# nuScenes' LIDAR_TOP: about 1 m forward, 1.8 m up, its x axis turned -90 degrees from the ego's
LIDAR_TO_EGO = make_transform(_rot(-np.pi / 2 + 0.003, 0.001, -0.002), [0.94, 0.0, 1.84])


def _make_scene(out) -> None:
    k = np.array([[18.0, 0.0, 12.0], [0.0, 18.0, 8.0], [0.0, 0.0, 1.0]])
    optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera axes in a forward-looking ego frame
    yaws = (0.0, -0.96, 0.96, np.pi, 1.9, -1.9)
    cameras = {c: Camera(c, W, H, k + np.diag([i, i, 0.0]),
                         make_transform(_rot(y, 0.02 * i, -0.01 * i) @ optical, [1.0 + 0.1 * i, 0.2 * i, 1.5]))
               for i, (c, y) in enumerate(zip(CAMERA_NAMES, yaws))}
    rng = np.random.default_rng(0)
    frames, annotations = [], {}
    with SceneWriter(out) as w:
        for f in range(N_FRAMES):
            t = 0.5 * f
            images = {c: w.write_image(f"img/{c}/{f}.{'jpg' if i % 2 else 'png'}",
                                       rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
                      for i, c in enumerate(CAMERA_NAMES)}
            pose = make_transform(_rot(2.5 + 0.05 * f, 0.01, -0.02), [500.0 + 5.0 * t, -300.0 + 0.5 * t, 0.3])
            token = f"sample-{f}"
            frames.append(Frame(token, 1_533_000_000_000_000 + 500_000 * f, pose, images))
            annotations[token] = _boxes(f, t)
        w.set_scene("scene-rt", cameras, frames, LIDAR_TO_EGO)
        w.set_annotations(annotations)


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
    root = tmp_path_factory.mktemp("bridge")
    _make_scene(root / "original")
    original = read_scene(root / "original")
    build_tables([original], root / "nuscenes")
    return original, root


def test_devkit_loads_the_tables(bridge):
    original, root = bridge
    nusc = load_nuscenes(root / "nuscenes", VERSION)
    for table in ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
                  "sample_annotation", "sample_data", "scene", "sensor", "visibility"):
        assert (root / "nuscenes" / VERSION / f"{table}.json").is_file()
    assert len(nusc.sample) == N_FRAMES
    assert len(nusc.sample_data) == N_FRAMES * 7  # six cameras + LIDAR_TOP keyframes
    assert sorted(nusc.get("sample", "sample-0")["data"]) == sorted(CAMERA_NAMES + ("LIDAR_TOP",))
    assert len(nusc.sample_annotation) == sum(len(b) for b in original.annotations.values())
    car = nusc.get("instance", instance_token("scene-rt", "car-1"))
    assert car["nbr_annotations"] == N_FRAMES
    assert nusc.get("sample_annotation", car["first_annotation_token"])["sample_token"] == "sample-0"
    assert nusc.get("sample_annotation", car["last_annotation_token"])["sample_token"] == f"sample-{N_FRAMES - 1}"

    from nuscenes.utils.splits import get_scenes_of_split

    assert get_scenes_of_split(SPLIT_NAME, nusc) == ["scene-rt"]


def test_tables_then_import_give_the_same_scene(bridge, tmp_path):
    original, root = bridge
    import_scene(load_nuscenes(root / "nuscenes", VERSION), "scene-rt", tmp_path / "imported", progress=False)
    imported = read_scene(tmp_path / "imported")  # decodes every image too

    assert imported.name == original.name
    assert list(imported.cameras) == list(original.cameras)
    for name, cam in original.cameras.items():
        got = imported.cameras[name]
        assert (got.width, got.height) == (cam.width, cam.height)
        np.testing.assert_allclose(got.intrinsic, cam.intrinsic, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.cam_to_ego, cam.cam_to_ego, rtol=0, atol=1e-9)

    np.testing.assert_allclose(imported.lidar_to_ego, LIDAR_TO_EGO, rtol=0, atol=1e-9)
    assert [f.token for f in imported.frames] == [f.token for f in original.frames]
    for fo, fi in zip(original.frames, imported.frames):
        assert fi.timestamp_us == fo.timestamp_us
        np.testing.assert_allclose(fi.ego_to_world, fo.ego_to_world, rtol=0, atol=1e-9)
        for cam in CAMERA_NAMES:
            assert imported.image_path(fi, cam).read_bytes() == original.image_path(fo, cam).read_bytes()

        boxes_o = {instance_token(original.name, b.instance): b for b in original.annotations[fo.token]}
        boxes_i = {b.instance: b for b in imported.annotations[fi.token]}
        assert set(boxes_i) == set(boxes_o)
        for inst, bo in boxes_o.items():
            bi = boxes_i[inst]
            assert (bi.category, bi.num_pts) == (bo.category, bo.num_pts)
            for field in ("translation", "size", "rotation", "velocity"):
                np.testing.assert_allclose(getattr(bi, field), getattr(bo, field), rtol=0, atol=1e-6)


def test_import_drops_categories_outside_the_tracking_classes(bridge, tmp_path):
    original, root = bridge
    dataroot = tmp_path / "nuscenes"
    build_tables([original], dataroot)
    path = dataroot / VERSION / "category.json"
    categories = json.loads(path.read_text())
    for c in categories:
        if c["name"] == "vehicle.truck":
            c["name"] = "movable_object.barrier"
    path.write_text(json.dumps(categories))
    import_scene(load_nuscenes(dataroot, VERSION), "scene-rt", tmp_path / "imported", progress=False)
    imported = read_scene(tmp_path / "imported", check_images=False)
    classes = {b.category for boxes in imported.annotations.values() for b in boxes}
    assert classes == {"car", "pedestrian", "bicycle", "bus"}


def test_cli_imports_and_refuses_unknown_scene(bridge, tmp_path):
    _, root = bridge
    args = ["import-nuscenes", "--dataroot", str(root / "nuscenes"), "--version", VERSION]
    r = CliRunner().invoke(main, args + ["--scene", "scene-rt", "--out", str(tmp_path / "ok")])
    assert r.exit_code == 0, r.output
    assert len(read_scene(tmp_path / "ok", check_images=False).frames) == N_FRAMES

    r = CliRunner().invoke(main, args + ["--scene", "scene-9999", "--out", str(tmp_path / "no")])
    assert r.exit_code == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "scene-9999" in r.stderr
    assert not (tmp_path / "no").exists()

    r = CliRunner().invoke(main, ["import-nuscenes", "--dataroot", str(root / "nuscenes"), "--version",
                                  "v1.0-mini", "--scene", "scene-rt", "--out", str(tmp_path / "no")])
    assert r.exit_code == 2
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("defect", ["twice_in_a_frame", "changes_class"])
def test_tables_refuse_instances_they_cannot_link(bridge, tmp_path, defect):
    original, _ = bridge
    annotations = {t: list(b) for t, b in original.annotations.items()}
    car = annotations["sample-1"][0]
    assert car.instance == "car-1"
    if defect == "twice_in_a_frame":
        annotations["sample-1"].append(car)
        field = f"frames.sample-1[{len(annotations['sample-1']) - 1}].instance"
    else:
        annotations["sample-1"][0] = dataclasses.replace(car, category="truck")
        field = "frames.sample-1[0].category"
    with pytest.raises(InputError) as e:
        build_tables([dataclasses.replace(original, annotations=annotations)], tmp_path / "nuscenes")
    assert e.value.field == field
    assert not (tmp_path / "nuscenes").exists()
