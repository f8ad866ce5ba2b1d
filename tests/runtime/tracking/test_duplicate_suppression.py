"""Duplicate suppression (thresholds.nms_radius) through `startrack infer` on the shipped model, which, like any
under-trained DETR-style decoder, finds some objects with more than one query at low thresholds."""

import itertools
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.evaluation.submission import read_submission
from runtime.scenes.synth import write_scene

SHIPPED = Path(__file__).resolve().parents[3] / "artifacts" / "tiny"
# the plain score: the manifest's range decay would reorder the written scores this test re-sorts by
LOW = ["--birth", "0.25", "--keep", "0.2", "--score-range-scale", "0"]


def infer(scene, out, *args):
    r = subprocess.run([sys.executable, "-m", "runtime", "infer", "--onnx", str(SHIPPED), "--scene", str(scene),
                        "--out", str(out), "--threads", "1", *LOW, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return read_submission(out)["results"]


def closest_same_class_pair(results) -> float:
    """The smallest bird's-eye distance between two boxes of one class in one frame (inf if none)."""
    best = np.inf
    for boxes in results.values():
        for a, b in itertools.combinations(boxes, 2):
            if a["tracking_name"] == b["tracking_name"]:
                best = min(best, float(np.linalg.norm(np.subtract(a["translation"][:2], b["translation"][:2]))))
    return best


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("nms"), 1000, 0, 4, 352, 192)


def test_nms_radius_leaves_no_two_boxes_of_a_class_that_close(scene, tmp_path):
    plain = infer(scene, tmp_path / "plain.json", "--nms-radius", "0")
    suppressed = infer(scene, tmp_path / "nms.json", "--nms-radius", "2")
    assert closest_same_class_pair(plain) < 2.0  # without it there are duplicates, so the test can fail
    assert closest_same_class_pair(suppressed) >= 2.0
    n_plain, n_nms = (sum(map(len, r.values())) for r in (plain, suppressed))
    assert 0 < n_nms < n_plain
    # In the first frame (the same decoder inputs either way) the suppressed boxes are exactly the plain ones
    # minus the duplicates: greedy, highest score first, per class.
    first = next(iter(plain))
    kept = []
    for box in sorted(plain[first], key=lambda b: -b["tracking_score"]):
        if all(k["tracking_name"] != box["tracking_name"]
               or np.linalg.norm(np.subtract(k["translation"][:2], box["translation"][:2])) >= 2.0 for k in kept):
            kept.append(box)
    assert len(kept) < len(plain[first])
    assert [b["translation"] for b in suppressed[first]] == [b["translation"] for b in kept]
