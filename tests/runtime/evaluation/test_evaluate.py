"""The official nuScenes tracking metrics over hand-built scenes: perfect tracks score perfectly, injected id
switches and dropped tracks move IDS and recall by exactly what was injected, bad input is refused."""

import copy
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from runtime.cli.main import main
from runtime.core.errors import InputError
from runtime.core.geometry import make_transform, yaw_to_matrix, yaw_to_quat
from runtime.evaluation.ground_truth import ground_truth_results
from runtime.evaluation.metrics import evaluate, format_metrics_table
from runtime.evaluation.submission import write_submission
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.scene_dirs import find_scene_dirs, load_scenes
from runtime.scenes.writer import SceneWriter

CAMS = ("CAM_FRONT", "CAM_BACK")
N_FRAMES = 6
# (instance, class, start offset from the first ego position [x, y], velocity [vx, vy]); straight lines far
# enough apart (> the 2 m match distance) that no track can be confused with another, all inside 40 m.
OBJECTS = (("car-a", "car", (10.0, 4.0), (3.0, 0.0)), ("car-b", "car", (-12.0, -6.0), (0.0, 2.0)),
           ("car-c", "car", (20.0, -15.0), (-1.0, 1.0)), ("ped-a", "pedestrian", (6.0, 10.0), (1.0, 0.0)),
           ("ped-b", "pedestrian", (-5.0, 12.0), (0.0, -1.0)), ("truck-a", "truck", (25.0, 10.0), (2.0, 0.0)))


