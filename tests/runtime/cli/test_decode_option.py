"""`--decode` on infer: reduced by default, exact on request, the same in one process or a pool, on the shipped
model and scenes at exactly twice its input size (704x384), where the two decodes differ."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from runtime.scenes.synth import write_scene

SHIPPED = Path(__file__).resolve().parents[3] / "artifacts" / "tiny"
LOW = ["--birth", "0.1", "--keep", "0.1"]  # boxes in every frame, so the bytes say something


def startrack(*args):
    return subprocess.run([sys.executable, "-m", "runtime", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("split")
    for i in range(2):
        write_scene(root, 5, i, 2, 704, 384)
    return root


def infer(split, out, *extra):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", split, "--out", out, *LOW, *extra)
    assert r.returncode == 0, r.stderr
    return hashlib.sha256(Path(out).read_bytes()).hexdigest()


def test_reduced_is_the_default_exact_differs_and_a_pool_decodes_as_one_process(split, tmp_path):
    default = infer(split, tmp_path / "default.json")
    assert infer(split, tmp_path / "reduced.json", "--decode", "reduced") == default
    exact = infer(split, tmp_path / "exact.json", "--decode", "exact")
    assert exact != default
    assert infer(split, tmp_path / "exact2.json", "--decode", "exact", "--jobs", "2", "--threads", "1") == exact
    boxes = json.loads((tmp_path / "exact.json").read_text())["results"]
    assert len(boxes) == 4 and all(boxes.values())


def test_an_unknown_decode_is_one_line_and_exit_2(split, tmp_path):
    r = startrack("infer", "--onnx", SHIPPED, "--scenes", split, "--out", tmp_path / "x.json", "--decode", "fast")
    assert r.returncode == 2 and "'fast' is not one of 'reduced', 'exact'" in r.stderr
    assert not (tmp_path / "x.json").exists()
