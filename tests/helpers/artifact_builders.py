"""Small configs, checkpoints, scenes and exports for the export/parity/manifest tests (not a test module).

TINY: the tiny preset at 96x176 with 20 queries. PAPER: the paper preset's shape (ResNet-101, C=256, 6 layers,
300 queries, 8 heads, LMM 8 x 32^2) at 96x176 instead of 1600x900 so it exports in about a minute.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from runtime.core.geometry import make_transform, yaw_to_matrix
from runtime.core.regular_files import file_sha256
from runtime.scenes.nuscenes_names import CAMERA_NAMES
from runtime.scenes.reader import read_scene
from runtime.scenes.scene import Box, Camera, Frame
from runtime.scenes.writer import SceneWriter
from runtime.tracking.model_config import PRESETS, PUBLISHED_FIELDS, ModelConfig
from startrack_model.builder import build_model
from startrack_model.checkpoint import save_checkpoint
from startrack_model.dcn import ModulatedDeformConv2d

TINY = dataclasses.replace(PRESETS["tiny"], name="tiny-test", image_height=96, image_width=176, num_queries=20)
# The published architectures at a small input; 90 rows pad to 96 inside the backbone graph.
DETR3D = dataclasses.replace(PRESETS["detr3d_r101"], name="detr3d-test", image_height=90, image_width=160,
                             num_queries=300)
MUTR3D = dataclasses.replace(PRESETS["mutr3d_r101"], name="mutr3d-test", image_height=90, image_width=160)
# Another config whose graphs must not pass for TINY's: same names, other widths.
OTHER = dataclasses.replace(TINY, name="other-test", embed_dims=64, ffn_dims=128)
# Final-layer class bias that puts an untrained model's scores across birth (0.4) and keep (0.35) on the
# synthetic scene below, so tracks are born and removed (measured; see test_end_to_end_parity.py).
STRADDLE_BIAS = -1.5
ROOT = Path(__file__).resolve().parents[2]


def make_rig(width: int, height: int) -> dict:
    """Six level cameras 60 degrees apart with 70 degree horizontal FOV, mounted 1.5 m up at the ego origin."""
    f = (width / 2.0) / math.tan(math.radians(35.0))
    k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    rig = {}
    for i, name in enumerate(CAMERA_NAMES):
        c, s = math.cos(math.radians(60.0 * i)), math.sin(math.radians(60.0 * i))
        axes = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # OpenCV x right, y down, z forward
        rig[name] = Camera(name, width, height, k, make_transform(axes, [0.0, 0.0, 1.5]))
    return rig


def make_checkpoint(path: Path, cfg: ModelConfig, seed: int = 0, class_bias: float | None = None) -> Path:
    """A freshly initialised model whose LMM and track embedding are moved off their exact-identity start
    (an identity graph would match bit for bit and prove nothing), and its deformable convolutions' offsets and
    masks off their zero start (a plain conv), with a frozen BatchNorm its residual branches scaled down (else 33
    identity-BN blocks of a fresh ResNet-101 compound to activations in the hundreds); class_bias replaces the final layer's class bias (the focal
    prior)."""
    torch.manual_seed(seed)
    model = build_model(cfg)
    with torch.no_grad():
        for p in list(model.lmm.parameters()) + list(model.track_embedding.parameters()):
            p.add_(0.02 * torch.randn_like(p))
        for m in model.modules():
            if isinstance(m, ModulatedDeformConv2d):  # offsets of a few pixels, masks away from 0.5
                m.conv_offset.weight.normal_(0.0, 0.02)
                m.conv_offset.bias.normal_(0.0, 1.0)
        if cfg.frozen_bn:  # a residual branch's last BN scale small, as a trained net's: activations stay O(1)
            for name, m in model.backbone.named_modules():
                if name.endswith(".bn3"):
                    m.weight.fill_(0.25)
        if class_bias is not None:
            model.decoder.heads[-1].cls_branch[-1].bias.fill_(class_bias)
    save_checkpoint(path, model, cfg, meta={"created_by": "tests", "seed": seed})
    return path


def cli(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runtime", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, env=env)


def export(ckpt: Path, out: Path) -> Path:
    """`startrack export` in a subprocess, the way a user runs it."""
    r = cli("export", "--ckpt", ckpt, "--out", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {out}: backbone.onnx, decoder.onnx, lmm.onnx, track_embedding.onnx"), r.stdout
    return out


def make_scene(path: Path, cfg: ModelConfig, frames: int = 24, seed: int = 0):
    """Six cameras at the model's input size; the ego drives forward and turns slowly; bright blobs
    appear, move and vanish in the images so the features (and the scores) change from frame to frame."""
    rng = np.random.default_rng(seed)
    h, w = cfg.image_height, cfg.image_width
    cameras = make_rig(w, h)
    yy, xx = np.mgrid[0:h, 0:w]
    blobs = [(rng.uniform(0, w), rng.uniform(0, h), rng.uniform(-6, 6), rng.uniform(-2, 2), rng.uniform(4, 12),
              rng.integers(0, frames), rng.integers(3, 12), rng.integers(0, 256, 3)) for _ in range(40)]
    base = rng.integers(0, 80, (len(cameras), h, w, 3))
    with SceneWriter(path) as writer:
        frame_list = []
        for f in range(frames):
            yaw = 0.02 * f
            pose = make_transform(yaw_to_matrix(yaw), [5.0 * f * math.cos(yaw), 5.0 * f * math.sin(yaw), 0.0])
            images = {}
            for v, name in enumerate(cameras):
                img = base[v].copy()
                for x0, y0, vx, vy, r, start, life, colour in blobs[v::len(cameras)] + blobs[:2]:
                    if start <= f < start + life:
                        d2 = (xx - x0 - vx * (f - start)) ** 2 + (yy - y0 - vy * (f - start)) ** 2
                        img[d2 < r * r] = colour
                images[name] = writer.write_image(f"images/{f:03d}_{name}.png", img.astype(np.uint8))
            frame_list.append(Frame(f"frame{f:03d}", 1_000_000 + 500_000 * f, pose, images))
        writer.set_scene("parity-test", cameras, frame_list)
        # One car 12 m ahead of the ego, driving along with it: ground truth for `startrack eval`.
        writer.set_annotations({fr.token: [Box("car-0", "car", fr.ego_to_world[:3, :3] @ [12.0, 0.0, 0.8]
                                               + fr.ego_to_world[:3, 3], np.array([1.9, 4.5, 1.6]),
                                               np.array([math.cos(0.01 * f), 0, 0, math.sin(0.01 * f)]),
                                               np.array([10.0, 0.0]), 20)]
                                for f, fr in enumerate(frame_list)})
    return read_scene(path)


def shared_tiny(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(checkpoint, artifacts dir, scene dir) of TINY with STRADDLE_BIAS, built once per test session and
    shared by several modules: treat them as read-only (copy before corrupting)."""
    root = tmp_path_factory.getbasetemp() / "shared-tiny"
    ckpt, artifacts, scene = root / "tiny.pt", root / "artifacts", root / "scene"
    if not (artifacts / "manifest.json").is_file():  # the export is written last, atomically
        root.mkdir(exist_ok=True)
        make_checkpoint(ckpt, TINY, class_bias=STRADDLE_BIAS)
        make_scene(scene, TINY)
        export(ckpt, artifacts)
    return ckpt, artifacts, scene


