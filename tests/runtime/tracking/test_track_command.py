"""track_scene over a real scene directory (scripted graphs), and `startrack track` refusing bad input."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.core import geometry as g
from runtime.core.errors import InputError
from runtime.evaluation.submission import read_submission, write_submission
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.preprocess import ego_to_img, model_to_world, preprocess_frame
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene

ROOT = Path(__file__).resolve().parents[3]
import fake_graphs as fake  # noqa: E402


def write_scene(path, frames=6, lidar_to_ego=None):
    """6 cameras of 4x4 pixels (the fake's input size); every pixel of frame f holds the value f (lossless PNG)."""
    poses, times = fake.moving_ego(frames)
    k = np.array([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
    cameras = {n: Camera(n, 4, 4, k, np.eye(4)) for n in CAMERA_NAMES}
    with SceneWriter(path) as w:
        frame_list = [Frame(f"tok{f}", times[f], poses[f],
                            {n: w.write_image(f"img/{f}_{n}.png", np.full((4, 4, 3), f, np.uint8)) for n in cameras})
                      for f in range(frames)]
        w.set_scene("tiny", cameras, frame_list, lidar_to_ego)
    return read_scene(path)


def cli(*args):
    return subprocess.run([sys.executable, "-m", "runtime", *args], cwd=ROOT, capture_output=True, text=True)


def test_track_scene_covers_every_frame_and_writes_a_valid_submission(tmp_path):
    scene = write_scene(tmp_path / "scene")
    car = fake.ScriptedObject(position=(15.0, 4.0, 0.8), velocity=(3.0, 0.5))
    shown = [{0: 0.9}, {0: 0.9}, {}, {}, {0: 0.9}, {}]
    graphs = fake.ScriptedGraphs([car], shown, ego_poses=[f.ego_to_world for f in scene.frames],
                                 timestamps_us=[f.timestamp_us for f in scene.frames])
    results = track_scene(graphs, scene, TrackerThresholds(), progress=False)
    assert list(results) == [f"tok{f}" for f in range(6)]
    assert [[b["tracking_id"] for b in boxes] for boxes in results.values()] == [["0"], ["0"], [], [], ["0"], []]
    for f, token in ((0, "tok0"), (4, "tok4")):
        (box,) = results[token]
        assert box["sample_token"] == token
        np.testing.assert_allclose(box["translation"], car.world_at(graphs.time_s(f)), atol=1e-4)
    write_submission(tmp_path / "tracks.json", results)
    assert read_submission(tmp_path / "tracks.json", expected_tokens=list(results))["results"] == results


def test_track_scene_reports_progress_on_stderr(tmp_path, capsys):
    scene = write_scene(tmp_path / "scene", frames=2)
    graphs = fake.ScriptedGraphs([], [{}, {}])
    assert track_scene(graphs, scene, progress=True) == {"tok0": [], "tok1": []}
    captured = capsys.readouterr()
    assert captured.out == "" and "tracking tiny" in captured.err


def test_track_command_refuses_a_missing_scene_in_one_line(tmp_path):
    r = cli("track", "--ckpt", str(tmp_path / "x.pt"), "--scene", str(tmp_path / "nope"), "--out",
            str(tmp_path / "t.json"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and str(tmp_path / "nope") in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "t.json").exists()


def test_track_command_refuses_a_missing_checkpoint_in_one_line(tmp_path):
    write_scene(tmp_path / "scene", frames=1)
    r = cli("track", "--ckpt", str(tmp_path / "x.pt"), "--scene", str(tmp_path / "scene"), "--out",
            str(tmp_path / "t.json"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "x.pt" in r.stderr and "Traceback" not in r.stderr


def test_track_command_refuses_a_corrupt_checkpoint_in_one_line(tmp_path):
    write_scene(tmp_path / "scene", frames=1)
    (tmp_path / "x.pt").write_bytes(b"not a checkpoint")
    r = cli("track", "--ckpt", str(tmp_path / "x.pt"), "--scene", str(tmp_path / "scene"), "--out",
            str(tmp_path / "t.json"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "x.pt" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "t.json").exists()


def test_track_command_refuses_bad_thresholds_in_one_line(tmp_path):
    write_scene(tmp_path / "scene", frames=1)
    r = cli("track", "--ckpt", "x.pt", "--scene", str(tmp_path / "scene"), "--out", str(tmp_path / "t.json"),
            "--keep", "1.5")
    assert r.returncode == 2
    assert r.stderr == "error: <command line>: --keep: expected a score in [0, 1], got 1.5\n"


def test_track_command_runs_a_fresh_tiny_checkpoint_end_to_end(tmp_path):
    import torch

    from runtime.core import geometry as g
    from runtime.tracking.model_config import preset
    from startrack_model.builder import build_model
    from startrack_model.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = preset("tiny")
    save_checkpoint(tmp_path / "x.pt", build_model(cfg), cfg)
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera axes in the ego frame
    k = np.array([[200.0, 0.0, 176.0], [0.0, 200.0, 96.0], [0.0, 0.0, 1.0]])
    cams = {n: Camera(n, 352, 192, k, g.make_transform(g.yaw_to_matrix(1.0 * i) @ axes, [1.5, 0.0, 1.6]))
            for i, n in enumerate(CAMERA_NAMES)}
    rng = np.random.default_rng(0)
    with SceneWriter(tmp_path / "scene") as w:
        frames = [Frame(f"tok{f}", 500_000 * f, g.make_transform(g.yaw_to_matrix(0.05 * f), [2.0 * f, 0.0, 0.0]),
                        {n: w.write_image(f"img/{f}_{n}.jpg", rng.integers(0, 256, (192, 352, 3), dtype=np.uint8))
                         for n in cams})
                  for f in range(2)]
        w.set_scene("e2e", cams, frames)
    # birth = keep = 0: every query is born and kept, so the counts and ids are exact whatever the weights
    r = cli("track", "--ckpt", str(tmp_path / "x.pt"), "--scene", str(tmp_path / "scene"), "--out",
            str(tmp_path / "t.json"), "--birth", "0", "--keep", "0")
    assert r.returncode == 0, r.stderr
    results = read_submission(tmp_path / "t.json", expected_tokens=["tok0", "tok1"])["results"]
    q = cfg.num_queries
    assert sorted(int(b["tracking_id"]) for b in results["tok0"]) == list(range(q))
    assert sorted(int(b["tracking_id"]) for b in results["tok1"]) == list(range(2 * q))


# A nuScenes-like LIDAR_TOP: 0.94 m forward, 1.84 m up, its x axis turned about -90 degrees from the ego's.
LIDAR_TO_EGO = g.make_transform(g.yaw_to_matrix(-np.pi / 2 + 0.01), [0.94, 0.0, 1.84])


def test_a_lidar_frame_model_tracks_in_the_lidar_frame_and_writes_world_boxes(tmp_path):
    scene = write_scene(tmp_path / "scene", lidar_to_ego=LIDAR_TO_EGO)
    car = fake.ScriptedObject(position=(15.0, 4.0, 0.8), velocity=(3.0, 0.5), yaw=0.7)
    lidar_poses = [f.ego_to_world @ LIDAR_TO_EGO for f in scene.frames]
    # the script decodes every box in the LiDAR frame of its frame, as DETR3D does
    graphs = fake.ScriptedGraphs([car], [{0: 0.9}] * 6, ego_poses=lidar_poses,
                                 timestamps_us=[f.timestamp_us for f in scene.frames])
    graphs.config["frame"] = "lidar"
    results = track_scene(graphs, scene, TrackerThresholds(), progress=False)
    assert [[b["tracking_id"] for b in boxes] for boxes in results.values()] == [["0"]] * 6
    for f, boxes in enumerate(results.values()):
        np.testing.assert_allclose(boxes[0]["translation"], car.world_at(graphs.time_s(f)), atol=1e-4)
        assert abs(float(g.quat_to_yaw(np.asarray(boxes[0]["rotation"]))) - 0.7) < 1e-5
        np.testing.assert_allclose(boxes[0]["velocity"], car.velocity, atol=1e-4)
    # the carried reference point moved by the LiDAR frame's own motion lands on the object in that frame
    for f, objs, ref in graphs.track_inputs[1:]:
        center, _, _ = graphs.object_in_ego(0, f)
        np.testing.assert_allclose(ref[0], g.normalize_points(center, graphs.config["pc_range"]), atol=1e-5)


def test_a_lidar_frame_model_projects_from_the_lidar(tmp_path):
    scene = write_scene(tmp_path / "scene", frames=1, lidar_to_ego=LIDAR_TO_EGO)
    config = {**fake.ScriptedGraphs([], [{}]).config, "frame": "lidar"}
    _, model_to_img = preprocess_frame(scene, scene.frames[0], config)
    for v, cam in enumerate(CAMERA_NAMES):
        expected = ego_to_img(scene.cameras[cam], 4, 4) @ LIDAR_TO_EGO
        np.testing.assert_allclose(model_to_img[v], expected.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_array_equal(model_to_world(scene, scene.frames[0], config),
                                  scene.frames[0].ego_to_world @ LIDAR_TO_EGO)
    ego_config = {**config, "frame": "ego"}
    np.testing.assert_array_equal(model_to_world(scene, scene.frames[0], ego_config), scene.frames[0].ego_to_world)


def test_a_lidar_frame_model_refuses_a_scene_without_a_lidar(tmp_path):
    scene = dataclasses.replace(write_scene(tmp_path / "scene", frames=1), lidar_to_ego=None)  # as /1 reads
    graphs = fake.ScriptedGraphs([], [{}])
    graphs.config["frame"] = "lidar"
    with pytest.raises(InputError) as e:
        track_scene(graphs, scene, progress=False)
    assert (e.value.file, e.value.field) == (str(tmp_path / "scene" / "scene.json"), "lidar_to_ego")
    assert "predicts in the LiDAR frame" in e.value.problem
