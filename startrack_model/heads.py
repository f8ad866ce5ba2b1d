"""Per-layer prediction heads: class logits and the 10-number box code, centres refined in logit space.
PredictionHeads is DETR3D's (one reg branch); Mutr3DPredictionHeads is MUTR3D's (reg, direction and velocity
branches, log sizes accumulated across layers)."""

from __future__ import annotations

import math

import torch
from torch import nn

from startrack_model.positional import denormalize_ref, inverse_sigmoid

Z_ORIGINS = ("gravity", "bottom")  # where the raw regressed z sits on the box (Mutr3DPredictionHeads)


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


def _regression_mlp(*, embed_dims: int, out_dims: int, num_fcs: int) -> nn.Sequential:
    """(Linear-ReLU) x num_fcs, Linear -> out_dims: parameter indices 0, 2, .., 2 * num_fcs (MUTR3D's)."""
    layers: list[nn.Module] = []
    for _ in range(num_fcs):
        layers += [nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(embed_dims, out_dims))
    return nn.Sequential(*layers)


class Mutr3DPredictionHeads(nn.Module):
    """MUTR3D's per-layer heads: cls_branch as PredictionHeads', reg_branch -> 6 in MUTR3D's order
    [cx, cy, log w, log l, cz, log h] (so published weights copy over unpermuted), direction_branch -> (sin, cos),
    velo_branch -> (vx, vy). The log size is a delta on the size the layer is given (the decoder carries it), so
    layer l reports init + sum of deltas 0..l.

    z_origin "bottom": the net's raw z is a bottom centre (MUTR3D trains on bottom-centre targets and reports that
    z as the centre); boxes then carry the gravity centre, raw z + exp(log h) / 2, while the refined reference
    point, which the next layer and the next frame start from, stays the raw prediction. "gravity": boxes carry
    the raw z, as PredictionHeads does."""

    def __init__(self, *, embed_dims: int, num_classes: int, pc_range: tuple[float, ...], num_fcs: int = 2,
                 prior_prob: float = 0.01, z_origin: str = "gravity"):
        super().__init__()
        if z_origin not in Z_ORIGINS:
            raise ValueError(f"z_origin: expected one of {Z_ORIGINS}, got {z_origin!r}")
        self.pc_range = tuple(float(x) for x in pc_range)
        self.z_origin = z_origin
        cls_layers: list[nn.Module] = []
        for _ in range(num_fcs):
            cls_layers += [nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims), nn.ReLU(inplace=True)]
        cls_layers.append(nn.Linear(embed_dims, num_classes))
        self.cls_branch = nn.Sequential(*cls_layers)
        self.reg_branch = _regression_mlp(embed_dims=embed_dims, out_dims=6, num_fcs=num_fcs)
        self.direction_branch = _regression_mlp(embed_dims=embed_dims, out_dims=2, num_fcs=num_fcs)
        self.velo_branch = _regression_mlp(embed_dims=embed_dims, out_dims=2, num_fcs=num_fcs)
        nn.init.constant_(self.cls_branch[-1].bias, -math.log((1.0 - prior_prob) / prior_prob))

    def classify(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, C] -> logits [N, K]."""
        return self.cls_branch(x)

    def regress(self, x: torch.Tensor, ref: torch.Tensor,
                log_size: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, C], ref [N, 3] and log_size [N, 3] (log w, log l, log h) this layer starts from ->
        (refined ref [N, 3] in [0, 1], boxes [N, 10] = [cx, cy, cz metres, log w, log l, log h, sin, cos, vx, vy]);
        boxes[:, 3:6] = log_size + this layer's delta is the size the next layer starts from."""
        t = self.reg_branch(x)  # [N, 6] = cx, cy, log w, log l, cz, log h
        centre_delta = torch.cat([t[:, 0:2], t[:, 4:5]], dim=1)  # [N, 3] x, y, z
        size_delta = torch.cat([t[:, 2:4], t[:, 5:6]], dim=1)  # [N, 3] w, l, h
        new_ref = torch.sigmoid(centre_delta + inverse_sigmoid(ref))
        size = log_size + size_delta  # [N, 3]
        centre = denormalize_ref(new_ref, self.pc_range)  # [N, 3] metres
        if self.z_origin == "bottom":
            centre = torch.cat([centre[:, 0:2], centre[:, 2:3] + torch.exp(size[:, 2:3]) * 0.5], dim=1)
        boxes = torch.cat([centre, size, self.direction_branch(x), self.velo_branch(x)], dim=1)  # [N, 10]
        return new_ref, boxes
