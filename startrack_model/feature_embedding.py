"""MUTR3D's feature position embedding: every FPN map gets a fixed 2D sine encoding plus learned level and
camera embeddings before the decoder samples it (DETR3D adds nothing)."""

from __future__ import annotations

import math

import torch
from torch import nn


def sine_position_encoding(*, height: int, width: int, num_feats: int, temperature: float = 10000.0,
                           scale: float = 2 * math.pi, eps: float = 1e-6, offset: float = -0.5,
                           device: torch.device | None = None) -> torch.Tensor:
    """mmdet's SinePositionalEncoding(normalize=True) of an all-valid H x W mask -> [2 * num_feats, H, W]:
    channels [0, num_feats) encode the row, the rest the column; within each, even channels sin, odd cos.

    Computed separably, one row table and one column table, since on an all-valid mask mmdet's cumsum is
    just 1..H along y (1..W along x); every element goes through mmdet's own float32 operations."""
    y = torch.arange(1, height + 1, dtype=torch.float32, device=device)  # [H], = cumsum of the all-ones mask
    x = torch.arange(1, width + 1, dtype=torch.float32, device=device)  # [W]
    y = (y + offset) / (y[-1:] + eps) * scale
    x = (x + offset) / (x[-1:] + eps) * scale
    dim_t = torch.arange(num_feats, dtype=torch.float32, device=device)  # [F]
    dim_t = temperature ** (2 * (dim_t // 2) / num_feats)
    pos_y = y[:, None] / dim_t  # [H, F]
    pos_x = x[:, None] / dim_t  # [W, F]
    pos_y = torch.stack((pos_y[:, 0::2].sin(), pos_y[:, 1::2].cos()), dim=2).reshape(height, num_feats)  # [H, F]
    pos_x = torch.stack((pos_x[:, 0::2].sin(), pos_x[:, 1::2].cos()), dim=2).reshape(width, num_feats)  # [W, F]
    return torch.cat([pos_y.transpose(0, 1)[:, :, None].expand(num_feats, height, width),
                      pos_x.transpose(0, 1)[:, None, :].expand(num_feats, height, width)], dim=0)  # [2F, H, W]


class FeaturePositionEmbedding(nn.Module):
    """feat_l + sine(H_l, W_l) + level_embeds[l] + cam_embeds[v], in MUTR3D's order of additions.

    The sine tables depend only on each level's static H_l x W_l, so they are computed from the shapes in
    forward (constants to torch.export) and no buffer is saved: the state_dict holds only the two embeddings."""

    def __init__(self, *, embed_dims: int, num_levels: int, num_cams: int):
        super().__init__()
        assert embed_dims % 2 == 0, "half the channels encode y, half x"
        self.embed_dims = embed_dims
        self.level_embeds = nn.Parameter(torch.empty(num_levels, embed_dims))
        self.cam_embeds = nn.Parameter(torch.empty(num_cams, embed_dims))
        nn.init.normal_(self.level_embeds)  # MUTR3D's init_weights
        nn.init.normal_(self.cam_embeds)

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """feats L x [V, C, H_l, W_l] -> L x [V, C, H_l, W_l], position-augmented (the maps cross-attention samples)."""
        assert len(feats) == len(self.level_embeds)
        out = []
        for level, feat in enumerate(feats):
            v, c, h, w = feat.shape
            assert c == self.embed_dims and v == len(self.cam_embeds)
            pos = sine_position_encoding(height=h, width=w, num_feats=c // 2, device=feat.device)  # [C, H, W]
            pos = (pos[None] + self.level_embeds[level].view(1, c, 1, 1)) + self.cam_embeds.view(v, c, 1, 1)
            out.append(feat + pos.to(feat.dtype))  # [V, C, H, W]
        return out
