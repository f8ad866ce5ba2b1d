"""import_published: a DETR3D or MUTR3D state_dict under its mmcv key names -> a StarTrack of the detr3d_r101 or
mutr3d_r101 preset (shapes inferred from the tensors), every published tensor copied or exactly converted
(notes/published_layouts.md); any other key, a missing one or another shape is refused by name."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import NamedTuple

import torch

from runtime.core.errors import InputError
from runtime.core.fields import key_field
from runtime.tracking.model_config import PRESETS, ModelConfig
from startrack_model.backbone import RESNET_LAYOUTS
from startrack_model.builder import build_model, validate_config
from startrack_model.model import StarTrack

PRESET_OF = {"detr3d": "detr3d_r101", "mutr3d": "mutr3d_r101"}
LABEL = {"detr3d": "DETR3D", "mutr3d": "MUTR3D"}
HEAD = "pts_bbox_head."
# Keys of the published files that inference does not use, read by no module of ours: DETR3D's loss weights; MUTR3D's
# query interaction module, memory bank, loss weights and the radar encoder it builds but never runs. An entry
# ending in "." is a prefix.
DROPPED = {"detr3d": ("pts_bbox_head.code_weights",),
           "mutr3d": ("query_interact.", "memory_bank.", "criterion.code_weights", "radar_encoder.")}
# Ours, never in a published file: the motion model and track embedding start as identities, the track position
# encoder as build_model initialises it (seed 0).
OWN_PREFIXES = ("lmm.", "track_embedding.", "queries.track_position_encoder.")
# DETR3D's 10 classes in its order -> our 7 tracking classes (car, truck, bus, trailer, motorcycle, bicycle,
# pedestrian): its rows car 0, truck 1, bus 3, trailer 4, motorcycle 6, bicycle 7, pedestrian 8 (spec 4).
DETR3D_TRACKING_ROWS = (0, 1, 3, 4, 6, 7, 8)
# The class order of each published config (meta.CLASSES): the class rows are converted by position, so a model
# trained with another order would be imported with its classes swapped.
PUBLISHED_CLASSES = {"detr3d": ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle",
                                "bicycle", "pedestrian", "traffic_cone"),
                     "mutr3d": ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")}
DETR3D_NUM_CLASSES = 10
# Our box code row r = sign * their row. DETR3D's [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy] with mmdet3d's
# yaw_mm -> ours [cx, cy, cz, log w, log l, log h, sin, cos, vx, vy] with the nuScenes yaw -yaw_mm - pi/2 in the
# same LiDAR frame: sin(-a - pi/2) = -cos a, cos(-a - pi/2) = -sin a.
DETR3D_BOX_ROWS = ((0, 1.0), (1, 1.0), (4, 1.0), (2, 1.0), (3, 1.0), (5, 1.0), (7, -1.0), (6, -1.0), (8, 1.0),
                   (9, 1.0))
MUTR3D_DIRECTION_ROWS = ((1, -1.0), (0, -1.0))  # (sin, cos) of yaw_mm -> of the nuScenes yaw, as above
# ResNet depth from the number of blocks of its third stage (bottleneck layouts only: the published ones).
DEPTH_OF_LAYER3 = {blocks[2]: depth for depth, (kind, blocks) in RESNET_LAYOUTS.items() if kind == "bottleneck"}


class Rule(NamedTuple):
    """One published tensor: its key and shape, our keys it fills and how (`how` names a conversion for the
    report; empty for a plain copy)."""

    source: str
    shape: tuple[int, ...]
    targets: tuple[str, ...]
    convert: Callable[[torch.Tensor], tuple[torch.Tensor, ...]]
    how: str = ""
    dtype: torch.dtype = torch.float32  # ours, which the published tensor must have (read_mmcv_checkpoint casts)


@dataclasses.dataclass(frozen=True)
class ImportReport:
    kind: str
    copied: int  # published keys copied as they are
    converted: dict[str, int]  # conversion -> published keys converted that way
    dropped: dict[str, int]  # DROPPED entry -> published keys dropped under it
    initialised: dict[str, int]  # OWN_PREFIXES entry -> our keys that keep their initial value
    config_changes: dict[str, tuple]  # field -> (preset's value, imported value)
    config: ModelConfig

    @property
    def consumed(self) -> int:
        return self.copied + sum(self.converted.values())

    def to_dict(self) -> dict:
        """Plain values for a checkpoint's meta."""
        return {"kind": self.kind, "consumed": self.consumed, "copied": self.copied, "converted": dict(self.converted),
                "dropped": dict(self.dropped), "initialised": dict(self.initialised),
                "config_changes": {k: [_plain(a), _plain(b)] for k, (a, b) in self.config_changes.items()}}

    def lines(self) -> list[str]:
        total = sum(self.converted.values())
        out = [f"{LABEL[self.kind]} checkpoint -> config {self.config.name}: {self.consumed} keys consumed "
               + f"({self.copied} copied, {total} converted)"]
        out += [f"  converted {n}: {how}" for how, n in self.converted.items()]
        out.append("dropped (not used by inference): " + (", ".join(f"{k}{'*' if k.endswith('.') else ''} ({n})"
                                                                   for k, n in self.dropped.items()) or "none"))
        out.append("not in the checkpoint, as initialised: " + ", ".join(
            f"{k}* ({n})" for k, n in self.initialised.items()) + " (LMM and track embedding exact identities)")
        if self.config_changes:
            out.append("config differs from the preset: " + ", ".join(
                f"{k} {_plain(a)} -> {_plain(b)}" for k, (a, b) in self.config_changes.items()))
        else:
            out.append(f"config: the preset {self.config.name} as it is")
        return out


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def _dropped_entry(kind: str, key: str) -> str | None:
    for entry in DROPPED[kind]:
        if key == entry or (entry.endswith(".") and key.startswith(entry)):
            return entry
    return None


