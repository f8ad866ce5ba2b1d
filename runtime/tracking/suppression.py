"""Decoder rows as scores and classes, and the duplicate suppression over them (bird's-eye NMS per class)."""

from __future__ import annotations

import numpy as np
from scipy.special import expit

from runtime.tracking.thresholds import TrackerThresholds


def row_scores(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decoder logits [N, K] -> (score [N] float32, the highest class sigmoid; label [N] int64, its class)."""
    logits = np.asarray(logits)
    return expit(logits.max(axis=1)).astype(np.float32), logits.argmax(axis=1).astype(np.int64)  # sigmoid is monotonic


def duplicates(center: np.ndarray, score: np.ndarray, label: np.ndarray, born: np.ndarray, num_queries: int,
               thresholds: TrackerThresholds) -> tuple[np.ndarray, np.ndarray]:
    """Greedy bird's-eye-view NMS, per class, over one frame's decoder rows (Q detection rows, then the tracks;
    center [N, 2] in the ego frame, metres): first the tracks that score at least `keep`, highest first (an
    older track wins a tie), then the detection rows in `born`, highest first. A row closer than nms_radius to a
    kept row of its class is a duplicate. -> (duplicate mask over the tracks [T], the births that are not)."""
    q, r2 = num_queries, thresholds.nms_radius ** 2
    tracks = q + np.flatnonzero(score[q:] >= thresholds.keep)
    order = np.concatenate([tracks[np.argsort(-score[tracks], kind="stable")],
                            born[np.argsort(-score[born], kind="stable")]])
    c = np.asarray(center, np.float64)[order]
    close = (((c[:, None] - c[None]) ** 2).sum(axis=-1) < r2) & (label[order][:, None] == label[order][None])
    close = np.triu(close, k=1)  # a row can only suppress the rows visited after it
    suppressed = np.zeros(len(order), bool)  # in visiting order
    for k in np.flatnonzero(close.any(axis=1)):  # rows without a later neighbour suppress nothing
        if not suppressed[k]:  # kept: it suppresses the later rows near it
            suppressed |= close[k]
    duplicate = np.zeros(len(score), bool)
    duplicate[order] = suppressed
    return duplicate[q:], born[~duplicate[born]]
