"""Model configs survive the dict round trip, bad values are refused, and the published presets have the published
models' parameters (DETR3D and MUTR3D as in their checkpoints, plus our LMM, track embedding and track position
encoder)."""

import dataclasses

import pytest

from runtime.core.errors import InputError
from runtime.tracking.model_config import PRESETS, PUBLISHED_FIELDS, ModelConfig, preset
from startrack_model.builder import build_model, count_parameters, validate_config


@pytest.mark.parametrize("name", ["tiny", "detr3d_r101", "mutr3d_r101"])
def test_dict_round_trip_is_identity(name):
    cfg = PRESETS[name]
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg
    assert ModelConfig.from_dict(d).to_dict() == d


# Parameter elements of the published state_dicts (docs: the key generator of the published layouts): DETR3D's
# 53,665,555 less its code_weights (10) and the 3 x 257 x 6 of the detection classes that are not tracked;
# MUTR3D's detector part (backbone, neck, head, reference_points, bbox_size_fc, query_embedding).
PUBLISHED = {"detr3d_r101": 53_665_555 - 10 - 3 * 257 * 6, "mutr3d_r101": 54_937_850}


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_a_published_preset_has_the_published_parameter_count(name):
    model = build_model(PRESETS[name])
    ours = {"lmm", "track_embedding", "queries.track_position_encoder"}
    published = sum(p.numel() for k, p in model.named_parameters() if not any(k.startswith(o + ".") for o in ours))
    assert published == PUBLISHED[name]
    # ResNet-101 with DCNv2 in stages 3 and 4: torchvision's 42,500,160 without fc, plus 26 offset convs
    assert count_parameters(model.backbone) == 42_500_160 + 1_804_734


def test_the_old_paper_preset_is_refused_naming_the_presets():
    with pytest.raises(InputError) as e:
        preset("paper")
    assert (e.value.field, e.value.problem) == (
        "config", "unknown preset 'paper', expected one of ['detr3d_r101', 'mutr3d_r101', 'tiny']")


def test_lmm_parameter_count_follows_the_formula():
    cfg = PRESETS["detr3d_r101"]
    c, h, d = cfg.embed_dims, cfg.lmm_heads, cfg.lmm_head_dim
    tfnet = (9 * c + c) + (c * (h * d * d + c) + h * d * d + c)  # hidden width C
    projections = 2 * (c * c + c)
    assert count_parameters(build_model(cfg).lmm) == tfnet + projections


@pytest.mark.parametrize("field,value", [("backbone_depth", 20), ("fpn_start_stage", 5), ("fpn_levels", 0),
                                         ("image_width", 16), ("pc_range", (0, 0, 0, -1, 1, 1))])
def test_unbuildable_values_are_refused_naming_the_field(field, value):
    cfg = dataclasses.replace(PRESETS["tiny"], **{field: value})
    with pytest.raises(InputError) as e:
        validate_config(cfg, source="x.pt")
    assert e.value.file == "x.pt" and e.value.field == f"config.{field}"


@pytest.mark.parametrize("field,value", [("num_heads", 0), ("lmm_heads", 0), ("embed_dims", -128), ("name", 7),
                                         ("pc_range", [float("nan")] + [1.0] * 5), ("pc_range", ["571"] * 6),
                                         ("pc_range", [0, 0, 0, -1, 1, 1])])
def test_a_stored_config_is_refused_naming_the_field_before_anything_divides_by_it(field, value):
    d = dict(PRESETS["tiny"].to_dict(), **{field: value})
    with pytest.raises(InputError) as e:
        ModelConfig.from_dict(d, source="x.pt")
    assert e.value.file == "x.pt" and e.value.field == f"config.{field}", e.value


@pytest.mark.parametrize("field, value, problem", [
    ("resnet_style", "torch", "expected one of ['pytorch', 'caffe']"),
    ("frame", "camera", "expected one of ['ego', 'lidar']"),
    ("dcn_stages", [4, 3], "expected increasing stage numbers from 1 to 4"),
    ("dcn_stages", [5], "expected increasing stage numbers from 1 to 4"),
    ("frozen_stages", -2, "expected an integer from -1 to 4"),
    ("frozen_bn", 1, "expected true or false"),
    ("pad_divisor", 0, "expected a positive integer, got 0"),
])
def test_a_published_field_is_checked_naming_it(field, value, problem):
    d = dict(PRESETS["detr3d_r101"].to_dict(), **{field: value})
    with pytest.raises(InputError) as e:
        ModelConfig.from_dict(d, source="x.pt")
    assert (e.value.field, e.value.problem) == (f"config.{field}", problem)


def test_a_config_without_the_published_fields_reads_as_before():
    old = {k: v for k, v in PRESETS["tiny"].to_dict().items() if k not in PUBLISHED_FIELDS}
    assert ModelConfig.from_dict(old) == PRESETS["tiny"]
    assert PRESETS["tiny"].padded_size == (192, 352) and PRESETS["detr3d_r101"].padded_size == (928, 1600)


@pytest.mark.parametrize("change, field", [({"backbone_depth": 18}, "dcn_stages"),
                                           ({"box_head": "detr3d", "z_origin": "bottom"}, "z_origin")])
def test_published_combinations_that_cannot_be_built_are_refused(change, field):
    cfg = dataclasses.replace(PRESETS["mutr3d_r101"], **change)
    with pytest.raises(InputError) as e:
        validate_config(cfg, source="x.pt")
    assert e.value.field == f"config.{field}"
