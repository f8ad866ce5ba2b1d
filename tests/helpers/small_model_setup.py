"""A model small enough that every test builds its own in well under a second, and a camera rig to go with it."""

from __future__ import annotations

import numpy as np
import torch

from runtime.tracking.model_config import ModelConfig
from startrack_model.builder import build_model

SMALL = ModelConfig(name="unit", backbone_depth=18, backbone_width=8, fpn_start_stage=2, fpn_levels=3,
                    embed_dims=32, num_layers=2, num_queries=10, num_heads=4, ffn_dims=64, lmm_heads=4,
                    image_height=64, image_width=96, num_cams=2)
# Ego (x forward, y left, z up) -> OpenCV camera (x right, y down, z forward).
EGO_TO_CAM_FORWARD = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def small_model(seed: int = 0, cfg: ModelConfig = SMALL):
    torch.manual_seed(seed)
    return build_model(cfg).eval()


def randomize(module: torch.nn.Module, seed: int = 1, std: float = 0.1) -> None:
    """Move every parameter off its (often identity) initialisation, so tests see a general network."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(std * torch.randn(p.shape, generator=gen))


def rig(cfg: ModelConfig = SMALL) -> np.ndarray:
    """ego_to_img [V, 4, 4]: camera 0 looks forward, camera 1 backward, both with focal W/2 at the image centre."""
    w, h = cfg.image_width, cfg.image_height
    k = np.eye(4)
    k[:3, :3] = [[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1]]
    turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # yaw by 180 degrees
    mats = [k @ EGO_TO_CAM_FORWARD, k @ EGO_TO_CAM_FORWARD @ turn]
    return np.stack([mats[i % 2] for i in range(cfg.num_cams)]).astype(np.float32)  # [V, 4, 4]


def frame_inputs(cfg: ModelConfig = SMALL, num_tracks: int = 2, seed: int = 0):
    """(images uint8 [V, H, W, 3], ego_to_img [V, 4, 4], track_query [T, C], track_ref [T, 3]) as numpy."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (cfg.num_cams, cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
    track_query = rng.standard_normal((num_tracks, cfg.embed_dims)).astype(np.float32)
    track_ref = rng.uniform(0.05, 0.95, (num_tracks, 3)).astype(np.float32)
    return images, rig(cfg), track_query, track_ref
