"""Reference points: inverse sigmoid, pc_range (de)normalisation and the MLP that encodes them as positions."""

from __future__ import annotations

import torch
from torch import nn


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """log(x / (1 - x)) with both terms clamped at eps, so refs on the [0, 1] border stay finite (MUTR3D)."""
    x = x.clamp(min=0.0, max=1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def denormalize_ref(ref: torch.Tensor, pc_range: tuple[float, ...]) -> torch.Tensor:
    """[..., 3] in [0, 1] over pc_range -> metres in the ego frame."""
    low = ref.new_tensor(pc_range[:3])
    high = ref.new_tensor(pc_range[3:])
    return ref * (high - low) + low


class RefPositionEncoder(nn.Module):
    """Position embedding of a normalised reference point: MLP(inverse_sigmoid(ref)), 3 -> C -> C (DETR3D)."""

    def __init__(self, *, embed_dims: int, in_dims: int = 3):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True),
            nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True),
        )

    def forward(self, ref: torch.Tensor) -> torch.Tensor:
        """ref [N, 3] in [0, 1] -> pos [N, C]."""
        return self.mlp(inverse_sigmoid(ref))