def _make_scene(out, name: str, seed: int, objects=OBJECTS, num_pts=None, cams=CAMS):
    k = np.array([[10.0, 0, 8], [0, 10.0, 4], [0, 0, 1]])
    cameras = {c: Camera(c, 16, 8, k, make_transform(yaw_to_matrix(i * np.pi) @ np.array(
        [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float), [1.0, 0.0, 1.6])) for i, c in enumerate(cams)}
    origin = np.array([100.0 * seed, 40.0, 0.0])
    frames, annotations = [], {}
    with SceneWriter(out) as w:
        for f in range(N_FRAMES):
            t = 0.5 * f
            ego = make_transform(yaw_to_matrix(0.05 * t), origin + [4.0 * t, 0.0, 0.0])
            images = {c: w.write_image(f"img/{i}/{f}.png", np.full((8, 16, 3), 20 * f + i, np.uint8))
                      for i, c in enumerate(cams)}
            token = f"{name}-{f}"
            frames.append(Frame(token, 1_600_000_000_000_000 + 500_000 * f, ego, images))
            annotations[token] = [
                Box(inst, cls, np.array([origin[0] + p[0] + v[0] * t, origin[1] + p[1] + v[1] * t, 0.9]),
                    np.array([1.9, 4.5, 1.6]), yaw_to_quat(np.arctan2(v[1], v[0])), np.array(v),
                    (num_pts or {}).get(inst, 20))
                for inst, cls, p, v in objects]
        w.set_scene(name, cameras, frames)
        w.set_annotations(annotations)


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    for s in range(2):
        _make_scene(root / f"scene-{s}", f"scene-{s}", s)
    return root


def _ground_truth_tracks(scenes_dir) -> dict:
    """Every annotation copied verbatim as a prediction, with its instance as tracking id."""
    return ground_truth_results(load_scenes([scenes_dir]), include_hidden=True, score=0.9)


def _score(tmp_path, results: dict, scenes_dir, **kw) -> dict:
    path = tmp_path / "tracks.json"
    write_submission(path, results)
    return evaluate(path, [scenes_dir], **kw)


def _set_id(results: dict, token: str, old: str, new: str) -> None:
    for b in results[token]:
        if b["tracking_id"] == old:
            b["tracking_id"] = new


def test_scene_folder_and_scene_dirs_are_both_accepted(scenes_dir):
    assert find_scene_dirs([scenes_dir]) == [scenes_dir / "scene-0", scenes_dir / "scene-1"]
    assert find_scene_dirs([scenes_dir / "scene-1", scenes_dir / "scene-0"]) == \
        [scenes_dir / "scene-1", scenes_dir / "scene-0"]
    with pytest.raises(InputError) as e:
        find_scene_dirs([scenes_dir / "scene-0" / "img"])
    assert e.value.field == "scenes"


def test_ground_truth_as_tracks_scores_perfectly(tmp_path, scenes_dir):
    m = _score(tmp_path, _ground_truth_tracks(scenes_dir), scenes_dir)
    assert m["amota"] >= 0.99
    assert m["ids"] == 0
    assert m["recall"] == 1.0
    gt = m["label_metrics"]["gt"]
    assert (gt["car"], gt["pedestrian"], gt["truck"]) == (2 * N_FRAMES * 3, 2 * N_FRAMES * 2, 2 * N_FRAMES * 1)
    assert m["label_metrics"]["amota"]["car"] >= 0.99
    assert math.isnan(m["label_metrics"]["amota"]["bus"])  # no bus in the ground truth


def test_ground_truth_without_points_is_not_scored(tmp_path):
    """num_pts == 0 becomes num_lidar_pts + num_radar_pts == 0, which the devkit drops from the ground truth."""
    objects = OBJECTS[:2] + (("car-hidden", "car", (0.0, -20.0), (1.0, 0.0)),)
    _make_scene(tmp_path / "hidden", "hidden", 0, objects, num_pts={"car-hidden": 0})
    results = _ground_truth_tracks(tmp_path / "hidden")
    for token in results:
        results[token] = [b for b in results[token] if b["tracking_id"] != "hidden/car-hidden"]
    m = _score(tmp_path, results, tmp_path / "hidden")
    assert m["label_metrics"]["gt"]["car"] == 2 * N_FRAMES
    assert m["label_metrics"]["recall"]["car"] == 1.0


@pytest.mark.parametrize("k", [1, 3])
def test_k_fresh_ids_give_k_id_switches(tmp_path, scenes_dir, k):
    """A track that takes a new id from some frame on is one switch (one ground-truth object changes id)."""
    results = _ground_truth_tracks(scenes_dir)
    events = [("scene-0", "car-a", 2), ("scene-1", "ped-b", 3), ("scene-0", "truck-a", 4)][:k]
    for scene, inst, start in events:
        for f in range(start, N_FRAMES):
            _set_id(results, f"{scene}-{f}", f"{scene}/{inst}", f"{inst}-reborn")
    assert _score(tmp_path, results, scenes_dir)["ids"] == k


@pytest.mark.parametrize("k", [1, 2])
def test_k_swaps_of_two_tracks_give_2k_id_switches(tmp_path, scenes_dir, k):
    """Swapping the ids of two tracks from some frame on changes the id of both ground-truth objects,
    and motmetrics counts a switch per ground-truth object."""
    results = _ground_truth_tracks(scenes_dir)
    events = [("scene-0", "car-a", "car-b", 2), ("scene-1", "ped-a", "ped-b", 4)][:k]
    for scene, a, b, start in events:
        for f in range(start, N_FRAMES):
            _set_id(results, f"{scene}-{f}", f"{scene}/{a}", "tmp")
            _set_id(results, f"{scene}-{f}", f"{scene}/{b}", f"{scene}/{a}")
            _set_id(results, f"{scene}-{f}", "tmp", f"{scene}/{b}")
    assert _score(tmp_path, results, scenes_dir)["ids"] == 2 * k


def test_dropping_a_track_lowers_recall(tmp_path, scenes_dir):
    full = _score(tmp_path, _ground_truth_tracks(scenes_dir), scenes_dir)
    results = _ground_truth_tracks(scenes_dir)
    for f in range(N_FRAMES):
        results[f"scene-1-{f}"] = [b for b in results[f"scene-1-{f}"] if b["tracking_id"] != "scene-1/car-c"]
    dropped = _score(tmp_path, results, scenes_dir)
    assert dropped["label_metrics"]["recall"]["car"] < full["label_metrics"]["recall"]["car"]
    assert dropped["recall"] < full["recall"]
    assert dropped["label_metrics"]["recall"]["pedestrian"] == 1.0


def test_one_results_file_per_scene_scores_like_one_file(tmp_path, scenes_dir):
    results = _ground_truth_tracks(scenes_dir)
    for s in range(2):
        write_submission(tmp_path / f"s{s}.json", {t: b for t, b in results.items() if t.startswith(f"scene-{s}-")})
    m = evaluate([tmp_path / "s0.json", tmp_path / "s1.json"], [scenes_dir])
    assert m["ids"] == 0 and m["recall"] == 1.0
    with pytest.raises(InputError) as e:  # the same frames twice
        evaluate([tmp_path / "s0.json", tmp_path / "s0.json"], [scenes_dir])
    assert e.value.field == "results.scene-0-0"


def test_results_with_num_pts_are_refused(tmp_path, scenes_dir):
    results = _ground_truth_tracks(scenes_dir)
    obj = {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                    "use_external": False}, "results": copy.deepcopy(results)}
    obj["results"]["scene-0-1"][2]["num_pts"] = 20
    path = tmp_path / "tracks.json"
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError) as e:
        evaluate(path, [scenes_dir])
    assert e.value.field == "results.scene-0-1[2].num_pts"


