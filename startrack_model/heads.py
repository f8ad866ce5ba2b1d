"""Per-layer prediction heads (DETR3D): class logits and the 10-number box code, centres refined in logit space."""

from __future__ import annotations

import math

import torch
from torch import nn

from startrack_model.positional import denormalize_ref, inverse_sigmoid


class PredictionHeads(nn.Module):
    """Classification MLP (Linear-LN-ReLU x num_fcs, Linear -> K) and regression MLP (Linear-ReLU x num_fcs,
    Linear -> 10). The regressed centre is a delta on inverse_sigmoid(ref) so each layer refines the last."""

    def __init__(self, *, embed_dims: int, num_classes: int, pc_range: tuple[float, ...], code_size: int = 10,
                 num_fcs: int = 2, prior_prob: float = 0.01):
        super().__init__()
        self.pc_range = tuple(float(x) for x in pc_range)
        cls_layers: list[nn.Module] = []
        reg_layers: list[nn.Module] = []
        for _ in range(num_fcs):
            cls_layers += [nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True)]
            reg_layers += [nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True)]
        cls_layers.append(nn.Linear(embed_dims, num_classes))
        reg_layers.append(nn.Linear(embed_dims, code_size))
        self.cls_branch = nn.Sequential(*cls_layers)
        self.reg_branch = nn.Sequential(*reg_layers)
        # Focal-loss prior (Lin et al. 2017): every class starts at probability prior_prob.
        nn.init.constant_(self.cls_branch[-1].bias, -math.log((1.0 - prior_prob) / prior_prob))

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, C] -> logits [N, K]."""
        return self.cls_branch(x)

    def regress(self, x: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, C], ref [N, 3] (this layer's input reference) -> (refined ref [N, 3] in [0, 1],
        boxes [N, 10] = [cx, cy, cz metres, log w, log l, log h, sin, cos, vx, vy])."""
        delta = self.reg_branch(x)  # [N, 10]
        new_ref = torch.sigmoid(delta[:, 0:3] + inverse_sigmoid(ref))
        boxes = torch.cat([denormalize_ref(new_ref, self.pc_range), delta[:, 3:]], dim=1)  # [N, 10]
        return new_ref, boxes
