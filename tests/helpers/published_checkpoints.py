"""State dicts with the published DETR3D and MUTR3D key names, shapes and order (notes/published_layouts.md 1.3-1.6,
2.2-2.4: 946 and 1094 keys at full size), at any size, and mmcv-style files holding them. Written from the spec's
tables, sharing no code with startrack_model (not a test module)."""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from startrack_model.import_published import PUBLISHED_CLASSES

BLOCKS = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}  # Bottleneck blocks per stage
DCN_OFFSET_CHANNELS = 27  # deform_groups 1 x 3 x 3 x 3
DETR3D_CODE_WEIGHTS = (1.0,) * 8 + (0.2, 0.2)
RADAR_CHANNELS, RADAR_IN = 32, 13
Layout = list[tuple[str, tuple[int, ...]]]


def _bn(prefix: str, c: int) -> Layout:
    return [(f"{prefix}.{s}", (c,)) for s in ("weight", "bias", "running_mean", "running_var")] + \
        [(f"{prefix}.num_batches_tracked", ())]


def _linear(prefix: str, out: int, inp: int) -> Layout:
    return [(f"{prefix}.weight", (out, inp)), (f"{prefix}.bias", (out,))]


def _ln(prefix: str, c: int) -> Layout:
    return [(f"{prefix}.weight", (c,)), (f"{prefix}.bias", (c,))]


def backbone_layout(depth: int = 101, width: int = 64, dcn_stages: tuple[int, ...] = (3, 4)) -> Layout:
    """mmdet ResNet (caffe style; the stride does not change a shape) with DCNv2 `conv2.conv_offset` (1.3)."""
    keys = [("img_backbone.conv1.weight", (width, 3, 7, 7))] + _bn("img_backbone.bn1", width)
    inplanes = width
    for i, blocks in enumerate(BLOCKS[depth]):
        planes = width * 2 ** i
        for j in range(blocks):
            p = f"img_backbone.layer{i + 1}.{j}"
            cin = inplanes if j == 0 else 4 * planes
            keys += [(f"{p}.conv1.weight", (planes, cin, 1, 1))] + _bn(f"{p}.bn1", planes)
            keys.append((f"{p}.conv2.weight", (planes, planes, 3, 3)))
            if i + 1 in dcn_stages:
                keys += [(f"{p}.conv2.conv_offset.weight", (DCN_OFFSET_CHANNELS, planes, 3, 3)),
                         (f"{p}.conv2.conv_offset.bias", (DCN_OFFSET_CHANNELS,))]
            keys += _bn(f"{p}.bn2", planes)
            keys += [(f"{p}.conv3.weight", (4 * planes, planes, 1, 1))] + _bn(f"{p}.bn3", 4 * planes)
            if j == 0:
                keys += [(f"{p}.downsample.0.weight", (4 * planes, inplanes, 1, 1))] + _bn(f"{p}.downsample.1",
                                                                                           4 * planes)
        inplanes = 4 * planes
    return keys


def neck_layout(width: int, channels: int, levels: int, bn: bool) -> Layout:
    """mmdet FPN from stage 2 (start_level=1): 3 laterals, `levels` fpn_convs (the last ones the extra convs);
    ConvModule `conv` with a bias (DETR3D) or without one and a `bn` (MUTR3D) (1.4, 2.2)."""
    def conv_module(prefix: str, cin: int, k: int) -> Layout:
        if bn:
            return [(f"{prefix}.conv.weight", (channels, cin, k, k))] + _bn(f"{prefix}.bn", channels)
        return [(f"{prefix}.conv.weight", (channels, cin, k, k)), (f"{prefix}.conv.bias", (channels,))]

    keys: Layout = []
    for i, cin in enumerate((8 * width, 16 * width, 32 * width)):
        keys += conv_module(f"img_neck.lateral_convs.{i}", cin, 1)
    for i in range(levels):
        keys += conv_module(f"img_neck.fpn_convs.{i}", channels, 3)
    return keys


def decoder_layer_layout(prefix: str, c: int, ffn: int, cams: int, levels: int) -> Layout:
    """mmcv BaseTransformerLayer: MultiheadAttention `.attn`, Detr3DCrossAtten, FFN, three norms: 26 keys (1.5)."""
    a = f"{prefix}.attentions"
    keys = [(f"{a}.0.attn.in_proj_weight", (3 * c, c)), (f"{a}.0.attn.in_proj_bias", (3 * c,))]
    keys += _linear(f"{a}.0.attn.out_proj", c, c)
    keys += _linear(f"{a}.1.attention_weights", cams * levels, c) + _linear(f"{a}.1.output_proj", c, c)
    keys += _linear(f"{a}.1.position_encoder.0", c, 3) + _ln(f"{a}.1.position_encoder.1", c)
    keys += _linear(f"{a}.1.position_encoder.3", c, c) + _ln(f"{a}.1.position_encoder.4", c)
    keys += _linear(f"{prefix}.ffns.0.layers.0.0", ffn, c) + _linear(f"{prefix}.ffns.0.layers.1", c, ffn)
    for n in range(3):
        keys += _ln(f"{prefix}.norms.{n}", c)
    return keys


