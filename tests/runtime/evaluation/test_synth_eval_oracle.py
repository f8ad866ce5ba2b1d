"""The whole evaluation path on the synthetic world: synth -> gt-tracks -> eval scores the oracle perfectly."""

import json

from click.testing import CliRunner

from runtime.cli.main import main


def test_synth_then_eval_of_the_ground_truth_prints_amota_one(tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["synth", "--out", str(tmp_path / "scenes"), "--scenes", "2", "--frames", "10",
                             "--seed", "11", "--width", "320", "--height", "180"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["gt-tracks", "--scenes", str(tmp_path / "scenes"), "--out", str(tmp_path / "gt.json")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["eval", "--results", str(tmp_path / "gt.json"), "--scenes", str(tmp_path / "scenes"),
                             "--out", str(tmp_path / "metrics.json")])
    assert r.exit_code == 0, r.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["amota"] >= 0.99 and metrics["recall"] == 1.0 and metrics["ids"] == 0
    overall = [line for line in r.output.splitlines() if line.lower().startswith("overall")]
    assert overall, r.output
    assert len(metrics["label_metrics"]["gt"]) == 7
