"""Training-only dense supervision of the backbone (CenterNet style, as in StreamPETR's focal head and BEVFormer
v2's perspective loss): per camera, a heatmap of the projected 3D box centres per class, their log depth and
sub-cell offset, read from one FPN level. It belongs to the trainer, never to StarTrack or an exported graph."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from runtime.core.atomic_io import write_bytes_atomic
from runtime.core.errors import InputError
from runtime.core.geometry import normalize_points
from runtime.tracking.model_config import ModelConfig
from startrack_model.checkpoint import CHECKPOINT_FORMAT, check_header, check_meta, load_archive, read_checkpoint
from startrack_model.denoising import REF_EPS
from startrack_model.train_state import StateFields

MIN_DEPTH = 0.5  # metres: centres nearer than this (or behind) the camera are not drawn
AUX_HEAD_FORMAT = "startrack.aux-head/1"  # the head alone, to warm-start a run with it (save_aux_head)
_HEAD_KEYS = frozenset({"format", "config", "aux_head", "meta"})


class DenseAuxHead(nn.Module):
    """feat [V, C, H, W] -> heatmap logits [V, K, H, W], log depth [V, 1, H, W], offset [V, 2, H, W]."""

    def __init__(self, *, in_channels: int, num_classes: int, hidden: int = 64, prior_prob: float = 0.01):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(in_channels, hidden, 3, padding=1), nn.ReLU(inplace=True))
        self.heatmap = nn.Conv2d(hidden, num_classes, 1)
        self.depth = nn.Conv2d(hidden, 1, 1)
        self.offset = nn.Conv2d(hidden, 2, 1)
        nn.init.constant_(self.heatmap.bias, -math.log((1.0 - prior_prob) / prior_prob))

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(feat)
        return self.heatmap(x), self.depth(x), self.offset(x)


def dense_targets(boxes: np.ndarray, labels: np.ndarray, ego_to_img: np.ndarray, *, image_hw: tuple[int, int],
                  feat_hw: tuple[int, int], num_classes: int) -> dict[str, np.ndarray]:
    """Ego-frame box codes [M, 10] with labels [M], projections ego_to_img [V, 4, 4] at the model's input size ->
    heatmap [V, K, h, w] (Gaussian peaks of 1 at each projected centre), and per centre cell: index [P, 3]
    (camera, row, col), log_depth [P], offset [P, 2] in cells. A centre falls on a cell of every camera it
    projects into; the Gaussian's sigma follows the box's projected size (CenterNet)."""
    v_count = len(ego_to_img)
    (img_h, img_w), (h, w) = image_hw, feat_hw
    heat = np.zeros((v_count, num_classes, h, w), np.float32)
    index, log_depth, offset = [], [], []
    if len(boxes):
        centres = np.concatenate([boxes[:, :3], np.ones((len(boxes), 1))], axis=1)  # [M, 4]
        extent = np.exp(boxes[:, 3:6]).max(axis=1)  # [M] largest of w, l, h in metres
        proj = np.einsum("vij,mj->vmi", ego_to_img.astype(np.float64), centres)  # [V, M, 4]
        ys, xs = np.mgrid[0:h, 0:w]  # [h, w]
        for v in range(v_count):
            for m in range(len(boxes)):
                d = proj[v, m, 2]
                if d < MIN_DEPTH:
                    continue
                u, vv = proj[v, m, 0] / d * w / img_w, proj[v, m, 1] / d * h / img_h  # in cells
                if not (0.0 <= u < w and 0.0 <= vv < h):
                    continue
                size_cells = ego_to_img[v, 0, 0] * extent[m] / d * w / img_w
                sigma = max(0.6, size_cells / 6.0)
                col, row = int(u), int(vv)
                g = np.exp(-((xs - col) ** 2 + (ys - row) ** 2) / (2.0 * sigma * sigma))
                heat[v, labels[m]] = np.maximum(heat[v, labels[m]], g)
                index.append((v, row, col))
                log_depth.append(math.log(d))
                offset.append((u - col, vv - row))
    return {"heatmap": heat, "index": np.asarray(index, np.int64).reshape(-1, 3),
            "log_depth": np.asarray(log_depth, np.float32), "offset": np.asarray(offset, np.float32).reshape(-1, 2)}


def centernet_focal_loss(logits: torch.Tensor, target: torch.Tensor, *, alpha: float = 2.0,
                         beta: float = 4.0) -> torch.Tensor:
    """Penalty-reduced focal loss (CenterNet, Zhou et al. 2019) summed over all cells, divided by the peaks."""
    p = torch.sigmoid(logits).clamp(1e-4, 1.0 - 1e-4)
    pos = target.eq(1.0)
    pos_loss = -(torch.log(p) * (1.0 - p) ** alpha)[pos].sum()
    neg_loss = -(torch.log(1.0 - p) * p ** alpha * (1.0 - target) ** beta)[~pos].sum()
    return (pos_loss + neg_loss) / max(1, int(pos.sum()))


def dense_aux_loss(head: DenseAuxHead, feat: torch.Tensor, targets: dict[str, np.ndarray], *,
                   depth_weight: float = 0.1, offset_weight: float = 0.1) -> torch.Tensor:
    """feat [V, C, h, w] (the level the targets were drawn for) -> heatmap focal + weighted L1 on log depth and
    offset at the centre cells; float32 whatever the autocast."""
    heat, depth, off = (x.float() for x in head(feat))
    loss = centernet_focal_loss(heat, torch.from_numpy(targets["heatmap"]).to(feat.device))
    idx = targets["index"]
    if len(idx):
        v, r, c = (torch.from_numpy(idx[:, i]).to(feat.device) for i in range(3))
        pred_depth = depth[v, 0, r, c]  # [P]
        pred_off = off[v, :, r, c]  # [P, 2]
        loss = loss + depth_weight * torch.abs(pred_depth - torch.from_numpy(targets["log_depth"])).mean()
        loss = loss + offset_weight * torch.abs(pred_off - torch.from_numpy(targets["offset"])).mean()
    return loss


def heatmap_proposals(heat_logits: torch.Tensor, log_depth: torch.Tensor, offset: torch.Tensor,
                      ego_to_img: np.ndarray, *, image_hw: tuple[int, int], pc_range, k: int,
                      min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of dense_targets, for query initialisation from the heatmap (two-stage, as in BEVFormer v2
    and Far3D): the head's outputs [V, K, h, w], [V, 1, h, w], [V, 2, h, w] -> the k strongest local maxima
    (3x3) of the class-wise highest heatmap score over all cameras, each moved back to the ego frame along its
    camera ray at the predicted depth: ref [k, 3] normalised over pc_range (clipped inside [0, 1]) and their
    scores [k]. Rows below min_score are still returned (a fixed k keeps the decoder's row count); callers
    mask them out."""
    with torch.no_grad():
        score = torch.sigmoid(heat_logits.float()).amax(dim=1)  # [V, h, w]
        peak = score == torch.nn.functional.max_pool2d(score[:, None], 3, 1, 1)[:, 0]
        top = torch.topk(torch.where(peak, score, torch.zeros_like(score)).flatten(), k)
    v_count, h, w = score.shape
    idx, top_score = top.indices.numpy(), top.values.numpy()
    v, row, col = idx // (h * w), (idx // w) % h, idx % w
    depth = np.exp(log_depth.float().numpy()[v, 0, row, col].astype(np.float64))  # [k]
    off = offset.float().numpy()[v, :, row, col].astype(np.float64)  # [k, 2]
    (img_h, img_w) = image_hw
    u = (col + off[:, 0]) * img_w / w
    vv = (row + off[:, 1]) * img_h / h
    cam = np.stack([u * depth, vv * depth, depth, np.ones_like(depth)], axis=1)  # [k, 4]
    ego = np.einsum("kij,kj->ki", np.linalg.inv(ego_to_img.astype(np.float64))[v], cam)[:, :3]
    ref = np.clip(normalize_points(ego, pc_range), REF_EPS, 1.0 - REF_EPS).astype(np.float32)  # as denoising's
    return ref, top_score.astype(np.float32)