def legacy_decoder(artifacts) -> str:
    """decoder.onnx with its projection input named as before /6 (ego_to_img); -> the file's new sha256."""
    import onnx

    path = artifacts / "decoder.onnx"
    model = onnx.load(str(path))
    for i in model.graph.input:
        i.name = "ego_to_img" if i.name == "model_to_img" else i.name
    for node in model.graph.node:
        node.input[:] = ["ego_to_img" if n == "model_to_img" else n for n in node.input]
    onnx.save_model(model, str(path))
    return file_sha256(path)


def as_format(m: dict, fmt: str, artifacts=None) -> dict:
    """An export's manifest (format /6) rewritten as an older format: /1 to /5 name the decoder's projection
    input ego_to_img (artifacts: the folder whose decoder.onnx is renamed to match), hold no fp32_ops and no
    published-architecture config field; /1 to /4 have no score_range_scale, /1 to /3 no nms_radius, /1 and /2
    no precision and no calibration (and /1 no max_tracks, which the caller removes)."""
    m["format"] = fmt
    if fmt != "startrack.artifacts/6":
        for g in m["graphs"].values():
            g.pop("fp32_ops")
        for name in PUBLISHED_FIELDS:
            m["config"].pop(name)
        if artifacts is not None:
            m["graphs"]["decoder"]["sha256"] = legacy_decoder(artifacts)
            for t in m["graphs"]["decoder"]["inputs"]:
                t["name"] = "ego_to_img" if t["name"] == "model_to_img" else t["name"]
    if fmt not in ("startrack.artifacts/5", "startrack.artifacts/6"):
        del m["thresholds"]["score_range_scale"]
    if fmt not in ("startrack.artifacts/4", "startrack.artifacts/5", "startrack.artifacts/6"):
        del m["thresholds"]["nms_radius"]
    if fmt not in ("startrack.artifacts/3", "startrack.artifacts/4", "startrack.artifacts/5", "startrack.artifacts/6"):
        m.pop("calibration")
        for g in m["graphs"].values():
            g.pop("precision")
    return m
