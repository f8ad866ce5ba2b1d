"""Published-layout state_dicts whose values keep a forward well conditioned (activations O(1), DCN offsets of a
few pixels, scores, labels and headings spread), and the inputs they are conditioned on: for the parity of an
imported model against tests/helpers/published_reference.py, and for scripts/published_parity.sh."""

from __future__ import annotations

import math
import re
from collections import OrderedDict

import numpy as np
import torch
from published_checkpoints import detr3d_layout, mutr3d_layout
from published_reference import (DETR3D_TRACKING_ROWS, Float64Weights, fpn, normalize_and_pad, reference_first_frame,
                                 resnet_caffe)

HEIGHT, WIDTH = 90, 160  # pads to 96 x 160 inside the backbone
NUM_CAMS = 6


# ---- a published-layout state_dict, conditioned for a float32 / float64 comparison -----------------------------
# Keys, shapes and order: tests/helpers/published_checkpoints.py (the spec's tables). Values: chosen here, so that
# activations stay O(1), DCN offsets are a few pixels, scores, labels and headings spread, and the random
# refinement does not amplify float32 rounding beyond what the bounds measure.

SIZES = dict(depth=50, width=8, layers=3, channels=32, ffn=64, levels=4, cams=NUM_CAMS)
QUERIES = {"detr3d": 40, "mutr3d": 30}
FINAL_INDEX = {"cls": 6, "reg": 4, "direction": 4, "velo": 4}  # the last Linear of each branch
# Final-layer rows: (gain on the N(0, 1/C) weight, bias). DETR3D's code [cx, cy, log w, log l, cz, log h, sin, cos,
# vx, vy]: small centre deltas (at gain 0.3 the random refinement amplified float32 rounding to 8.8e-4 m on one
# row of an earlier draw; 0.1 gave 7e-5), log sizes around (0.6, 1.4, 0.5), sin/cos of many headings, velocities
# of m/s. MUTR3D's reg [cx, cy, log w, log l, cz, log h] starts from bbox_size_fc's sizes.
FINAL_ROWS = {
    ("detr3d", "reg"): ([0.1, 0.1, 0.3, 0.3, 0.1, 0.3, 3.0, 3.0, 2.0, 2.0], [0, 0, 0.6, 1.4, 0, 0.5, 0, 0, 0, 0]),
    ("mutr3d", "reg"): ([0.2] * 6, [0.0] * 6),
    ("mutr3d", "direction"): ([3.0] * 2, [0.0] * 2),
    ("mutr3d", "velo"): ([2.0] * 2, [0.0] * 2),
}
CLS_GAIN, CLS_BIAS_MEAN, CLS_BIAS_STD = 3.0, -1.5, 0.3  # see conditioned_state_dict


def _value(kind: str, key: str, shape: tuple[int, ...], bn_prefixes: set[str], gen: torch.Generator) -> torch.Tensor:
    def randn(std: float = 1.0, mean: float = 0.0) -> torch.Tensor:
        return mean + std * torch.randn(shape, generator=gen)

    def uniform(low: float, high: float) -> torch.Tensor:
        return low + (high - low) * torch.rand(shape, generator=gen)

    prefix, _, leaf = key.rpartition(".")
    fan_in = math.prod(shape[1:]) if len(shape) >= 2 else 1
    branch = re.fullmatch(r"pts_bbox_head\.(cls|reg|direction|velo)_branches\.\d+\.(\d+)", prefix)
    if leaf == "num_batches_tracked":
        return torch.tensor(1000, dtype=torch.int64)
    if key.endswith("code_weights"):
        return torch.tensor([1.0] * 8 + [0.2] * 2)
    if key.endswith(("embeds", "query_embedding.weight")):
        return randn()
    if prefix in bn_prefixes:  # the running statistics are replaced by calibrate_batch_norms
        if leaf == "weight":
            return uniform(0.2, 0.5) if prefix.endswith(".bn3") else uniform(0.5, 1.5)
        return uniform(0.3, 1.0) if leaf == "running_var" else randn(0.1)
    if key.endswith("conv_offset.weight"):  # offsets of a few pixels, masks spread around 0.5
        return randn(0.3 / math.sqrt(fan_in))
    if key.endswith("conv_offset.bias"):
        return randn(1.5)
    if branch and int(branch[2]) == FINAL_INDEX[branch[1]]:
        cls = branch[1] == "cls"
        gains, biases = (CLS_GAIN, None) if cls else (torch.tensor(v) for v in FINAL_ROWS[(kind, branch[1])])
        if leaf == "bias":
            return randn(CLS_BIAS_STD, CLS_BIAS_MEAN) if cls else biases + randn(0.1)
        w = randn(1.0 / math.sqrt(fan_in))
        gains = gains if cls else gains[:, None]
        return (w - w.mean(dim=1, keepdim=True)) * gains  # no query-independent offset from the ReLUs' mean
    if key == "bbox_size_fc.weight":
        return randn(0.3 / math.sqrt(fan_in))
    if key == "bbox_size_fc.bias":
        return torch.tensor([0.6, 1.4, 0.5]) + 0.1 * torch.randn(shape, generator=gen)
    if key == "img_backbone.conv1.weight":
        return randn(1.0 / 75 / math.sqrt(fan_in))  # caffe input: +-128
    if len(shape) >= 2:
        gain = 1.5 if key.startswith("img_backbone.layer") and ".conv" in key else 1.0
        return randn(gain / math.sqrt(fan_in))
    if leaf == "bias":
        return randn(1.0 if ".attention_weights." in key else 0.1)
    return uniform(0.5, 1.5)  # LayerNorm weights