def test_missing_frame_is_refused(tmp_path, scenes_dir):
    results = _ground_truth_tracks(scenes_dir)
    del results["scene-1-5"]
    write_submission(tmp_path / "tracks.json", results)
    with pytest.raises(InputError) as e:
        evaluate(tmp_path / "tracks.json", [scenes_dir])
    assert e.value.field == "results.scene-1-5"


def test_eval_cli_malformed_results_exit_2_one_line(tmp_path, scenes_dir):
    bad = tmp_path / "bad.json"
    bad.write_text('{"meta": {}, "results": ')
    r = CliRunner().invoke(main, ["eval", "--results", str(bad), "--scenes", str(scenes_dir)])
    assert r.exit_code == 2
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1
    assert str(bad) in r.stderr


def test_eval_cli_writes_metrics_json_and_table(tmp_path, scenes_dir):
    tracks, out = tmp_path / "tracks.json", tmp_path / "metrics" / "m.json"
    write_submission(tracks, _ground_truth_tracks(scenes_dir))
    r = CliRunner().invoke(main, ["eval", "--results", str(tracks), "--scenes", str(scenes_dir / "scene-0"),
                                  str(scenes_dir / "scene-1"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    m = json.loads(out.read_text())
    assert m["ids"] == 0 and m["recall"] == 1.0 and m["amota"] >= 0.99
    assert set(m["label_metrics"]["amota"]) == {"car", "truck", "bus", "trailer", "motorcycle", "bicycle",
                                                "pedestrian"}
    assert m["cfg"]["max_boxes_per_sample"] == 500  # the tracking_nips_2019 config
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["class", "AMOTA", "AMOTP", "MOTA", "RECALL", "IDS", "FRAG", "MT", "ML"]
    assert lines[-1].split()[0] == "overall"
    bus = next(line for line in lines if line.startswith("bus"))
    assert bus.split()[1:] == ["-"] * 8


def test_metrics_table_prints_nan_as_dash():
    nan = float("nan")
    metrics = ("amota", "amotp", "mota", "recall", "ids", "frag", "mt", "ml")
    summary = {"label_metrics": {m: {"car": 0.5, "bus": nan} for m in metrics}}
    summary.update({m: 0.5 for m in metrics})
    rows = format_metrics_table(summary).splitlines()
    assert rows[2].split() == ["bus"] + ["-"] * 8
    assert rows[3].split() == ["car", "0.500", "0.500", "0.500", "0.500", "0", "0", "0", "0"]


def test_devkit_failure_surfaces_with_its_captured_output(tmp_path, scenes_dir, monkeypatch, capsys):
    from nuscenes.eval.tracking.evaluate import TrackingEval

    def broken_main(self, render_curves=True):
        print("devkit says: something broke")
        raise RuntimeError("devkit failure")

    monkeypatch.setattr(TrackingEval, "main", broken_main)
    with pytest.raises(RuntimeError, match="devkit failure"):
        _score(tmp_path, _ground_truth_tracks(scenes_dir), scenes_dir)
    captured = capsys.readouterr()
    assert "devkit says: something broke" in captured.err
    assert captured.out == ""


def test_long_tokens_and_odd_camera_names_never_become_file_names(tmp_path):
    """The temporary nuScenes dataroot names its files by hashes: 250-character tokens and a 300-character
    camera name once exceeded the 255-byte file name limit (OSError), and a camera named with "../" made
    eval write links outside the dataroot."""
    escape = "../" * 30 + str(tmp_path / "escaped").lstrip("/")
    name = "s" * 250
    _make_scene(tmp_path / "scenes" / "a", name, 0, cams=(escape, "C" * 300))
    results = ground_truth_results(load_scenes([tmp_path / "scenes"]), include_hidden=True, score=0.9)
    assert len(next(iter(results))) == 252
    m = _score(tmp_path, results, tmp_path / "scenes")
    assert m["recall"] == 1.0 and m["ids"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenes", "tracks.json"]


def test_a_camera_named_like_the_lidar_is_refused(tmp_path):
    _make_scene(tmp_path / "scenes" / "a", "a", 0, cams=("CAM_FRONT", "LIDAR_TOP"))
    results = ground_truth_results(load_scenes([tmp_path / "scenes"]), include_hidden=True, score=0.9)
    with pytest.raises(InputError) as e:
        _score(tmp_path, results, tmp_path / "scenes")
    assert e.value.file == str(tmp_path / "scenes" / "a" / "scene.json") and e.value.field == "cameras.LIDAR_TOP"