def _cls_branch(prefix: str, c: int, classes: int) -> Layout:
    return _linear(f"{prefix}.0", c, c) + _ln(f"{prefix}.1", c) + _linear(f"{prefix}.3", c, c) + \
        _ln(f"{prefix}.4", c) + _linear(f"{prefix}.6", classes, c)


def _reg_branch(prefix: str, c: int, out: int) -> Layout:
    return _linear(f"{prefix}.0", c, c) + _linear(f"{prefix}.2", c, c) + _linear(f"{prefix}.4", out, c)


def detr3d_layout(*, depth: int = 101, width: int = 64, layers: int = 6, queries: int = 900, channels: int = 256,
                  ffn: int = 512, levels: int = 4, cams: int = 6, code_weights: bool = True) -> Layout:
    """Detr3D (an MVXTwoStageDetector: pts_bbox_head, img_backbone, img_neck); the head's own code_weights first,
    then transformer (decoder, reference_points), cls_branches, reg_branches, query_embedding (1.5)."""
    c = channels
    head: Layout = [("pts_bbox_head.code_weights", (10,))] if code_weights else []
    for i in range(layers):
        head += decoder_layer_layout(f"pts_bbox_head.transformer.decoder.layers.{i}", c, ffn, cams, levels)
    head += _linear("pts_bbox_head.transformer.reference_points", 3, c)
    for i in range(layers):
        head += _cls_branch(f"pts_bbox_head.cls_branches.{i}", c, 10)
    for i in range(layers):
        head += _reg_branch(f"pts_bbox_head.reg_branches.{i}", c, 10)
    head.append(("pts_bbox_head.query_embedding.weight", (queries, 2 * c)))
    return head + backbone_layout(depth, width) + neck_layout(width, c, levels, bn=False)


def mutr3d_layout(*, depth: int = 101, width: int = 64, layers: int = 6, queries: int = 300, channels: int = 256,
                  ffn: int = 512, levels: int = 4, cams: int = 6) -> Layout:
    """MUTRCamTracker: pts_bbox_head (level/cam embeddings, decoder, cls/reg/direction/velo branches), img_backbone,
    img_neck (with BN), then reference_points, bbox_size_fc, query_embedding and the modules an importer drops:
    query_interact, memory_bank, criterion, radar_encoder (2.3, 2.4)."""
    c = channels
    keys: Layout = [("pts_bbox_head.level_embeds", (levels, c)), ("pts_bbox_head.cam_embeds", (cams, c))]
    for i in range(layers):
        keys += decoder_layer_layout(f"pts_bbox_head.transformer.decoder.layers.{i}", c, ffn, cams, levels)
    for i in range(layers):
        keys += _cls_branch(f"pts_bbox_head.cls_branches.{i}", c, 7)
    for name, out in (("reg", 6), ("direction", 2), ("velo", 2)):
        for i in range(layers):
            keys += _reg_branch(f"pts_bbox_head.{name}_branches.{i}", c, out)
    keys += backbone_layout(depth, width) + neck_layout(width, c, levels, bn=True)
    keys += _linear("reference_points", 3, c) + _linear("bbox_size_fc", 3, c)
    keys.append(("query_embedding.weight", (queries, 2 * c)))
    q = "query_interact"
    keys += [(f"{q}.self_attn.in_proj_weight", (3 * c, c)), (f"{q}.self_attn.in_proj_bias", (3 * c,))]
    keys += _linear(f"{q}.self_attn.out_proj", c, c) + _linear(f"{q}.linear1", c, c) + _linear(f"{q}.linear2", c, c)
    keys += _linear(f"{q}.linear_pos1", c, c) + _linear(f"{q}.linear_pos2", c, c) + _ln(f"{q}.norm_pos", c)
    keys += _linear(f"{q}.linear_feat1", c, c) + _linear(f"{q}.linear_feat2", c, c) + _ln(f"{q}.norm_feat", c)
    keys += _ln(f"{q}.norm1", c) + _ln(f"{q}.norm2", c)
    m = "memory_bank"
    keys += _linear(f"{m}.save_proj", c, c)
    keys += [(f"{m}.temporal_attn.in_proj_weight", (3 * c, c)), (f"{m}.temporal_attn.in_proj_bias", (3 * c,))]
    keys += _linear(f"{m}.temporal_attn.out_proj", c, c)
    keys += _linear(f"{m}.temporal_fc1", c, c) + _linear(f"{m}.temporal_fc2", c, c)
    keys += _ln(f"{m}.temporal_norm1", c) + _ln(f"{m}.temporal_norm2", c)
    keys.append(("criterion.code_weights", (10,)))
    keys += _bn("radar_encoder.feat_layers.0.norm", RADAR_CHANNELS)
    keys.append(("radar_encoder.feat_layers.0.linear.weight", (RADAR_CHANNELS, RADAR_IN)))
    return keys


