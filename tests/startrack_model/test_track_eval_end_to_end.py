"""End to end on the eager side: a synthetic scene, the tiny model, `startrack track`, then the official metrics."""

import json

import torch
from click.testing import CliRunner

from runtime.cli.main import main
from runtime.evaluation.submission import read_submission
from runtime.tracking.model_config import preset
from startrack_model.builder import build_model
from startrack_model.checkpoint import save_checkpoint


def test_tiny_model_tracks_a_synthetic_scene_and_eval_scores_it(tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["synth", "--out", str(tmp_path / "scenes"), "--scenes", "1", "--frames", "4",
                             "--seed", "3", "--width", "352", "--height", "198"])
    assert r.exit_code == 0, r.output
    scene = tmp_path / "scenes" / "synth-s3-000"
    torch.manual_seed(0)
    cfg = preset("tiny")
    save_checkpoint(tmp_path / "tiny.pt", build_model(cfg), cfg)
    # An untrained model scores every query near the 0.01 prior; birth = keep = 0 makes it track all of them,
    # so the evaluator has boxes to score whatever the weights.
    r = runner.invoke(main, ["track", "--ckpt", str(tmp_path / "tiny.pt"), "--scene", str(scene),
                             "--out", str(tmp_path / "tracks.json"), "--birth", "0", "--keep", "0"])
    assert r.exit_code == 0, r.output
    tokens = [f["token"] for f in json.loads((scene / "scene.json").read_text())["frames"]]
    results = read_submission(tmp_path / "tracks.json", expected_tokens=tokens)["results"]
    assert [len(results[t]) for t in tokens] == [100, 200, 300, 400]  # Q births a frame, none removed
    r = runner.invoke(main, ["eval", "--results", str(tmp_path / "tracks.json"), "--scenes", str(scene),
                             "--out", str(tmp_path / "metrics.json")])
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert 0.0 <= metrics["recall"] <= 1.0 and metrics["amota"] <= 1.0
    assert "overall" in r.output