class _CalibratingWeights(Float64Weights):
    """Gives every BatchNorm, the first time the forward reaches it, running statistics near those of its actual
    input (mean + noise, variance times U(0.6, 1.6)): eval-mode BN far from the identity that still keeps the
    caffe-scale input and the residual sums O(1)."""

    def __init__(self, sd: dict, gen: torch.Generator):
        super().__init__(sd)
        self.gen = gen
        self.calibrated: set[str] = set()

    def batch_norm(self, x: torch.Tensor, prefix: str) -> torch.Tensor:
        if prefix not in self.calibrated:
            mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3))  # [C]
            c = len(mean)
            noise = torch.randn(c, generator=self.gen, dtype=torch.float64)
            self.sd[f"{prefix}.running_mean"] = mean + 0.2 * var.sqrt() * noise
            self.sd[f"{prefix}.running_var"] = var * (0.6 + torch.rand(c, generator=self.gen, dtype=torch.float64))
            self.calibrated.add(prefix)
        return super().batch_norm(x, prefix)


def calibrate_batch_norms(sd: dict[str, torch.Tensor], images: np.ndarray, seed: int) -> None:
    """Sets the running statistics of the backbone's and neck's BatchNorms in sd, in place (float32)."""
    w = _CalibratingWeights(sd, torch.Generator().manual_seed(seed))
    fpn(w, resnet_caffe(w, normalize_and_pad(images)))
    for prefix in w.calibrated:
        for stat in ("running_mean", "running_var"):
            sd[f"{prefix}.{stat}"] = w.sd[f"{prefix}.{stat}"].to(torch.float32)


