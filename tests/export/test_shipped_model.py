"""The shipped model: artifacts/tiny verifies, comes from artifacts/tiny.pt, and tracks a held-out scene; the
auxiliary head kept beside it was trained on its backbone."""

from pathlib import Path

import torch

from runtime.artifacts.manifest import read_manifest
from runtime.artifacts.ort_graphs import OrtGraphs
from runtime.core.regular_files import file_sha256
from runtime.scenes.reader import read_scene
from runtime.scenes.synth import write_scene
from runtime.tracking.model_config import PRESETS
from runtime.tracking.track_scene import track_scene
from startrack_model.aux_head import DenseAuxHead, dense_aux_loss, dense_targets, read_aux_head
from startrack_model.checkpoint import load_checkpoint, read_checkpoint
from startrack_model.clip_dataset import ClipDataset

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


def test_the_shipped_aux_head_fits_the_shipped_backbone(tmp_path):
    """On a scene never trained on, the kept head reads tiny.pt's features far better than a fresh head: what a
    warm restart (`train --init artifacts/tiny.pt --init-aux-head artifacts/tiny.aux_head.pt`) starts from."""
    state, head_cfg, meta = read_aux_head(ARTIFACTS / "tiny.aux_head.pt", PRESETS["tiny"])
    assert head_cfg == PRESETS["tiny"] and meta["created_by"] == "scripts/aux_head.py"
    model, cfg, _ = load_checkpoint(ARTIFACTS / "tiny.pt")
    scene = read_scene(write_scene(tmp_path, 1000, 0, 4, 800, 450))
    frames = ClipDataset([scene], cfg, clip_len=1, decode="exact")
    kept = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes)
    kept.load_state_dict(state)
    torch.manual_seed(0)
    fresh = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes)
    losses = {"kept": 0.0, "fresh": 0.0}
    with torch.no_grad():
        for k in range(len(scene.frames)):
            frame = frames.frame(scene, k)
            feat = model.extract_features(torch.from_numpy(frame.images))[0]
            targets = dense_targets(frame.targets.boxes, frame.targets.labels, frame.ego_to_img,
                                    image_hw=(cfg.image_height, cfg.image_width), feat_hw=tuple(feat.shape[-2:]),
                                    num_classes=cfg.num_classes)
            losses["kept"] += float(dense_aux_loss(kept, feat, targets))
            losses["fresh"] += float(dense_aux_loss(fresh, feat, targets))
    assert losses["kept"] < 0.5 * losses["fresh"], losses
