"""The shipped model: artifacts/tiny verifies, comes from artifacts/tiny.pt, and tracks a held-out scene."""

from pathlib import Path

from runtime.artifacts.manifest import read_manifest
from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.core.regular_files import file_sha256
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from runtime.tracking.model_config import PRESETS
from runtime.tracking.track_scene import track_scene
from startrack_model.checkpoint import read_checkpoint

ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


def test_the_shipped_graphs_are_the_shipped_checkpoint_exported():
    manifest = read_manifest(ARTIFACTS / "tiny")
    assert manifest.checkpoint_sha256 == file_sha256(ARTIFACTS / "tiny.pt")
    assert manifest.model_config == PRESETS["tiny"]
    ckpt = read_checkpoint(ARTIFACTS / "tiny.pt")
    assert "train" not in ckpt  # model-only: no optimiser state is shipped
    assert ckpt["config"] == PRESETS["tiny"]


def test_the_shipped_model_tracks_a_held_out_scene(tmp_path):
    graphs = OrtGraphs(ARTIFACTS / "tiny")
    scene = read_scene(write_scene(tmp_path, 1000, 0, 6, 800, 450))  # the demo's seed, never trained on
    results = track_scene(graphs, scene, graphs.thresholds, progress=False)
    assert len(results) == 6 and sum(map(len, results.values())) > 0