def conditioned_state_dict(kind: str, seed: int = 0, images: np.ndarray | None = None,
                           lidar2img: np.ndarray | None = None, offsets_from_bias: bool = False,
                           refine_from_bias: bool = False, spread_labels: bool = True, **sizes) -> OrderedDict:
    """The published layout of `kind` (SIZES and QUERIES unless given) with the values above, conditioned on
    images and lidar2img (default structured_images(), nuscenes_like_lidar2img()): BN statistics from the
    images, and the last layer's class biases shifted so that every tracking class's mean logit over the queries
    is CLS_BIAS_MEAN +- CLS_BIAS_STD (that layer's classifier feeds nothing else, so the shift is exact), which
    spreads the labels over the classes (spread_labels; without it the class biases stay as drawn).
    offsets_from_bias zeroes the conv_offset weights before the calibration: every deformable offset and mask is
    then its bias, the same at every pixel. refine_from_bias zeroes the weights of the centre rows (cx, cy, cz) of
    every layer's last regression Linear: each layer's reference update is then its bias, the same for every
    query, and no longer feeds the sampled features back into where the next layer samples."""
    images = structured_images() if images is None else images
    lidar2img = nuscenes_like_lidar2img() if lidar2img is None else lidar2img
    sizes = {**SIZES, "queries": QUERIES[kind], **sizes}
    layout = detr3d_layout(**sizes) if kind == "detr3d" else mutr3d_layout(**sizes)
    bn_prefixes = {k.removesuffix(".running_mean") for k, _ in layout if k.endswith(".running_mean")}
    gen = torch.Generator().manual_seed(seed)
    sd = OrderedDict((key, _value(kind, key, shape, bn_prefixes, gen)) for key, shape in layout)
    if offsets_from_bias:
        for key in sd:
            if key.endswith("conv_offset.weight"):
                sd[key].zero_()
    if refine_from_bias:
        for layer in range(sizes["layers"]):
            sd[f"pts_bbox_head.reg_branches.{layer}.{FINAL_INDEX['reg']}.weight"][[0, 1, 4]] = 0.0
    calibrate_batch_norms(sd, images, seed)
    if not spread_labels:
        return sd
    logits = torch.from_numpy(reference_first_frame(kind, sd, images, lidar2img)["logits"])  # [Q, 7]
    rows = list(DETR3D_TRACKING_ROWS) if kind == "detr3d" else list(range(7))
    bias = sd[f"pts_bbox_head.cls_branches.{sizes['layers'] - 1}.{FINAL_INDEX['cls']}.bias"]
    target = CLS_BIAS_MEAN + CLS_BIAS_STD * torch.randn(len(rows), generator=gen, dtype=torch.float64)
    bias[rows] += (target - logits.mean(dim=0)).to(bias.dtype)
    return sd


# ---- inputs --------------------------------------------------------------------------------------------------

def nuscenes_like_lidar2img(seed: int = 0, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """[V, 4, 4] lidar2img for six cameras around the LiDAR (x right, y forward, z up) in nuScenes' order
    (FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT), 70 degree horizontal FOV, OpenCV axes
    (z forward, y down), 0.3 m below and up to 1 m out from the LiDAR, each slightly pitched and rolled."""
    rng = np.random.default_rng(seed)
    mats = []
    for heading in (0.0, 55.0, -55.0, 180.0, -110.0, 110.0):  # degrees from +y towards +x
        a = math.radians(heading + rng.uniform(-3, 3))
        forward = np.array([math.sin(a), math.cos(a), 0.0])
        right = np.array([math.cos(a), -math.sin(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        cam_to_lidar = np.stack([right, down, forward], axis=1)  # columns: the camera's axes in the LiDAR frame
        pitch, roll = np.radians(rng.uniform(-4, 4, 2))
        tilt_x = np.array([[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]])
        tilt_z = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
        rot = cam_to_lidar @ tilt_x @ tilt_z
        t = rng.uniform(0.2, 1.0) * forward + np.array([0.0, 0.0, -0.3])
        f = (width / 2) / math.tan(math.radians(35.0)) * rng.uniform(0.97, 1.03)
        k = np.array([[f, 0, width / 2 + rng.uniform(-2, 2), 0], [0, f, height / 2 + rng.uniform(-2, 2), 0],
                      [0, 0, 1, 0], [0, 0, 0, 1]])
        lidar_to_cam = np.eye(4)
        lidar_to_cam[:3, :3], lidar_to_cam[:3, 3] = rot.T, -rot.T @ t
        mats.append(k @ lidar_to_cam)
    return np.stack(mats).astype(np.float32)  # [V, 4, 4]; float32 values, so both sides see the same matrix


def structured_images(seed: int = 0) -> np.ndarray:
    """uint8 [V, H, W, 3]: noise over per-camera checkerboards and gradients, so features vary in space."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    out = []
    for v in range(NUM_CAMS):
        cell = 8 + 4 * v
        board = 120 * ((xx // cell + yy // cell) % 2)[..., None]
        ramp = (xx * (v + 1) / WIDTH * 60)[..., None] * np.array([1.0, 0.5, -0.5])
        out.append(board + ramp + rng.integers(0, 90, (HEIGHT, WIDTH, 3)))
    return np.clip(np.stack(out), 0, 255).astype(np.uint8)
