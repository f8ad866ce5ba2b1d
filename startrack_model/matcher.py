"""MUTR3D's ClipMatcher: track queries keep the ground-truth instance they were first matched to; the fresh
detection queries are Hungarian-matched to the objects no track claims (DETR3D's focal + L1 costs)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import expit

from startrack_model.clip_dataset import FrameTargets

NO_OBJECT = -1  # target index of a query that should predict "no object"
COST_CODE_DIMS = 8  # DETR3D's BBox3DL1Cost leaves velocity out of the matching cost


def focal_cost(logits: np.ndarray, labels: np.ndarray, *, alpha: float = 0.25, gamma: float = 2.0,
               eps: float = 1e-12) -> np.ndarray:
    """logits [Q, K], labels [M] -> [Q, M]: focal loss of calling query q class labels[m] minus that of calling it
    background (DETR3D's FocalLossCost), so only the matched class's column counts."""
    p = expit(np.asarray(logits, dtype=np.float64))[:, labels]  # [Q, M]
    pos = -np.log(p + eps) * alpha * (1.0 - p) ** gamma
    neg = -np.log(1.0 - p + eps) * (1.0 - alpha) * p ** gamma
    return pos - neg


def l1_cost(boxes: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """boxes [Q, 10], gt_boxes [M, 10] -> [Q, M] L1 distance over the first 8 code numbers. Centres are in metres
    as in DETR3D (not normalised to pc_range), so position dominates the cost once the classes are similar."""
    a = np.asarray(boxes, dtype=np.float64)[:, None, :COST_CODE_DIMS]  # [Q, 1, 8]
    b = np.asarray(gt_boxes, dtype=np.float64)[None, :, :COST_CODE_DIMS]  # [1, M, 8]
    return np.abs(a - b).sum(axis=2)


class HungarianMatcher:
    """Optimal one-to-one assignment of queries to objects under cost_class * focal + cost_box * L1."""

    def __init__(self, *, cost_class: float = 2.0, cost_box: float = 0.25, alpha: float = 0.25, gamma: float = 2.0):
        self.cost_class = cost_class
        self.cost_box = cost_box
        self.alpha = alpha
        self.gamma = gamma

    def cost(self, logits: np.ndarray, boxes: np.ndarray, gt_labels: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
        """logits [Q, K], boxes [Q, 10], gt_labels [M], gt_boxes [M, 10] -> cost [Q, M] float64."""
        return (self.cost_class * focal_cost(logits, gt_labels, alpha=self.alpha, gamma=self.gamma)
                + self.cost_box * l1_cost(boxes, gt_boxes))

    def __call__(self, logits: np.ndarray, boxes: np.ndarray, gt_labels: np.ndarray,
                 gt_boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (query rows [P], object columns [P]) with P = min(Q, M), rows increasing."""
        if len(logits) == 0 or len(gt_labels) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        rows, cols = linear_sum_assignment(self.cost(logits, boxes, gt_labels, gt_boxes))
        return rows.astype(np.int64), cols.astype(np.int64)


def assign_targets(matcher: HungarianMatcher, logits: np.ndarray, boxes: np.ndarray, num_queries: int,
                   track_instances: list[str], targets: FrameTargets) -> np.ndarray:
    """One decoder layer's outputs over N = Q + T rows (detections first) -> target object index per row [N]
    (NO_OBJECT for background). Track row Q + i of a real instance keeps track_instances[i]: its target is that
    instance in this frame, or NO_OBJECT while it is gone. The objects that no track claims are matched to the
    detection rows and, as in MUTR3D, to the false-positive tracks (instance ""): such a slot may pick up an
    object that appears."""
    n = len(logits)
    assert n == num_queries + len(track_instances), (n, num_queries, len(track_instances))
    target = np.full(n, NO_OBJECT, dtype=np.int64)
    index = {inst: m for m, inst in enumerate(targets.instances)}
    for i, inst in enumerate(track_instances):
        if inst:
            target[num_queries + i] = index.get(inst, NO_OBJECT)
    free = np.setdiff1d(np.arange(len(targets)), target[num_queries:])  # objects no track claims
    open_rows = np.concatenate([np.arange(num_queries),
                                num_queries + np.flatnonzero([not inst for inst in track_instances])]).astype(np.int64)
    rows, cols = matcher(logits[open_rows], boxes[open_rows], targets.labels[free], targets.boxes[free])
    target[open_rows[rows]] = free[cols]
    return target
