"""scripts/plot_long_run.py: the shipped curve draws; --add appends score rows at one setting, at their step plus
the offset (or --at); a bad curve or score file is one line naming it, exit 2, nothing written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
SCRIPT = ROOT / "scripts" / "plot_long_run.py"
POINT = {"series": "first run, single-frame", "backbone_steps": 2000, "amota": 0.05, "recall": 0.2, "ids": 30}


def score_row(step, birth, keep, nms, scale, amota):
    return {"checkpoint": f"run.step{step}.pt", "step": step, "birth": birth, "keep": keep, "nms_radius": nms,
            "score_range_scale": scale, "amota": amota, "recall": 0.25, "ids": 7.0}


def plot(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_the_shipped_curve_draws_every_point(tmp_path):
    curve = ROOT / "artifacts" / "long_run_curve.json"
    r = plot(curve, tmp_path / "curve.png")
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == f"wrote {tmp_path / 'curve.png'}: {len(json.loads(curve.read_text()))} points"
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_add_appends_the_rows_of_one_setting_at_step_plus_offset(tmp_path):
    curve = tmp_path / "curve.json"
    curve.write_text(json.dumps([POINT]))
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps([score_row(2000, 0.4, 0.35, 6.0, 160.0, 0.08),
                                  score_row(2000, 0.35, 0.3, 4.0, 160.0, 0.09),
                                  score_row(4000, 0.4, 0.35, 6.0, 160.0, 0.1)]))
    r = plot(curve, tmp_path / "c.png", "--add", scores, "--series", "restart", "--offset", 24750,
             "--setting", "0.4/0.35/6/160")
    assert r.returncode == 0, r.stderr
    assert json.loads(curve.read_text()) == [
        POINT, {"series": "restart", "backbone_steps": 26750, "amota": 0.08, "recall": 0.25, "ids": 7.0},
        {"series": "restart", "backbone_steps": 28750, "amota": 0.1, "recall": 0.25, "ids": 7.0}]
    r = plot(curve, tmp_path / "c.png", "--add", scores, "--series", "milestone", "--at", 41400,
             "--setting", "0.35/0.3/4/160")
    assert r.returncode == 0, r.stderr
    assert json.loads(curve.read_text())[-1] == {"series": "milestone", "backbone_steps": 41400, "amota": 0.09,
                                                  "recall": 0.25, "ids": 7.0}


@pytest.mark.parametrize("text, field", [
    ("{not json", "points"),
    ('{"series": "x"}', "points"),
    (json.dumps([{**POINT, "extra": 1}]), "points[0]"),
    (json.dumps([POINT, {**POINT, "backbone_steps": "2000"}]), "points[1]"),
    (json.dumps([{**POINT, "amota": True}]), "points[0]"),
])
def test_a_bad_curve_is_one_line_and_no_png(tmp_path, text, field):
    curve = tmp_path / "curve.json"
    curve.write_text(text)
    r = plot(curve, tmp_path / "c.png")
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and str(curve) in r.stderr and field in r.stderr, r.stderr
    assert not (tmp_path / "c.png").exists()


@pytest.mark.parametrize("rows, setting, problem", [
    ([score_row(2000, 0.4, 0.35, 6.0, 160.0, 0.08)], "0.35/0.3/4/160", "no row at the setting 0.35/0.3/4/160"),
    ([{"step": 2000}], "0.4/0.35/6/160", "not a score_checkpoints.py output"),
])
def test_bad_scores_leave_the_curve_as_it_was(tmp_path, rows, setting, problem):
    curve = tmp_path / "curve.json"
    before = json.dumps([POINT])
    curve.write_text(before)
    scores = tmp_path / "scores.json"
    scores.write_text(json.dumps(rows))
    r = plot(curve, tmp_path / "c.png", "--add", scores, "--series", "s", "--setting", setting)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and str(scores) in r.stderr and problem in r.stderr, r.stderr
    assert curve.read_text() == before and not (tmp_path / "c.png").exists()