# ---- the configuration, from the tensors -------------------------------------------------------------------------

class _Keys:
    """The published state_dict, with errors naming the file and the key."""

    def __init__(self, state: dict, source: str):
        self.state, self.source = state, source

    def fail(self, key: str, problem: str) -> InputError:
        return InputError(self.source, f"state_dict.{key_field(key)}", problem)

    def shape(self, key: str, ndim: int) -> tuple[int, ...]:
        if key not in self.state:
            raise self.fail(key, "missing")
        shape = tuple(self.state[key].shape)
        if len(shape) != ndim:
            raise self.fail(key, f"expected {ndim} dimensions, got shape {list(shape)}")
        return shape

    def count(self, prefix: str, first_key: str) -> int:
        """n for the indices 0..n-1 of the keys `prefix<i>.`; a gap is its first missing key (`first_key` with i)."""
        rx = re.compile(re.escape(prefix) + r"(\d+)\.")
        found = {int(m[1]) for m in map(rx.match, self.state) if m}
        for i in range(len(found) + 1):
            if i not in found:
                if i == len(found) and i > 0:
                    return i
                raise self.fail(first_key.format(i=i), "missing")
        raise AssertionError("unreachable")


def infer_config(kind: str, state: dict, image_size: tuple[int, int] | None = None,
                 source: str = "<state_dict>") -> ModelConfig:
    """The preset of `kind` with the sizes the tensors have: ResNet depth (blocks of layer3) and width, DCN stages,
    FPN levels and first stage, decoder layers, queries, channels, FFN width, cameras; image_size (W, H)."""
    keys = _Keys(state, source)
    base = PRESETS[PRESET_OF[kind]]
    qe = (HEAD if kind == "detr3d" else "") + "query_embedding.weight"
    num_queries, two_c = keys.shape(qe, 2)
    if two_c % 2:
        raise keys.fail(qe, f"expected [queries, 2 x channels] (position and content halves), got "
                            f"{[num_queries, two_c]}")
    layer = HEAD + "transformer.decoder.layers."
    num_layers = keys.count(layer, layer + "{i}.attentions.0.attn.in_proj_weight")
    ffn_dims = keys.shape(layer + "0.ffns.0.layers.0.0.weight", 2)[0]
    fpn_levels = keys.count("img_neck.fpn_convs.", "img_neck.fpn_convs.{i}.conv.weight")
    laterals = keys.count("img_neck.lateral_convs.", "img_neck.lateral_convs.{i}.conv.weight")
    if laterals > 4:
        raise keys.fail(f"img_neck.lateral_convs.{laterals - 1}.conv.weight", "more laterals than ResNet stages")
    aw = layer + "0.attentions.1.attention_weights.weight"
    rows = keys.shape(aw, 2)[0]
    if rows % fpn_levels:
        raise keys.fail(aw, f"{rows} rows is not cameras x {fpn_levels} FPN levels (one point per level)")
    blocks3 = keys.count("img_backbone.layer3.", "img_backbone.layer3.{i}.conv1.weight")
    if blocks3 not in DEPTH_OF_LAYER3:
        raise keys.fail(f"img_backbone.layer3.{blocks3 - 1}.conv1.weight", f"layer3 has {blocks3} blocks; expected "
                        + " or ".join(f"{b} (ResNet-{d})" for b, d in sorted(DEPTH_OF_LAYER3.items())))
    dcn = tuple(s for s in range(1, 5) if f"img_backbone.layer{s}.0.conv2.conv_offset.weight" in state)
    w, h = image_size if image_size is not None else (base.image_width, base.image_height)
    cfg = dataclasses.replace(base, backbone_depth=DEPTH_OF_LAYER3[blocks3],
                              backbone_width=keys.shape("img_backbone.conv1.weight", 4)[0],
                              dcn_stages=dcn, fpn_start_stage=5 - laterals, fpn_levels=fpn_levels,
                              embed_dims=two_c // 2, num_layers=num_layers, num_queries=num_queries,
                              ffn_dims=ffn_dims, num_cams=rows // fpn_levels, image_width=w, image_height=h)
    validate_config(cfg, source)
    return cfg


# ---- the rules: our state_dict -> the published keys that fill it ------------------------------------------------

def _copy(t: torch.Tensor) -> tuple[torch.Tensor]:
    return (t,)


def _signed_rows(rows: tuple[tuple[int, float], ...]) -> Callable[[torch.Tensor], tuple[torch.Tensor]]:
    index = torch.tensor([r for r, _ in rows])
    sign = torch.tensor([s for _, s in rows], dtype=torch.float32)

    def convert(t: torch.Tensor) -> tuple[torch.Tensor]:
        picked = t.index_select(0, index)  # [R, ...] rows in our order
        return (picked * sign.view(-1, *([1] * (t.dim() - 1))),)  # a sign flip is exact in float32

    return convert


def _split3(t: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """nn.MultiheadAttention's packed in_proj [3C, C] / [3C] -> q, k, v (rows in that order)."""
    return tuple(x.clone() for x in t.chunk(3, dim=0))


def _layer_rule(prefix: str, rest: str, ours: str, shape: tuple[int, ...]) -> Rule | None:
    """A decoder layer's key (rest, ours without `decoder.layers.<l>.`) -> its rule; None for k/v (in q's)."""
    m = re.fullmatch(r"self_attn\.([qkv])_proj\.(weight|bias)", rest)
    if m:
        if m[1] != "q":
            return None
        stem = ours[:-len(rest)] + "self_attn."
        return Rule(f"{prefix}attentions.0.attn.in_proj_{m[2]}", (3 * shape[0],) + shape[1:],
                    tuple(f"{stem}{p}_proj.{m[2]}" for p in "qkv"), _split3,
                    "self-attention in_proj split into q_proj, k_proj, v_proj (rows q; k; v)")
    for pattern, template in ((r"self_attn\.out_proj\.(.+)", "attentions.0.attn.out_proj.{}"),
                              (r"cross_attn\.(attention_weights|output_proj)\.(.+)", "attentions.1.{}.{}"),
                              (r"cross_attn\.position_encoder\.mlp\.(\d+)\.(.+)",
                               "attentions.1.position_encoder.{}.{}"),
                              (r"ffn\.0\.(.+)", "ffns.0.layers.0.0.{}"), (r"ffn\.3\.(.+)", "ffns.0.layers.1.{}")):
        m = re.fullmatch(pattern, rest)
        if m:
            return Rule(prefix + template.format(*m.groups()), shape, (ours,), _copy)
    m = re.fullmatch(r"norm([123])\.(.+)", rest)
    if m:
        return Rule(f"{prefix}norms.{int(m[1]) - 1}.{m[2]}", shape, (ours,), _copy)
    raise AssertionError(f"no published key for our {ours}")


def _head_rule(kind: str, layer: int, branch: str, rest: str, ours: str, shape: tuple[int, ...],
               final: bool) -> Rule:
    source = f"{HEAD}{branch}_branches.{layer}.{rest}"
    if final and kind == "detr3d" and branch == "cls":
        return Rule(source, (DETR3D_NUM_CLASSES,) + shape[1:], (ours,),
                    _signed_rows(tuple((r, 1.0) for r in DETR3D_TRACKING_ROWS)),
                    "10 classes -> the 7 tracking classes (rows 0, 1, 3, 4, 6, 7, 8)")
    if final and kind == "detr3d" and branch == "reg":
        return Rule(source, shape, (ours,), _signed_rows(DETR3D_BOX_ROWS),
                    "box code rows [cx, cy, log w, log l, cz, log h, sin, cos, vx, vy] (mmdet3d yaw) -> "
                    "[cx, cy, cz, log w, log l, log h, -cos, -sin, vx, vy] (nuScenes yaw)")
    if final and branch == "direction":
        return Rule(source, shape, (ours,), _signed_rows(MUTR3D_DIRECTION_ROWS),
                    "direction rows [sin, cos] (mmdet3d yaw) -> [-cos, -sin] (nuScenes yaw)")
    return Rule(source, shape, (ours,), _copy)


def _rule(kind: str, ours: str, shape: tuple[int, ...], num_fpn_outs: int, final: dict[str, str]) -> Rule | None:
    """Our key -> the rule that fills it; None for keys filled by another key's rule or our own (OWN_PREFIXES)."""
    if ours.startswith(OWN_PREFIXES):
        return None
    top = HEAD if kind == "detr3d" else ""
    m = re.fullmatch(r"backbone\.stages\.(\d+)\.(.+)", ours)
    if m:
        return Rule(f"img_backbone.layer{int(m[1]) + 1}.{m[2]}", shape, (ours,), _copy)
    if ours.startswith("backbone."):
        return Rule("img_backbone." + ours.removeprefix("backbone."), shape, (ours,), _copy)
    m = re.fullmatch(r"fpn\.(lateral_convs|fpn_convs|extra_convs)\.(\d+)\.(.+)", ours)
    if m:
        group, index = (m[1], int(m[2])) if m[1] != "extra_convs" else ("fpn_convs", num_fpn_outs + int(m[2]))
        rest = m[3] if kind == "mutr3d" else "conv." + m[3]  # DETR3D's ConvModule vs our plain conv
        return Rule(f"img_neck.{group}.{index}.{rest}", shape, (ours,), _copy)
    m = re.fullmatch(r"decoder\.layers\.(\d+)\.(.+)", ours)
    if m:
        return _layer_rule(f"{HEAD}transformer.decoder.layers.{m[1]}.", m[2], ours, shape)
    m = re.fullmatch(r"decoder\.heads\.(\d+)\.(cls|reg|direction|velo)_branch\.(\d+)\.(.+)", ours)
    if m:
        return _head_rule(kind, int(m[1]), m[2], f"{m[3]}.{m[4]}", ours, shape, m[3] == final[m[2]])
    if ours.startswith("queries.query_embedding."):
        return Rule(top + ours.removeprefix("queries."), shape, (ours,), _copy)
    if ours.startswith("queries.reference_points."):
        where = f"{HEAD}transformer." if kind == "detr3d" else ""
        return Rule(where + ours.removeprefix("queries."), shape, (ours,), _copy)
    if kind == "mutr3d" and ours.startswith("decoder.feature_embedding."):
        return Rule(HEAD + ours.removeprefix("decoder.feature_embedding."), shape, (ours,), _copy)
    if kind == "mutr3d" and ours.startswith("decoder.bbox_size_fc."):
        return Rule(ours.removeprefix("decoder."), shape, (ours,), _copy)
    raise AssertionError(f"no published key for our {ours}")


def import_rules(kind: str, cfg: ModelConfig) -> list[Rule]:
    """Every published key the config's model reads, in our state_dict's order (built on the meta device)."""
    with torch.device("meta"):
        model = build_model(cfg)
    heads = model.decoder.heads[0]
    final = {name: str(len(getattr(heads, f"{name}_branch")) - 1)
             for name in ("cls", "reg", "direction", "velo") if hasattr(heads, f"{name}_branch")}
    num_fpn_outs = len(model.fpn.fpn_convs)
    rules = []
    for key, t in model.state_dict().items():
        rule = _rule(kind, key, tuple(t.shape), num_fpn_outs, final)
        if rule is not None:
            rules.append(rule._replace(dtype=t.dtype))
    return rules


# ---- the import ------------------------------------------------------------------------------------------------

def _check_kind(kind: str, state: dict, source: str) -> None:
    """A file of the other kind is named as such, rather than by its first foreign key."""
    other = {"detr3d": ("reference_points.weight", "mutr3d"),
             "mutr3d": (HEAD + "transformer.reference_points.weight", "detr3d")}[kind]
    if other[0] in state:
        raise InputError(source, f"state_dict.{other[0]}", f"a {LABEL[other[1]]} key: this is a {LABEL[other[1]]} "
                                                           f"checkpoint, not {LABEL[kind]} (--from {other[1]})")


def _all_finite(t: torch.Tensor) -> bool:
    """A finite sum has no inf or NaN among its terms (either would propagate); only an overflowing one needs the
    element-wise test (20x slower)."""
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def _check_keys(kind: str, state: dict, rules: list[Rule], source: str) -> dict[str, int]:
    """Refuse the first unexpected key (file order), then the first missing one, then the first wrong shape or
    non-finite tensor (our order). -> the DROPPED entries met, with their counts."""
    keys = _Keys(state, source)
    wanted = {r.source for r in rules}
    dropped: dict[str, int] = {}
    for key in state:
        entry = _dropped_entry(kind, key)
        if entry is not None:
            dropped[entry] = dropped.get(entry, 0) + 1
        elif key not in wanted:
            raise keys.fail(key, f"unexpected key (not part of {LABEL[kind]}'s layout for the config its shapes "
                                 "give, nor one of the keys dropped on purpose)")
    for r in rules:
        if r.source not in state:
            raise keys.fail(r.source, "missing")
    for r in rules:
        t = state[r.source]
        if tuple(t.shape) != r.shape:
            raise keys.fail(r.source, f"expected shape {list(r.shape)}, got {list(t.shape)}")
        if t.dtype != r.dtype:
            raise keys.fail(r.source, f"expected dtype {r.dtype}, got {t.dtype}")
        if t.is_floating_point() and not _all_finite(t):
            raise keys.fail(r.source, "contains NaN or inf")
    return dropped


def import_published(kind: str, state_dict: dict[str, torch.Tensor], image_size: tuple[int, int] | None = None,
                     *, source: str = "<state_dict>") -> tuple[StarTrack, ModelConfig, ImportReport]:
    """kind "detr3d" or "mutr3d"; state_dict as read_mmcv_checkpoint gives it (float32, mmcv names); image_size
    (W, H) of the camera images (default the preset's 1600 x 900) -> (model in eval mode, its config, report).
    Bad input -> InputError naming `source` and the published key."""
    if kind not in PRESET_OF:
        raise InputError(source, "kind", f"expected one of {sorted(PRESET_OF)}, got {kind!r}")
    _check_kind(kind, state_dict, source)
    cfg = infer_config(kind, state_dict, image_size, source)
    rules = import_rules(kind, cfg)
    dropped = _check_keys(kind, state_dict, rules, source)
    # Seeded in a forked RNG: the keys no file has (OWN_PREFIXES) are the same on every import, and the caller's
    # RNG is left as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = build_model(cfg, source)
    weights = model.state_dict()
    converted: dict[str, int] = {}
    copied = 0
    for r in rules:
        src = state_dict[r.source]
        out = r.convert(src)
        for target, t in zip(r.targets, out, strict=True):
            assert t.shape == weights[target].shape and t.dtype == weights[target].dtype, target
            weights[target] = t
        if r.how:
            converted[r.how] = converted.get(r.how, 0) + 1
        else:
            copied += 1
    model.load_state_dict(weights, strict=True)
    initialised = {p: sum(k.startswith(p) for k in weights) for p in OWN_PREFIXES}
    base = PRESETS[PRESET_OF[kind]]
    changes = {f.name: (getattr(base, f.name), getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
               if getattr(base, f.name) != getattr(cfg, f.name)}
    report = ImportReport(kind=kind, copied=copied, converted=converted, dropped=dropped, initialised=initialised,
                          config_changes=changes, config=cfg)
    return model.eval(), cfg, report
