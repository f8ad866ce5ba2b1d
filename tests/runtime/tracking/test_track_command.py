"""track_scene over a real scene directory (scripted graphs), and `startrack track` refusing bad input."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from runtime.evaluation.submission import read_submission, write_submission
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.track_scene import track_scene

ROOT = Path(__file__).resolve().parents[3]
import fake_graphs as fake  # noqa: E402


def write_scene(path, frames=6):
    """6 cameras of 4x4 pixels (the fake's input size); every pixel of frame f holds the value f (lossless PNG)."""
    poses, times = fake.moving_ego(frames)
    k = np.array([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
    cameras = {n: Camera(n, 4, 4, k, np.eye(4)) for n in CAMERA_NAMES}
    with SceneWriter(path) as w:
        frame_list = [Frame(f"tok{f}", times[f], poses[f],
                            {n: w.write_image(f"img/{f}_{n}.png", np.full((4, 4, 3), f, np.uint8)) for n in cameras})
                      for f in range(frames)]
        w.set_scene("tiny", cameras, frame_list)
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
