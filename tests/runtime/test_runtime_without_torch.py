"""`startrack infer` with torch made unimportable: it tracks a scene from the exported graphs alone, writes a
submission the official evaluator accepts, and refuses bad artifacts or an unavailable provider with exit 2."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from artifact_builders import ROOT, cli, shared_tiny  # noqa: E402

from runtime.artifacts.ort_graphs import OrtGraphs  # noqa: E402
from runtime.evaluation.submission import read_submission  # noqa: E402
from runtime.scenes.reader import read_scene  # noqa: E402
from runtime.tracking.track_scene import track_scene  # noqa: E402

# The command runs in an interpreter where `import torch` raises ImportError (a shim package first on the
# path, as if torch were not installed) and must not have loaded torch, onnx, startrack_model or export.
RUN = ("import sys; from runtime.cli.main import main; main(sys.argv[1:], standalone_mode=False); "
       "loaded = [m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx', 'startrack_model', 'export')]; "
       "assert not loaded, loaded")


@pytest.fixture(scope="module")
def no_torch_env(tmp_path_factory):
    shim = tmp_path_factory.mktemp("no-torch")
    (shim / "torch").mkdir()
    (shim / "torch" / "__init__.py").write_text("raise ImportError('torch is not installed (test shim)')\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim), str(ROOT)])}


def startrack_without_torch(env, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", RUN, *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          env=env)


def test_the_shim_really_blocks_torch(no_torch_env):
    r = subprocess.run([sys.executable, "-c", "import torch"], cwd=ROOT, capture_output=True, text=True,
                       env=no_torch_env)
    assert r.returncode == 1 and "ImportError: torch is not installed (test shim)" in r.stderr


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    _, artifacts, scene = shared_tiny(tmp_path_factory)
    return artifacts, scene


@pytest.fixture(scope="module")
def inferred(shared, no_torch_env, tmp_path_factory):
    artifacts, scene = shared
    out = tmp_path_factory.mktemp("infer") / "tracks.json"
    r = startrack_without_torch(no_torch_env, "infer", "--onnx", artifacts, "--scene", scene, "--out", out,
                                "--threads", "2")
    assert r.returncode == 0, r.stderr
    return r, out


def test_infer_runs_without_torch_and_writes_every_frame(shared, inferred):
    artifacts, scene_dir = shared
    r, out = inferred
    scene = read_scene(scene_dir)
    sub = read_submission(out, expected_tokens=[f.token for f in scene.frames])
    boxes = sum(map(len, sub["results"].values()))
    assert boxes > 0
    assert r.stderr.strip().endswith(f"wrote {boxes} boxes over {len(scene.frames)} frames to {out}")
    assert "tracking parity-test" in r.stderr  # the progress bar
    assert r.stdout == ""
    expected = track_scene(OrtGraphs(artifacts, threads=2), scene, progress=False)  # the same graphs in-process
    assert list(expected) == list(sub["results"])
    for token, boxes in expected.items():
        assert [b["tracking_id"] for b in boxes] == [b["tracking_id"] for b in sub["results"][token]]
        for ours, theirs in zip(boxes, sub["results"][token]):
            for key in ("translation", "size", "rotation", "velocity", "tracking_score"):
                np.testing.assert_allclose(theirs[key], ours[key], rtol=0, atol=1e-5)


def test_infer_output_is_accepted_by_the_official_evaluator(shared, inferred, tmp_path):
    _, scene = shared
    _, out = inferred
    r = cli("eval", "--results", out, "--scenes", scene, "--out", tmp_path / "metrics.json")
    assert r.returncode == 0, r.stderr
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"amota", "amotp", "mota", "ids"} <= set(metrics)


def test_command_line_thresholds_override_the_manifest(shared, no_torch_env, tmp_path):
    artifacts, scene = shared
    out = tmp_path / "tracks.json"
    r = startrack_without_torch(no_torch_env, "infer", "--onnx", artifacts, "--scene", scene, "--out", out,
                                "--birth", "0.99")
    assert r.returncode == 0, r.stderr
    results = json.loads(out.read_text())["results"]
    assert len(results) == 24 and all(boxes == [] for boxes in results.values())  # nothing scores 0.99


def test_infer_refuses_an_unavailable_provider_with_one_line(shared, no_torch_env, tmp_path):
    artifacts, scene = shared
    r = startrack_without_torch(no_torch_env, "infer", "--onnx", artifacts, "--scene", scene,
                                "--out", tmp_path / "t.json", "--provider", "cuda")
    assert r.returncode == 2
    assert r.stderr.startswith("error: <command line>: --provider: cuda: this onnxruntime ")
    assert "has no CUDAExecutionProvider" in r.stderr and len(r.stderr.splitlines()) == 1
    assert not (tmp_path / "t.json").exists()


def test_infer_refuses_corrupted_artifacts_with_one_line(shared, no_torch_env, tmp_path):
    artifacts, scene = shared
    bad = tmp_path / "artifacts"
    shutil.copytree(artifacts, bad)
    (bad / "backbone.onnx").write_bytes(b"\x00" * 10)
    r = startrack_without_torch(no_torch_env, "infer", "--onnx", bad, "--scene", scene, "--out", tmp_path / "t.json")
    assert r.returncode == 2
    assert r.stderr.startswith(f"error: {bad / 'backbone.onnx'}: sha256: file hashes to ")
    assert len(r.stderr.splitlines()) == 1
    assert not (tmp_path / "t.json").exists()