def fill(layout: Layout, values: str = "random", seed: int = 0) -> OrderedDict:
    """Tensors for a layout: "zeros", or "random" (seeded) at the scales of a trained net: conv/linear weights
    N(0, 1/fan_in), biases and running means N(0, 0.1^2), norm weights around 1, running variances in [0.5, 1.5],
    embeddings N(0, 1), code_weights DETR3D's default, num_batches_tracked an int64 count."""
    assert values in ("random", "zeros")
    gen = torch.Generator().manual_seed(seed)
    sd = OrderedDict()
    for key, shape in layout:
        if key.endswith("num_batches_tracked"):
            sd[key] = torch.tensor(0 if values == "zeros" else 1000, dtype=torch.int64)
            continue
        if values == "zeros":
            sd[key] = torch.zeros(shape)
        elif key.endswith("code_weights"):
            sd[key] = torch.tensor(DETR3D_CODE_WEIGHTS)
        elif key.endswith("running_var"):
            sd[key] = 0.5 + torch.rand(shape, generator=gen)
        elif key.endswith(("embeds", "query_embedding.weight")):
            sd[key] = torch.randn(shape, generator=gen)
        elif len(shape) >= 2:
            sd[key] = torch.randn(shape, generator=gen) / math.sqrt(math.prod(shape[1:]))
        elif key.endswith(("bias", "running_mean")):
            sd[key] = 0.1 * torch.randn(shape, generator=gen)
        else:  # BatchNorm / LayerNorm weights
            sd[key] = 1.0 + 0.1 * torch.randn(shape, generator=gen)
    # What mmcv's get_state_dict keeps: module versions (DCN records 2); a reader drops them.
    sd._metadata = OrderedDict([("", {"version": 1})] + [(k[:-len(".conv_offset.weight")], {"version": 2})
                                                           for k, _ in layout if k.endswith(".conv_offset.weight")])
    return sd


def detr3d_state_dict(values: str = "random", seed: int = 0, **sizes) -> OrderedDict:
    return fill(detr3d_layout(**sizes), values, seed)


def mutr3d_state_dict(values: str = "random", seed: int = 0, **sizes) -> OrderedDict:
    return fill(mutr3d_layout(**sizes), values, seed)


# Small sizes: ResNet-50 layout at width 8, 2 layers, 20 queries, C = 64, FFN 128, 4 levels, 6 cameras.
SMALL = dict(depth=50, width=8, layers=2, queries=20, channels=64, ffn=128, levels=4, cams=6)

DEFAULT_META = {
    "mmcv_version": "1.3.14",
    "mmdet_version": "2.14.0",
    "config": "point_cloud_range = [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]\nvoxel_size = [0.2, 0.2, 8]\n",
    "epoch": 24, "iter": 84384, "time": "Thu Jun 10 12:00:00 2021",
}


def save_mmcv(path: Path, state_dict: dict, *, legacy: bool = False, optimizer: bool = True,
              meta: dict | None = None) -> Path:
    """What mmcv's save_checkpoint writes: {meta, state_dict, optimizer}, in torch's zip or (legacy) its pre-1.6
    serialisation. meta holds a numpy float64 and a numpy dtype, as a real file's may."""
    meta = dict(DEFAULT_META if meta is None else meta)
    mutr3d = "bbox_size_fc.weight" in state_dict
    meta.setdefault("CLASSES", list(PUBLISHED_CLASSES["mutr3d" if mutr3d else "detr3d"]))  # the config's order
    meta.setdefault("seed", np.float64(0.0))
    meta.setdefault("dtype", np.dtype("float32"))
    obj = {"meta": meta, "state_dict": state_dict}
    if optimizer:
        first = next(iter(state_dict.values()))
        obj["optimizer"] = {"state": {0: {"step": torch.tensor(10.0), "exp_avg": torch.zeros_like(first),
                                          "exp_avg_sq": torch.zeros_like(first)}},
                            "param_groups": [{"lr": 2e-4, "weight_decay": 0.01, "params": [0]}]}
    torch.save(obj, path, _use_new_zipfile_serialization=not legacy)
    return path
