"""`startrack demo` end to end on an exported model: held-out scene, ONNX tracking, official metrics, video."""

import json

import cv2
from artifact_builders import STRADDLE_BIAS, TINY, cli, export, make_checkpoint

from runtime.cli.demo import SHIPPED
from runtime.evaluation.submission import read_submission


def test_demo_tracks_scores_and_renders_a_held_out_scene(tmp_path):
    artifacts = export(make_checkpoint(tmp_path / "x.pt", TINY, class_bias=STRADDLE_BIAS + 1.0), tmp_path / "art")
    r = cli("demo", "--onnx", artifacts, "--out", tmp_path / "demo", "--frames", "3", "--seed", "1000")
    assert r.returncode == 0, r.stderr
    scene = tmp_path / "demo" / "scenes" / "synth-s1000-000"
    tokens = [f["token"] for f in json.loads((scene / "scene.json").read_text())["frames"]]
    results = read_submission(tmp_path / "demo" / "tracks.json", expected_tokens=tokens)["results"]
    assert sum(map(len, results.values())) > 0  # the raised class bias makes the untrained model track
    metrics = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert {"amota", "recall", "ids"} <= set(metrics)
    assert "overall" in r.stdout
    for name in ("tracks.json", "metrics.json", "video.mp4"):
        assert str(tmp_path / "demo" / name) in r.stdout  # it says where everything is
    video = cv2.VideoCapture(str(tmp_path / "demo" / "video.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3


def test_demo_that_tracks_nothing_exits_1_after_replacing_an_earlier_demo_whole(tmp_path):
    r = cli("demo", "--onnx", SHIPPED, "--out", tmp_path / "demo", "--frames", "4", "--no-video")
    assert r.returncode == 0 and (tmp_path / "demo" / "metrics.json").is_file(), r.stderr
    artifacts = export(make_checkpoint(tmp_path / "x.pt", TINY), tmp_path / "art")  # untrained: scores ~0.01
    r = cli("demo", "--onnx", artifacts, "--out", tmp_path / "demo", "--frames", "2", "--no-video")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: the model tracked nothing")
    results = read_submission(tmp_path / "demo" / "tracks.json")["results"]
    assert len(results) == 2 and not any(results.values())
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == ["scenes", "tracks.json"]  # no old metrics
    assert sorted(p.name for p in (tmp_path / "demo" / "scenes").iterdir()) == ["synth-s1000-000"]
    assert len(json.loads((tmp_path / "demo" / "scenes" / "synth-s1000-000" / "scene.json").read_text())["frames"]) == 2


def test_demo_refuses_a_folder_holding_other_files_and_leaves_it(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    r = cli("demo", "--out", tmp_path / "mine", "--frames", "2", "--no-video")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "--out: holds files that a demo does not write" in r.stderr
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_demo_without_artifacts_says_so_in_one_line(tmp_path):
    r = cli("demo", "--onnx", tmp_path / "nothing", "--out", tmp_path / "demo")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--onnx" in r.stderr and "startrack export" in r.stderr
    assert not (tmp_path / "demo").exists()
