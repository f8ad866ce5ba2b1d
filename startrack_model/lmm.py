"""Latent motion model (paper Sec. III-C): a hyper-network (TfNet) turns a rigid transform into a block-diagonal
latent transform K and offset, applied as out_proj(K @ in_proj(q) + offset)."""

from __future__ import annotations

import torch
from torch import nn


def rigid_to_9d(tf: torch.Tensor) -> torch.Tensor:
    """Rigid transforms [..., 4, 4] -> [..., 9] = [R[:, 0], R[:, 1], t] (6D rotation of Zhou et al. 2019, metres);
    the torch twin of runtime.core.geometry.rigid_to_9d, for training."""
    return torch.cat([tf[..., :3, 0], tf[..., :3, 1], tf[..., :3, 3]], dim=-1)  # [..., 9]


class TfNet(nn.Module):
    """MLP 9 -> hidden -> h * d * d + h * d: the h diagonal blocks of K and the C-dim latent offset.

    The last layer starts with zero weights and a bias of identity blocks and zero offset, so at
    initialisation K = I and offset = 0 for every transform."""

    def __init__(self, *, num_heads: int, head_dims: int, hidden_dims: int, in_dims: int = 9):
        super().__init__()
        self.num_heads = num_heads
        self.head_dims = head_dims
        n_blocks = num_heads * head_dims * head_dims
        self.mlp = nn.Sequential(nn.Linear(in_dims, hidden_dims), nn.ReLU(inplace=True),
                                 nn.Linear(hidden_dims, n_blocks + num_heads * head_dims))
        last = self.mlp[-1]
        nn.init.zeros_(last.weight)
        with torch.no_grad():
            eye = torch.eye(head_dims).expand(num_heads, head_dims, head_dims).reshape(n_blocks)  # [h * d * d]
            last.bias.copy_(torch.cat([eye, torch.zeros(num_heads * head_dims)]))

    def forward(self, transform: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """transform [T, 9] -> blocks [T, h, d, d], offset [T, C]."""
        t = transform.shape[0]
        h, d = self.num_heads, self.head_dims
        out = self.mlp(transform)  # [T, h*d*d + C]
        blocks = out[:, :h * d * d].reshape(t, h, d, d)  # [T, h, d, d]
        return blocks, out[:, h * d * d:]


class LatentMotionModel(nn.Module):
    """LMM(q, transform) = out_proj(blockdiag(K) @ in_proj(q) + offset). Pure: the caller applies it twice
    with the same instance (object motion, then ego motion), so both share every weight.

    in_proj and out_proj start as exact identities (eye weights, zero bias) and TfNet as K = I, offset = 0,
    so at initialisation LMM(q, any transform) == q bit for bit."""

    def __init__(self, *, embed_dims: int, num_heads: int, hidden_dims: int):
        super().__init__()
        assert embed_dims % num_heads == 0
        self.num_heads = num_heads
        self.head_dims = embed_dims // num_heads
        self.in_proj = nn.Linear(embed_dims, embed_dims)
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        self.tfnet = TfNet(num_heads=num_heads, head_dims=self.head_dims, hidden_dims=hidden_dims)
        for lin in (self.in_proj, self.out_proj):
            with torch.no_grad():
                lin.weight.copy_(torch.eye(embed_dims))
            nn.init.zeros_(lin.bias)

    def latent_transform(self, latent: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
        """latent [T, C] (already in-projected), transform [T, 9] -> blockdiag(K) @ latent + offset [T, C]."""
        t = latent.shape[0]
        blocks, offset = self.tfnet(transform)  # [T, h, d, d], [T, C]
        x = latent.reshape(t, self.num_heads, self.head_dims, 1)  # [T, h, d, 1]
        moved = torch.matmul(blocks, x).reshape(t, self.num_heads * self.head_dims)  # [T, C]
        return moved + offset

    def forward(self, query: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
        """query [T, C], transform [T, 9] -> moved query [T, C]."""
        return self.out_proj(self.latent_transform(self.in_proj(query), transform))
