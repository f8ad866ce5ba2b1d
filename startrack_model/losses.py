"""DETR3D's set losses for one decoder layer: sigmoid focal over every query row, weighted L1 on the matched
rows, both divided by the number of matched objects (DETR's normalisation)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

VELOCITY_CODE_WEIGHT = 0.2
CODE_WEIGHTS = (1.0,) * 8 + (VELOCITY_CODE_WEIGHT,) * 2  # [cx, cy, cz, log w, log l, log h, sin, cos] + [vx, vy]


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, *, alpha: float = 0.25,
                       gamma: float = 2.0) -> torch.Tensor:
    """logits, targets [N, K] (targets 0/1) -> sum over all N * K of alpha_t (1 - p_t)^gamma CE (Lin et al. 2017)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1.0 - p) * (1.0 - targets)
    alpha_t = alpha * targets + (1.0 - alpha) * (1.0 - targets)
    return (alpha_t * (1.0 - p_t) ** gamma * ce).sum()


def weighted_l1_loss(pred: torch.Tensor, target: torch.Tensor,
                     code_weights: tuple[float, ...] = CODE_WEIGHTS) -> torch.Tensor:
    """pred, target [M, 10] -> sum of code_weights * |pred - target| (centres in metres, as the head predicts)."""
    w = pred.new_tensor(code_weights)  # [10]
    return (torch.abs(pred - target) * w).sum()


@dataclass(frozen=True)
class LossWeights:
    cls: float = 2.0
    box: float = 0.25
    alpha: float = 0.25
    gamma: float = 2.0
    code_weights: tuple[float, ...] = CODE_WEIGHTS


def layer_losses(logits: torch.Tensor, boxes: torch.Tensor, target: torch.Tensor, gt_labels: torch.Tensor,
                 gt_boxes: torch.Tensor, weights: LossWeights = LossWeights()) -> tuple[torch.Tensor, torch.Tensor]:
    """One layer: logits [N, K], boxes [N, 10], target [N] (object index, -1 = no object), gt_labels [M],
    gt_boxes [M, 10] -> (weighted focal loss, weighted L1 loss), each divided by max(1, matched rows)."""
    logits, boxes = logits.float(), boxes.float()  # losses in float32 under bf16 autocast
    matched = torch.nonzero(target >= 0).squeeze(1)  # [P]
    obj = target[matched]  # [P]
    onehot = torch.zeros_like(logits)
    onehot[matched, gt_labels[obj]] = 1.0
    num = max(1, int(matched.numel()))
    cls = sigmoid_focal_loss(logits, onehot, alpha=weights.alpha, gamma=weights.gamma) / num
    box = weighted_l1_loss(boxes[matched], gt_boxes[obj], weights.code_weights) / num
    return weights.cls * cls, weights.box * box
