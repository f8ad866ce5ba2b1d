"""build_model: the one place that reads a ModelConfig and turns it into keyword arguments for the modules."""

from __future__ import annotations

from torch import nn

from runtime.core.errors import InputError
from runtime.tracking.model_config import BOX_CODE_SIZE, ModelConfig
from startrack_model.backbone import RESNET_LAYOUTS, ImageNormalizer, ResNet
from startrack_model.decoder import Decoder, DecoderLayer
from startrack_model.feature_embedding import FeaturePositionEmbedding
from startrack_model.feature_sampling import Detr3DCrossAttention
from startrack_model.fpn import FPN
from startrack_model.heads import Mutr3DPredictionHeads, PredictionHeads
from startrack_model.lmm import LatentMotionModel
from startrack_model.model import StarTrack
from startrack_model.queries import QueryGenerator
from startrack_model.track_embedding import TrackEmbedding

DROPOUT = 0.1  # DETR3D's; inactive in eval and in every exported graph


def validate_config(cfg: ModelConfig, source: str = "<config>") -> None:
    """Refuse values the modules cannot be built from, naming the field."""
    def bad(field: str, problem: str) -> InputError:
        return InputError(source, f"config.{field}", problem)

    if cfg.backbone_depth not in RESNET_LAYOUTS:
        raise bad("backbone_depth", f"expected one of {sorted(RESNET_LAYOUTS)}")
    if not 1 <= cfg.fpn_start_stage <= 4:
        raise bad("fpn_start_stage", "expected 1..4")
    for field in ("backbone_width", "fpn_levels", "embed_dims", "num_layers", "num_queries", "num_heads",
                  "ffn_dims", "lmm_heads", "num_cams", "num_classes"):
        if getattr(cfg, field) < 1:
            raise bad(field, "expected a positive integer")
    if cfg.image_height < 32 or cfg.image_width < 32:
        raise bad("image_height" if cfg.image_height < 32 else "image_width", "expected at least 32 pixels")
    if cfg.embed_dims % cfg.num_heads or cfg.embed_dims % cfg.lmm_heads:
        raise bad("embed_dims", "must be divisible by num_heads and lmm_heads")
    if any(not cfg.pc_range[i] < cfg.pc_range[i + 3] for i in range(3)):
        raise bad("pc_range", "expected [x_min, y_min, z_min, x_max, y_max, z_max] with min < max")
    if cfg.dcn_stages and RESNET_LAYOUTS[cfg.backbone_depth][0] != "bottleneck":
        raise bad("dcn_stages", f"deformable convolutions need a bottleneck ResNet (50, 101, 152), not "
                                f"{cfg.backbone_depth}")
    if cfg.z_origin != "gravity" and cfg.box_head != "mutr3d":
        raise bad("z_origin", "a bottom-centre z is MUTR3D's (box_head mutr3d)")
    if cfg.feature_pos != "none" and cfg.embed_dims % 2:
        raise bad("embed_dims", "a sine position encoding needs an even number of channels")


def build_model(cfg: ModelConfig, source: str = "<config>") -> StarTrack:
    """A freshly initialised StarTrack (torch's global RNG decides the weights: seed it first)."""
    validate_config(cfg, source)
    c = cfg.embed_dims
    stages_available = 5 - cfg.fpn_start_stage
    stages_used = min(cfg.fpn_levels, stages_available)
    backbone = ResNet(depth=cfg.backbone_depth, base_width=cfg.backbone_width,
                      num_stages=cfg.fpn_start_stage - 1 + stages_used, style=cfg.resnet_style,
                      dcn_stages=cfg.dcn_stages, frozen_bn=cfg.frozen_bn, frozen_stages=cfg.frozen_stages,
                      # a frozen BN scale that starts at zero would never leave it: no branch would ever train
                      zero_init_residual=not cfg.frozen_bn)
    fpn = FPN(in_channels=backbone.out_channels[cfg.fpn_start_stage - 1:], out_channels=c, num_outs=cfg.fpn_levels,
              norm=cfg.fpn_norm)
    padded_h, padded_w = cfg.padded_size  # the projections are normalised by the padded image (DETR3D)
    layers = [
        DecoderLayer(embed_dims=c, num_heads=cfg.num_heads, ffn_dims=cfg.ffn_dims, dropout=DROPOUT,
                     cross_attn=Detr3DCrossAttention(embed_dims=c, num_cams=cfg.num_cams, num_levels=cfg.fpn_levels,
                                                     pc_range=cfg.pc_range, image_width=padded_w,
                                                     image_height=padded_h, dropout=DROPOUT))
        for _ in range(cfg.num_layers)
    ]
    if cfg.box_head == "mutr3d":
        heads = [Mutr3DPredictionHeads(embed_dims=c, num_classes=cfg.num_classes, pc_range=cfg.pc_range,
                                       z_origin=cfg.z_origin) for _ in range(cfg.num_layers)]
        size_fc = nn.Linear(c, 3)  # MUTR3D's bbox_size_fc: every row's first log size, from its position
    else:
        heads = [PredictionHeads(embed_dims=c, num_classes=cfg.num_classes, pc_range=cfg.pc_range,
                                 code_size=BOX_CODE_SIZE) for _ in range(cfg.num_layers)]
        size_fc = None
    embedding = (FeaturePositionEmbedding(embed_dims=c, num_levels=cfg.fpn_levels, num_cams=cfg.num_cams)
                 if cfg.feature_pos == "sine_level_cam" else None)
    model = StarTrack(
        normalizer=ImageNormalizer(mode=cfg.image_norm, pad_divisor=cfg.pad_divisor), backbone=backbone, fpn=fpn,
        fpn_start_stage=cfg.fpn_start_stage,
        queries=QueryGenerator(num_queries=cfg.num_queries, embed_dims=c),
        decoder=(Decoder(layers=layers, heads=heads) if size_fc is None and embedding is None
                 else Decoder(layers=layers, heads=heads, bbox_size_fc=size_fc, feature_embedding=embedding)),
        lmm=LatentMotionModel(embed_dims=c, num_heads=cfg.lmm_heads, hidden_dims=c),
        track_embedding=TrackEmbedding(embed_dims=c, ffn_dims=cfg.ffn_dims),
    )
    model.config = cfg
    return model


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())
