"""DETR3D's and MUTR3D's first-frame forward written straight from the published state_dict keys, in float64
torch.nn.functional, sharing no code with startrack_model: the reference the importer's model must reproduce.

The semantics are those of notes/published_layouts.md (section numbers below): mmcv 1.3.14 / mmdet 2.14 /
mmdet3d 0.17.1 for DETR3D, the MUTR3D repository's tracker on its first frame. Letters: V cameras, Q queries,
C channels, L FPN levels, K classes, P output positions, T kernel taps.
"""

from __future__ import annotations

import math
import re

import numpy as np
import torch
import torch.nn.functional as F

CAFFE_MEAN_BGR = (103.530, 116.280, 123.675)  # 3.1, std 1
PAD_DIVISOR = 32  # PadMultiViewImage(size_divisor=32), after normalisation (3.1)
BN_EPS = 1e-5
LN_EPS = 1e-5
NUM_HEADS = 8
DEPTH_EPS = 1e-5  # Detr3DCrossAtten's eps on the camera depth (3.5)
DETR3D_TRACKING_ROWS = (0, 1, 3, 4, 6, 7, 8)  # car, truck, bus, trailer, motorcycle, bicycle, pedestrian (4)
DEFAULT_PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


class Float64Weights:
    """The state_dict in float64, read by its published names."""

    def __init__(self, sd: dict):
        self.sd = {k: v.detach().to("cpu", torch.float64) for k, v in sd.items()
                   if isinstance(v, torch.Tensor) and v.is_floating_point()}

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.sd[key]

    def __contains__(self, key: str) -> bool:
        return key in self.sd

    def get(self, key: str) -> torch.Tensor | None:
        return self.sd.get(key)

    def indices(self, pattern: str) -> list[int]:
        """The distinct integers {i} of the keys matching pattern (a regex with one group), sorted."""
        rx = re.compile(pattern)
        return sorted({int(m[1]) for m in map(rx.match, self.sd) if m})

    def linear(self, x: torch.Tensor, prefix: str) -> torch.Tensor:
        return F.linear(x, self[f"{prefix}.weight"], self[f"{prefix}.bias"])

    def layer_norm(self, x: torch.Tensor, prefix: str) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:], self[f"{prefix}.weight"], self[f"{prefix}.bias"], LN_EPS)

    def batch_norm(self, x: torch.Tensor, prefix: str) -> torch.Tensor:
        """Eval-mode BatchNorm2d (norm_eval=True): the running statistics."""
        return F.batch_norm(x, self[f"{prefix}.running_mean"], self[f"{prefix}.running_var"],
                            self[f"{prefix}.weight"], self[f"{prefix}.bias"], False, 0.0, BN_EPS)


# ---- input (3.1) ---------------------------------------------------------------------------------------------