def check_head_state(path, field: str, raw, cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """raw as the weights of the head of a model of cfg: exactly its keys, shapes and dtypes, finite; raises
    InputError naming the file and field.<key>."""
    with torch.device("meta"):  # shapes only
        expected = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes).state_dict()
    f = StateFields(Path(path))
    raw = f.keys(raw, field, frozenset(expected))
    for name, ref in expected.items():
        f.tensor(raw[name], f"{field}.{name}", ref.shape, ref.dtype)
    return raw


def save_aux_head(path, state: dict[str, torch.Tensor], cfg: ModelConfig, meta: dict) -> None:
    """Write a startrack.aux-head/1 file atomically: the head's weights and the config of the model it was trained
    with. Read back before it is written, so no file that read_aux_head refuses is ever made."""
    obj = {"format": AUX_HEAD_FORMAT, "config": cfg.to_dict(),
           "aux_head": {k: v.detach().cpu().clone() for k, v in state.items()}, "meta": dict(meta)}
    buf = io.BytesIO()
    torch.save(obj, buf)
    check_meta(path, obj["meta"])
    check_head_state(path, "aux_head", obj["aux_head"], cfg)
    write_bytes_atomic(path, buf.getvalue())


def read_aux_head(path, cfg: ModelConfig | None = None) -> tuple[dict[str, torch.Tensor], ModelConfig, dict]:
    """-> (weights, config of the model it was trained with, meta) of the head in a startrack.aux-head/1 file or
    in the training state of a `startrack train --aux-weight > 0` checkpoint, validated field by field. With cfg,
    the head must also fit that model (its embed_dims and num_classes). Raises InputError naming file and field."""
    path = Path(path)
    obj = load_archive(path, (AUX_HEAD_FORMAT, CHECKPOINT_FORMAT))
    if obj["format"] == CHECKPOINT_FORMAT:
        obj = read_checkpoint(path)
        field, raw = "train.aux_head", obj.get("train", {}).get("aux_head")
        if not raw:
            raise InputError(path, field, "missing (a full training checkpoint of a run with --aux-weight > 0)")
        head_cfg = obj["config"]
    else:
        head_cfg = check_header(path, obj, _HEAD_KEYS)
        field, raw = "aux_head", obj["aux_head"]
    if cfg is not None:
        for name in ("embed_dims", "num_classes"):
            if getattr(head_cfg, name) != getattr(cfg, name):
                raise InputError(path, f"config.{name}", f"the head was trained for {getattr(head_cfg, name)}, "
                                                         f"the model has {getattr(cfg, name)}")
    return check_head_state(path, field, raw, head_cfg), head_cfg, obj["meta"]


def load_aux_head(path) -> DenseAuxHead:
    """The head of a head file or training checkpoint (read_aux_head), in eval mode."""
    state, cfg, _ = read_aux_head(path)
    head = DenseAuxHead(in_channels=cfg.embed_dims, num_classes=cfg.num_classes)
    head.load_state_dict(state)
    return head.eval()
