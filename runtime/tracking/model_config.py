"""The model configuration: one frozen dataclass, stored as a plain dict in checkpoints and manifests."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from runtime.core.errors import InputError
from runtime.core.fields import key_field
from runtime.scenes.nuscenes_names import TRACKING_CLASSES

BOX_CODE_SIZE = 10  # [cx, cy, cz, log w, log l, log h, sin yaw, cos yaw, vx, vy]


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

    @property
    def lmm_head_dim(self) -> int:
        return self.embed_dims // self.lmm_heads

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["pc_range"] = list(self.pc_range)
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
        for f in dataclasses.fields(cls):
            if f.name in kw and f.type in ("int", int):
                if not (isinstance(kw[f.name], int) and not isinstance(kw[f.name], bool)):
                    raise InputError(source, f"config.{f.name}", "expected an integer")
                if kw[f.name] < 1:  # every count and size of the model; 0 would divide by zero below
                    raise InputError(source, f"config.{f.name}", f"expected a positive integer, got {kw[f.name]}")
        cfg = cls(**kw)
        if cfg.embed_dims % cfg.lmm_heads or cfg.embed_dims % cfg.num_heads:
            raise InputError(source, "config.embed_dims", "must be divisible by num_heads and lmm_heads")
        return cfg


PRESETS = {
    # MUTR3D / STAR-Track as published: ResNet-101, FPN from stage 2 with 4 levels of 256, 6 layers, 300 queries.
    # ffn_dims 2048 (DETR3D has 512) stands in for what this model leaves out (DCN, MUTR3D's query interaction
    # and memory bank) so the count lands near the paper's 62M: 60.2M here, 54.3M with 512.
    "paper": ModelConfig(name="paper", backbone_depth=101, backbone_width=64, fpn_start_stage=2, fpn_levels=4,
                         embed_dims=256, num_layers=6, num_queries=300, num_heads=8, ffn_dims=2048, lmm_heads=8,
                         image_height=900, image_width=1600),
    # Small enough to train on 2 CPU cores: ResNet-18 layout at width 32, 192x352 input, FPN 3 x 128,
    # 4 layers, 100 queries: about 0.28 s of bf16 training per frame on one core here (0.85 s per 3-frame clip).
    "tiny": ModelConfig(name="tiny", backbone_depth=18, backbone_width=32, fpn_start_stage=2, fpn_levels=3,
                        embed_dims=128, num_layers=4, num_queries=100, num_heads=8, ffn_dims=256, lmm_heads=8,
                        image_height=192, image_width=352),
}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise InputError("<command line>", "config", f"unknown preset {name!r}, expected one of {sorted(PRESETS)}")
    return PRESETS[name]
