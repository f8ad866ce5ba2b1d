"""The model configuration: one frozen dataclass, stored as a plain dict in checkpoints and manifests."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from runtime.core.errors import InputError
from runtime.core.fields import key_field
from runtime.scenes.nuscenes_names import TRACKING_CLASSES

BOX_CODE_SIZE = 10  # [cx, cy, cz, log w, log l, log h, sin yaw, cos yaw, vx, vy]
# The fields of the published architectures (startrack.artifacts/6 on); every earlier model has their defaults.
PUBLISHED_FIELDS = ("resnet_style", "dcn_stages", "frozen_stages", "frozen_bn", "image_norm", "pad_divisor",
                    "fpn_norm", "feature_pos", "box_head", "z_origin", "frame")
# The values a config's choice fields take; the first is the default.
CHOICES = {"resnet_style": ("pytorch", "caffe"), "image_norm": ("imagenet_rgb", "caffe_bgr"),
           "fpn_norm": ("none", "bn"), "feature_pos": ("none", "sine_level_cam"), "box_head": ("detr3d", "mutr3d"),
           "z_origin": ("gravity", "bottom"), "frame": ("ego", "lidar")}


@dataclass(frozen=True)
class ModelConfig:
    name: str
    backbone_depth: int  # ResNet 18, 50 or 101
    backbone_width: int  # channels of the stem and first stage (64 for the standard ResNet)
    fpn_start_stage: int  # first ResNet stage (1..4) that feeds the FPN
    fpn_levels: int  # L, extra levels come from stride-2 convs on the last output
    embed_dims: int  # C
    num_layers: int
    num_queries: int  # Q
    num_heads: int
    ffn_dims: int
    lmm_heads: int  # h blocks of d x d, d = C / h
    image_height: int
    image_width: int
    num_cams: int = 6
    num_classes: int = len(TRACKING_CLASSES)
    pc_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    # The published architectures (DETR3D, MUTR3D). Every default is what the tiny preset has always been, so
    # its checkpoints and artifacts keep loading with the same graphs.
    resnet_style: str = "pytorch"  # "caffe": the stride on the first 1x1 of a stage's first block (mmdet)
    dcn_stages: tuple[int, ...] = ()  # stages (1..4) whose 3x3 convs are modulated deformable convs (DCNv2)
    frozen_stages: int = -1  # in training: -1 nothing, 0 the stem, k the stem and stages 1..k (mmdet)
    frozen_bn: bool = False  # BatchNorm statistics and affine never train (mmdet requires_grad=False, norm_eval)
    image_norm: str = "imagenet_rgb"  # "caffe_bgr": BGR, the caffe mean subtracted, std 1
    pad_divisor: int = 1  # the backbone graph pads its input bottom/right to a multiple of this (zeros)
    fpn_norm: str = "none"  # "bn": each FPN conv followed by BatchNorm (MUTR3D)
    feature_pos: str = "none"  # "sine_level_cam": a sine encoding + learned level and camera embeddings added
    box_head: str = "detr3d"  # "mutr3d": separate centre/size, direction and velocity branches, log sizes summed
    z_origin: str = "gravity"  # "bottom": the head's cz is the bottom centre; boxes are written at the gravity centre
    frame: str = "ego"  # "lidar": pc_range, reference points and boxes are relative to the LiDAR (LIDAR_TOP)

    @property
    def lmm_head_dim(self) -> int:
        return self.embed_dims // self.lmm_heads

    @property
    def padded_size(self) -> tuple[int, int]:
        """(H, W) of the backbone's input after padding: what the projections are normalised by."""
        d = self.pad_divisor
        return -(-self.image_height // d) * d, -(-self.image_width // d) * d

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["pc_range"] = list(self.pc_range)
        d["dcn_stages"] = list(self.dcn_stages)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "<config>") -> "ModelConfig":
        if not isinstance(d, dict):
            raise InputError(source, "config", "expected a mapping")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(source, f"config.{key_field(unknown[0])}", "unknown field")
        missing = sorted(f.name for f in dataclasses.fields(cls)
                         if f.name not in d and f.default is dataclasses.MISSING)
        if missing:
            raise InputError(source, f"config.{missing[0]}", "missing")
        kw = dict(d)
        if not isinstance(kw["name"], str):
            raise InputError(source, "config.name", "expected a string")
        if "pc_range" in kw:
            r = kw["pc_range"]
            if not (isinstance(r, (list, tuple)) and len(r) == 6
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r)):
                raise InputError(source, "config.pc_range", "expected 6 finite numbers")
            if not all(r[i] < r[i + 3] for i in range(3)):
                raise InputError(source, "config.pc_range", "expected [x_min, y_min, z_min, x_max, y_max, z_max]")
            kw["pc_range"] = tuple(float(x) for x in r)
        for name, allowed in CHOICES.items():
            if name in kw and (not isinstance(kw[name], str) or kw[name] not in allowed):
                raise InputError(source, f"config.{name}", f"expected one of {list(allowed)}")
        if "frozen_bn" in kw and not isinstance(kw["frozen_bn"], bool):
            raise InputError(source, "config.frozen_bn", "expected true or false")
        if "frozen_stages" in kw:
            v = kw["frozen_stages"]
            if not (isinstance(v, int) and not isinstance(v, bool) and -1 <= v <= 4):
                raise InputError(source, "config.frozen_stages", "expected an integer from -1 to 4")
        if "dcn_stages" in kw:
            v = kw["dcn_stages"]
            if not (isinstance(v, (list, tuple)) and all(type(x) is int and 1 <= x <= 4 for x in v)
                    and list(v) == sorted(set(v))):
                raise InputError(source, "config.dcn_stages", "expected increasing stage numbers from 1 to 4")
            kw["dcn_stages"] = tuple(v)
        for f in dataclasses.fields(cls):
            if f.name in kw and f.type in ("int", int) and f.name != "frozen_stages":
                if not (isinstance(kw[f.name], int) and not isinstance(kw[f.name], bool)):
                    raise InputError(source, f"config.{f.name}", "expected an integer")
                if kw[f.name] < 1:  # every count and size of the model; 0 would divide by zero below
                    raise InputError(source, f"config.{f.name}", f"expected a positive integer, got {kw[f.name]}")
        cfg = cls(**kw)
        if cfg.embed_dims % cfg.lmm_heads or cfg.embed_dims % cfg.num_heads:
            raise InputError(source, "config.embed_dims", "must be divisible by num_heads and lmm_heads")
        return cfg


