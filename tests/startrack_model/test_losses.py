"""Set losses against hand computations: focal on a 2x2 case, the 0.2 velocity code weight, DETR normalisation."""

import math

import pytest
import torch

from startrack_model.losses import CODE_WEIGHTS, layer_losses, sigmoid_focal_loss, weighted_l1_loss


def focal_by_hand(x: float, t: int, alpha=0.25, gamma=2.0) -> float:
    p = 1.0 / (1.0 + math.exp(-x))
    return alpha * (1 - p) ** gamma * -math.log(p) if t else (1 - alpha) * p ** gamma * -math.log(1 - p)


def test_focal_loss_2x2_by_hand():
    logits = torch.tensor([[0.0, 2.0], [-1.0, 1.0]], dtype=torch.float64)
    targets = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    expected = focal_by_hand(0.0, 1) + focal_by_hand(2.0, 0) + focal_by_hand(-1.0, 0) + focal_by_hand(1.0, 1)
    assert float(sigmoid_focal_loss(logits, targets)) == pytest.approx(expected, rel=1e-12)


def test_l1_weights_velocity_by_0_2():
    assert CODE_WEIGHTS == (1.0,) * 8 + (0.2, 0.2)
    zero = torch.zeros(1, 10, dtype=torch.float64)
    assert float(weighted_l1_loss(zero + 1.0, zero)) == pytest.approx(8.4)
    vx_only = zero.clone()
    vx_only[0, 8] = -3.0
    assert float(weighted_l1_loss(vx_only, zero)) == pytest.approx(0.6)
    cx_only = zero.clone()
    cx_only[0, 0] = -3.0  # metres
    assert float(weighted_l1_loss(cx_only, zero)) == pytest.approx(3.0)


def test_layer_losses_supervise_matched_rows_and_divide_by_their_count():
    # Rows: 0 -> object 1, 1 -> no object, 2 -> object 0. Classes K = 2.
    logits = torch.tensor([[0.0, 2.0], [-1.0, 1.0], [0.5, -0.5]], dtype=torch.float64)
    boxes = torch.zeros(3, 10, dtype=torch.float64)
    boxes[1] = 100.0  # an unmatched row's box is never supervised
    gt_labels = torch.tensor([0, 1])
    gt_boxes = torch.zeros(2, 10, dtype=torch.float64)
    gt_boxes[0, 0] = 4.0  # object 0 is 4 m off row 2 in x
    gt_boxes[1, 9] = 1.0  # object 1 differs from row 0 by 1 m/s in vy
    cls, box = layer_losses(logits, boxes, torch.tensor([1, -1, 0]), gt_labels, gt_boxes)
    onehot = torch.tensor([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    assert float(cls) == pytest.approx(2.0 * float(sigmoid_focal_loss(logits.float(), onehot.float())) / 2, rel=1e-6)
    assert float(box) == pytest.approx(0.25 * (4.0 + 0.2) / 2, rel=1e-6)


def test_a_frame_without_objects_still_pushes_every_score_down():
    logits = torch.tensor([[1.0, -1.0]], requires_grad=True)
    cls, box = layer_losses(logits, torch.zeros(1, 10), torch.tensor([-1]), torch.zeros(0, dtype=torch.long),
                            torch.zeros(0, 10))
    assert float(box) == 0.0
    assert float(cls.detach()) == pytest.approx(2.0 * (focal_by_hand(1.0, 0) + focal_by_hand(-1.0, 0)), rel=1e-6)
    cls.backward()
    assert bool((logits.grad > 0).all())