def normalize_and_pad(images_rgb) -> torch.Tensor:
    """uint8 RGB [V, H, W, 3] -> [V, 3, H_pad, W_pad] float64: BGR minus the caffe mean (std 1), then zeros
    bottom and right up to a multiple of 32 (in normalised space)."""
    x = torch.as_tensor(np.asarray(images_rgb)).to(torch.float64)  # [V, H, W, 3] RGB
    x = x[..., [2, 1, 0]] - torch.tensor(CAFFE_MEAN_BGR, dtype=torch.float64)  # [V, H, W, 3] BGR
    x = x.permute(0, 3, 1, 2)  # [V, 3, H, W]
    h, w = x.shape[-2:]
    h_pad, w_pad = -(-h // PAD_DIVISOR) * PAD_DIVISOR, -(-w // PAD_DIVISOR) * PAD_DIVISOR
    return F.pad(x, (0, w_pad - w, 0, h_pad - h))  # [V, 3, H_pad, W_pad]


# ---- DCNv2 (3.9) ---------------------------------------------------------------------------------------------

def bilinear_zero_outside(x: torch.Tensor, py: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
    """x [N, C, H, W], py/px [N, P] pixel coordinates -> [N, C, P], mmcv's dmcn_im2col_bilinear: a point outside
    (-1, H) x (-1, W) is 0; inside, bilinear with every out-of-image corner pixel 0."""
    n, c, h, w = x.shape
    flat = x.reshape(n, c, h * w)
    inside = (py > -1) & (py < h) & (px > -1) & (px < w)  # [N, P]
    y0, x0 = torch.floor(py), torch.floor(px)
    out = torch.zeros(n, c, py.shape[1], dtype=x.dtype)
    for yc, wy in ((y0, 1 - (py - y0)), (y0 + 1, py - y0)):
        for xc, wx in ((x0, 1 - (px - x0)), (x0 + 1, px - x0)):
            ok = inside & (yc >= 0) & (yc <= h - 1) & (xc >= 0) & (xc <= w - 1)  # [N, P]
            index = (yc.clamp(0, h - 1) * w + xc.clamp(0, w - 1)).long()  # [N, P]
            corner = torch.gather(flat, 2, index.unsqueeze(1).expand(n, c, -1))  # [N, C, P]
            out = out + corner * (wy * wx * ok).unsqueeze(1)
    return out


def modulated_deform_conv(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
                          stride: int = 1, padding: int = 1, dilation: int = 1) -> torch.Tensor:
    """x [N, C, H, W], offset [N, 2T, Ho, Wo] with channel 2t = dy and 2t + 1 = dx of tap t = i * kw + j,
    mask [N, T, Ho, Wo], weight [O, C, kh, kw] (no bias, one deform group) -> [N, O, Ho, Wo]."""
    n = x.shape[0]
    o, _, kh, kw = weight.shape
    ho, wo = offset.shape[-2:]
    base_y = (torch.arange(ho, dtype=x.dtype) * stride - padding).view(ho, 1).expand(ho, wo).reshape(1, -1)  # [1, P]
    base_x = (torch.arange(wo, dtype=x.dtype) * stride - padding).view(1, wo).expand(ho, wo).reshape(1, -1)  # [1, P]
    out = torch.zeros(n, o, ho * wo, dtype=x.dtype)
    for i in range(kh):
        for j in range(kw):
            t = i * kw + j
            py = base_y + i * dilation + offset[:, 2 * t].reshape(n, -1)  # [N, P]
            px = base_x + j * dilation + offset[:, 2 * t + 1].reshape(n, -1)  # [N, P]
            sampled = bilinear_zero_outside(x, py, px) * mask[:, t].reshape(n, 1, -1)  # [N, C, P]
            out = out + torch.einsum("oc,ncp->nop", weight[:, :, i, j], sampled)
    return out.reshape(n, o, ho, wo)


def dcn_pack(w: Float64Weights, x: torch.Tensor, prefix: str) -> torch.Tensor:
    """ModulatedDeformConv2dPack, 3x3, stride 1 (caffe style), pad 1: offsets = conv_offset channels 0-17 as
    they are, mask = sigmoid(channels 18-26)."""
    out = F.conv2d(x, w[f"{prefix}.conv_offset.weight"], w[f"{prefix}.conv_offset.bias"], padding=1)  # [N, 27, ..]
    return modulated_deform_conv(x, out[:, :18], torch.sigmoid(out[:, 18:27]), w[f"{prefix}.weight"])


# ---- backbone (1.3) and neck (1.4, 2.2) ----------------------------------------------------------------------

def resnet_caffe(w: Float64Weights, x: torch.Tensor) -> list[torch.Tensor]:
    """mmdet ResNet, style='caffe' (the stride on conv1), DCNv2 wherever conv2.conv_offset is present, eval BN
    -> the stage outputs C2..C5, each [V, C_s, H / 2^(s), W / 2^(s)]."""
    p = "img_backbone"
    x = F.relu(w.batch_norm(F.conv2d(x, w[f"{p}.conv1.weight"], stride=2, padding=3), f"{p}.bn1"))
    x = F.max_pool2d(x, 3, 2, 1)
    outs = []
    for stage in w.indices(rf"{p}\.layer(\d+)\."):
        for block in w.indices(rf"{p}\.layer{stage}\.(\d+)\."):
            b = f"{p}.layer{stage}.{block}"
            stride = 2 if stage > 1 and block == 0 else 1
            y = F.relu(w.batch_norm(F.conv2d(x, w[f"{b}.conv1.weight"], stride=stride), f"{b}.bn1"))
            if f"{b}.conv2.conv_offset.weight" in w:
                y = dcn_pack(w, y, f"{b}.conv2")
            else:
                y = F.conv2d(y, w[f"{b}.conv2.weight"], padding=1)
            y = F.relu(w.batch_norm(y, f"{b}.bn2"))
            y = w.batch_norm(F.conv2d(y, w[f"{b}.conv3.weight"]), f"{b}.bn3")
            identity = x
            if f"{b}.downsample.0.weight" in w:
                identity = w.batch_norm(F.conv2d(x, w[f"{b}.downsample.0.weight"], stride=stride),
                                        f"{b}.downsample.1")
            x = F.relu(y + identity)
        outs.append(x)
    return outs


def _conv_module(w: Float64Weights, x: torch.Tensor, prefix: str, stride: int = 1) -> torch.Tensor:
    """mmcv ConvModule, act_cfg None: conv with bias (DETR3D) or conv without bias + BN `bn` (MUTR3D)."""
    weight = w[f"{prefix}.conv.weight"]
    x = F.conv2d(x, weight, w.get(f"{prefix}.conv.bias"), stride=stride, padding=weight.shape[-1] // 2)
    return w.batch_norm(x, f"{prefix}.bn") if f"{prefix}.bn.weight" in w else x


def fpn(w: Float64Weights, stages: list[torch.Tensor]) -> list[torch.Tensor]:
    """mmdet FPN, add_extra_convs='on_output', relu_before_extra_convs=True: laterals on the last stages,
    nearest top-down (size=), 3x3 outputs, fpn_convs[n:] stride 2 on the last output; the ReLU only from the
    second extra conv on -> L levels [V, C, H_l, W_l], finest first."""
    p = "img_neck"
    n = len(w.indices(rf"{p}\.lateral_convs\.(\d+)\."))
    inputs = stages[len(stages) - n:]  # start_level = backbone levels - laterals
    laterals = [_conv_module(w, x, f"{p}.lateral_convs.{i}") for i, x in enumerate(inputs)]
    for i in range(n - 1, 0, -1):
        laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                          mode="nearest")
    outs = [_conv_module(w, lat, f"{p}.fpn_convs.{i}") for i, lat in enumerate(laterals)]
    for i in w.indices(rf"{p}\.fpn_convs\.(\d+)\.")[n:]:
        source = outs[-1] if i == n else F.relu(outs[-1])  # mmdet: ReLU for i >= used_backbone_levels + 1
        outs.append(_conv_module(w, source, f"{p}.fpn_convs.{i}", stride=2))
    return outs


# ---- MUTR3D feature position encoding (2.5) ------------------------------------------------------------------

def sine_positional_encoding(height: int, width: int, num_feats: int, temperature: float = 10000.0,
                             scale: float = 2 * math.pi, eps: float = 1e-6, offset: float = -0.5) -> torch.Tensor:
    """mmdet SinePositionalEncoding(normalize=True) of an all-valid mask, as mmdet computes it (cumsum of the
    mask) -> [2 * num_feats, H, W]."""
    not_mask = torch.ones(1, height, width, dtype=torch.float64)
    y_embed = not_mask.cumsum(1)  # [1, H, W]
    x_embed = not_mask.cumsum(2)
    y_embed = (y_embed + offset) / (y_embed[:, -1:, :] + eps) * scale
    x_embed = (x_embed + offset) / (x_embed[:, :, -1:] + eps) * scale
    dim_t = torch.arange(num_feats, dtype=torch.float64)
    dim_t = temperature ** (2 * (dim_t // 2) / num_feats)  # [F]
    pos_x = x_embed[:, :, :, None] / dim_t  # [1, H, W, F]
    pos_y = y_embed[:, :, :, None] / dim_t
    pos_x = torch.stack((pos_x[:, :, :, 0::2].sin(), pos_x[:, :, :, 1::2].cos()), dim=4).flatten(3)  # [1, H, W, F]
    pos_y = torch.stack((pos_y[:, :, :, 0::2].sin(), pos_y[:, :, :, 1::2].cos()), dim=4).flatten(3)
    return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2)[0]  # [2F, H, W]


def add_feature_positions(w: Float64Weights, feats: list[torch.Tensor]) -> list[torch.Tensor]:
    """feat + sine(H_l, W_l) + level_embeds[l] + cam_embeds[v] (the maps MUTR3D's cross-attention samples)."""
    level_embeds, cam_embeds = w["pts_bbox_head.level_embeds"], w["pts_bbox_head.cam_embeds"]  # [L, C], [V, C]
    out = []
    for level, feat in enumerate(feats):
        v, c, h, wd = feat.shape
        pos = sine_positional_encoding(h, wd, c // 2)[None].repeat(v, 1, 1, 1)  # [V, C, H, W]
        pos = pos + level_embeds[level].view(1, c, 1, 1) + cam_embeds.view(v, c, 1, 1)
        out.append(feat + pos)
    return out


# ---- decoder (3.3-3.6, 2.6) ----------------------------------------------------------------------------------

def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def _mlp(w: Float64Weights, x: torch.Tensor, prefix: str, layer_norm: bool) -> torch.Tensor:
    """cls branch (layer_norm): (Linear, LN, ReLU) x n, Linear at 0, 1, 3, 4, .., 3n; reg-like branch:
    (Linear, ReLU) x n, Linear at 0, 2, .., 2n."""
    linears = [i for i in w.indices(rf"{re.escape(prefix)}\.(\d+)\.weight") if w[f"{prefix}.{i}.weight"].dim() == 2]
    for i in linears[:-1]:
        x = w.linear(x, f"{prefix}.{i}")
        if layer_norm:
            x = w.layer_norm(x, f"{prefix}.{i + 1}")
        x = F.relu(x)
    return w.linear(x, f"{prefix}.{linears[-1]}")


def self_attention(w: Float64Weights, x: torch.Tensor, pos: torch.Tensor, prefix: str) -> torch.Tensor:
    """nn.MultiheadAttention (packed in_proj q; k; v) with q = k = x + pos, v = x -> [Q, C] (before the add)."""
    qk = (x + pos).unsqueeze(1)  # [Q, 1, C]
    out, _ = F.multi_head_attention_forward(
        qk, qk, x.unsqueeze(1), x.shape[-1], NUM_HEADS, w[f"{prefix}.in_proj_weight"], w[f"{prefix}.in_proj_bias"],
        None, None, False, 0.0, w[f"{prefix}.out_proj.weight"], w[f"{prefix}.out_proj.bias"], training=False,
        need_weights=False)
    return out[:, 0]  # [Q, C]


def cross_attention(w: Float64Weights, x: torch.Tensor, pos: torch.Tensor, ref: torch.Tensor, feats: list[torch.Tensor],
                    lidar2img: torch.Tensor, padded_hw: tuple[int, int], pc_range, prefix: str) -> torch.Tensor:
    """Detr3DCrossAtten + feature_sampling (num_points 1) -> output_proj(sum) + x + pos_feat [Q, C]."""
    q = x.shape[0]
    v, num_levels = lidar2img.shape[0], len(feats)
    weights = torch.sigmoid(w.linear(x + pos, f"{prefix}.attention_weights"))  # [Q, V * 1 * L]
    assert weights.shape[1] == v * num_levels, (weights.shape, v, num_levels)
    weights = weights.view(q, v, 1, num_levels)  # [Q, V, P=1, L]: index cam * L + level
    low, high = torch.tensor(pc_range[:3], dtype=x.dtype), torch.tensor(pc_range[3:], dtype=x.dtype)
    points = ref * (high - low) + low  # [Q, 3] metres
    homo = torch.cat([points, torch.ones(q, 1, dtype=x.dtype)], dim=1)  # [Q, 4]
    cam = torch.einsum("vij,qj->vqi", lidar2img, homo)  # [V, Q, 4]
    mask = cam[..., 2] > DEPTH_EPS  # [V, Q]
    uv = cam[..., 0:2] / torch.clamp(cam[..., 2:3], min=DEPTH_EPS)  # [V, Q, 2] pixels
    h_pad, w_pad = padded_hw
    uv = (uv / torch.tensor([w_pad, h_pad], dtype=x.dtype) - 0.5) * 2
    mask = mask & (uv[..., 0] > -1) & (uv[..., 0] < 1) & (uv[..., 1] > -1) & (uv[..., 1] < 1)  # [V, Q]
    sampled = torch.stack([F.grid_sample(f, uv.view(v, q, 1, 2), mode="bilinear", padding_mode="zeros",
                                         align_corners=False)[..., 0] for f in feats], dim=-1)  # [V, C, Q, L]
    sampled = torch.nan_to_num(sampled)
    scale = weights.permute(1, 0, 3, 2)[..., 0] * mask.unsqueeze(-1).to(x.dtype)  # [V, Q, L]
    out = torch.einsum("vcql,vql->qc", sampled, scale)  # [Q, C]
    pos_feat = _position_encoder(w, inverse_sigmoid(ref), f"{prefix}.position_encoder")
    return w.linear(out, f"{prefix}.output_proj") + x + pos_feat


def _position_encoder(w: Float64Weights, x: torch.Tensor, prefix: str) -> torch.Tensor:
    """Sequential(Linear(3, C), LN, ReLU, Linear(C, C), LN, ReLU)."""
    x = F.relu(w.layer_norm(w.linear(x, f"{prefix}.0"), f"{prefix}.1"))
    return F.relu(w.layer_norm(w.linear(x, f"{prefix}.3"), f"{prefix}.4"))


def decoder_layer(w: Float64Weights, x, pos, ref, feats, lidar2img, padded_hw, pc_range, prefix: str) -> torch.Tensor:
    """DetrTransformerDecoderLayer, post-norm: self_attn, norm, cross_attn, norm, ffn, norm."""
    x = w.layer_norm(x + self_attention(w, x, pos, f"{prefix}.attentions.0.attn"), f"{prefix}.norms.0")
    x = w.layer_norm(cross_attention(w, x, pos, ref, feats, lidar2img, padded_hw, pc_range,
                                     f"{prefix}.attentions.1"), f"{prefix}.norms.1")
    ffn = w.linear(F.relu(w.linear(x, f"{prefix}.ffns.0.layers.0.0")), f"{prefix}.ffns.0.layers.1")
    return w.layer_norm(x + ffn, f"{prefix}.norms.2")


def _wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """-> (-pi, pi]."""
    return math.pi - torch.remainder(math.pi - a, 2 * math.pi)


def reference_first_frame(kind: str, sd: dict, images_rgb, lidar2img, pc_range=DEFAULT_PC_RANGE) -> dict:
    """The published model's first-frame output for every query, in query order (no top-k, no score filter).

    kind "detr3d" | "mutr3d"; sd the published state_dict; images_rgb uint8 [V, H, W, 3]; lidar2img [V, 4, 4] for
    the unpadded H x W image (the padding is bottom/right, so it is the padded image's too). Returns numpy:
    center [Q, 3] (the nuScenes export's: the raw predicted centre, for MUTR3D its bottom), center_gravity [Q, 3]
    (MUTR3D: bottom + h / 2; DETR3D: = center), wlh [Q, 3], yaw_mm [Q] (atan2(sin, cos) of the net),
    yaw_nus [Q] = -yaw_mm - pi / 2 in (-pi, pi], velocity [Q, 2] (LiDAR frame), logits [Q, 7] of the tracking
    classes (car, truck, bus, trailer, motorcycle, bicycle, pedestrian), scores [Q] (their max sigmoid),
    labels [Q] (the argmax); float64 and int64."""
    if kind not in ("detr3d", "mutr3d"):
        raise ValueError(f"kind: expected 'detr3d' or 'mutr3d', got {kind!r}")
    w = Float64Weights(sd)
    mutr = kind == "mutr3d"
    with torch.no_grad():
        x = normalize_and_pad(images_rgb)  # [V, 3, H_pad, W_pad]
        padded_hw = tuple(x.shape[-2:])
        feats = fpn(w, resnet_caffe(w, x))
        if mutr:
            feats = add_feature_positions(w, feats)
        proj = torch.as_tensor(np.asarray(lidar2img)).to(torch.float64)  # [V, 4, 4]
        head = "pts_bbox_head"
        top = "" if mutr else f"{head}."  # MUTR3D keeps query_embedding at the tracker (2.4)
        embedding = w[f"{top}query_embedding.weight"]  # [Q, 2C]
        c = embedding.shape[1] // 2
        pos, query = embedding[:, :c], embedding[:, c:]  # query_pos first (2.6)
        ref = torch.sigmoid(w.linear(pos, "reference_points" if mutr else f"{head}.transformer.reference_points"))
        size = w.linear(pos, "bbox_size_fc") if mutr else None  # [Q, 3] log w, l, h (MUTR3D)
        layers = w.indices(rf"{head}\.transformer\.decoder\.layers\.(\d+)\.")
        for lid in layers:
            query = decoder_layer(w, query, pos, ref, feats, proj, padded_hw, pc_range,
                                  f"{head}.transformer.decoder.layers.{lid}")
            t = _mlp(w, query, f"{head}.reg_branches.{lid}", layer_norm=False)  # [Q, 10] or [Q, 6]
            ref = torch.sigmoid(torch.stack([t[:, 0], t[:, 1], t[:, 4]], dim=1) + inverse_sigmoid(ref))
            if mutr:
                size = size + torch.stack([t[:, 2], t[:, 3], t[:, 5]], dim=1)  # accumulated in log space
        last = layers[-1]
        # The head's decode of the last layer (3.6): its centre is the decoder's refined reference point.
        low, high = torch.tensor(pc_range[:3], dtype=torch.float64), torch.tensor(pc_range[3:], dtype=torch.float64)
        center = ref * (high - low) + low  # [Q, 3]
        if mutr:
            wlh = torch.exp(size)
            sin_cos = _mlp(w, query, f"{head}.direction_branches.{last}", layer_norm=False)  # [Q, 2]
            velocity = _mlp(w, query, f"{head}.velo_branches.{last}", layer_norm=False)  # [Q, 2]
        else:
            wlh = torch.exp(torch.stack([t[:, 2], t[:, 3], t[:, 5]], dim=1))
            sin_cos, velocity = t[:, 6:8], t[:, 8:10]
        yaw_mm = torch.atan2(sin_cos[:, 0], sin_cos[:, 1])
        logits = _mlp(w, query, f"{head}.cls_branches.{last}", layer_norm=True)  # [Q, K]
        if not mutr:
            logits = logits[:, list(DETR3D_TRACKING_ROWS)]  # [Q, 7]
        scores, labels = torch.sigmoid(logits).max(dim=1)
        center_gravity = center.clone()
        if mutr:
            center_gravity[:, 2] = center[:, 2] + wlh[:, 2] / 2
        out = {"center": center, "center_gravity": center_gravity, "wlh": wlh, "yaw_mm": yaw_mm,
               "yaw_nus": _wrap_angle(-yaw_mm - math.pi / 2), "velocity": velocity, "logits": logits,
               "scores": scores, "labels": labels}
        return {k: v.numpy() for k, v in out.items()}