_PUBLISHED = dict(backbone_depth=101, backbone_width=64, fpn_start_stage=2, fpn_levels=4, embed_dims=256,
                  num_layers=6, num_heads=8, ffn_dims=512, lmm_heads=8, image_height=900, image_width=1600,
                  resnet_style="caffe", dcn_stages=(3, 4), frozen_stages=1, frozen_bn=True, image_norm="caffe_bgr",
                  pad_divisor=32, frame="lidar")
PRESETS = {
    # Small enough to train on 2 CPU cores: ResNet-18 layout at width 32, 192x352 input, FPN 3 x 128,
    # 4 layers, 100 queries: about 0.28 s of bf16 training per frame on one core here (0.85 s per 3-frame clip).
    "tiny": ModelConfig(name="tiny", backbone_depth=18, backbone_width=32, fpn_start_stage=2, fpn_levels=3,
                        embed_dims=128, num_layers=4, num_queries=100, num_heads=8, ffn_dims=256, lmm_heads=8,
                        image_height=192, image_width=352),
    # DETR3D as published (detr3d_res101_gridmask.py): ResNet-101 caffe with DCNv2 in stages 3-4, frozen BN and
    # stem + stage 1, FPN from stage 2 to 4 levels of 256 (the fourth a stride-2 conv on P5), 6 post-norm layers,
    # FFN 512, 900 queries, caffe BGR input padded to a multiple of 32, predicting in the LiDAR frame.
    "detr3d_r101": ModelConfig(name="detr3d_r101", num_queries=900, **_PUBLISHED),
    # MUTR3D's detector: DETR3D's, with BatchNorm in the FPN, a sine encoding plus level and camera embeddings on
    # the features, separate regression, direction and velocity branches, log sizes that add up over the layers
    # from bbox_size_fc, the bottom centre as its regressed z, and 300 queries.
    "mutr3d_r101": ModelConfig(name="mutr3d_r101", num_queries=300, fpn_norm="bn", feature_pos="sine_level_cam",
                               box_head="mutr3d", z_origin="bottom", **_PUBLISHED),
}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise InputError("<command line>", "config", f"unknown preset {name!r}, expected one of {sorted(PRESETS)}")
    return PRESETS[name]
