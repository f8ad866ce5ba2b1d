"""Query denoising for training (DN-DETR; as StreamPETR adapts it to 3D reference points). Training only: it adds
no parameter, and the exported decoder never sees it.

Each frame, G groups of one query per ground-truth object are appended after the detection and track rows. A
denoising query's reference point is its object's centre moved by uniform noise of up to half the box size per
axis; its content is zero and its position comes from the track position encoder (a denoising query is a track
query whose latent state is unknown). When the noise is large (norm of the unit noise above `split`), the query
must say "no object"; otherwise it must reproduce its object's box. An attention mask keeps every group apart
from the others and from the matching rows (detections and tracks), so the matching rows compute exactly what
they would without denoising.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from startrack_model.matcher import NO_OBJECT

REF_EPS = 1e-4  # a noised reference point stays this far inside the [0, 1] box (inverse sigmoid stays finite)


@dataclass(frozen=True)
class DenoisingQueries:
    ref: np.ndarray  # [G * M, 3] float32, normalised over pc_range
    target: np.ndarray  # [G * M] int64, the object index, or NO_OBJECT for a query noised too far
    groups: int  # G


def make_denoising_queries(gt_boxes: np.ndarray, pc_range, rng: np.random.Generator, *, max_queries: int,
                           max_groups: int = 10, noise_scale: float = 1.0, split: float = 0.75) -> DenoisingQueries:
    """gt_boxes [M, 10] (ego frame, metres, log sizes) -> G = min(max_groups, max_queries // M) groups, object
    order inside each group. No objects, or max_queries < M, gives no queries."""
    m = len(gt_boxes)
    groups = min(max_groups, max_queries // m) if m else 0
    if groups == 0:
        return DenoisingQueries(np.zeros((0, 3), np.float32), np.zeros(0, np.int64), 0)
    centre = np.tile(gt_boxes[:, 0:3].astype(np.float64), (groups, 1))  # [G*M, 3]
    half = np.tile(np.exp(gt_boxes[:, 3:6].astype(np.float64)) / 2.0, (groups, 1))  # [G*M, 3] w, l, h halves
    # x and y get the larger horizontal half-extent: the noise does not depend on the box's yaw
    half[:, 0:2] = np.max(half[:, 0:2], axis=1, keepdims=True)
    unit = rng.uniform(-1.0, 1.0, size=centre.shape)  # [G*M, 3]
    noised = centre + unit * half * noise_scale
    lo, hi = np.asarray(pc_range[:3], np.float64), np.asarray(pc_range[3:], np.float64)
    ref = np.clip((noised - lo) / (hi - lo), REF_EPS, 1.0 - REF_EPS).astype(np.float32)
    target = np.tile(np.arange(m, dtype=np.int64), groups)
    target[np.linalg.norm(unit, axis=1) > split] = NO_OBJECT
    return DenoisingQueries(ref, target, groups)


def denoising_attention_mask(num_matching: int, num_objects: int, groups: int) -> torch.Tensor:
    """bool [N, N], N = num_matching + groups * num_objects, True where a row may NOT attend to a column: the
    matching rows see only matching rows; a denoising group sees the matching rows and itself."""
    n = num_matching + groups * num_objects
    mask = torch.zeros(n, n, dtype=torch.bool)
    mask[:num_matching, num_matching:] = True
    for g in range(groups):
        start = num_matching + g * num_objects
        end = start + num_objects
        mask[start:end, num_matching:start] = True
        mask[start:end, end:] = True
    return mask
