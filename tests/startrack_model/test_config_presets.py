"""Model configs survive the dict round trip, bad values are refused, and the paper preset is paper-sized."""

import dataclasses

import pytest

from runtime.core.errors import InputError
from runtime.tracking.model_config import PRESETS, ModelConfig
from startrack_model.builder import build_model, count_parameters, validate_config


@pytest.mark.parametrize("name", ["paper", "tiny"])
def test_dict_round_trip_is_identity(name):
    cfg = PRESETS[name]
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg
    assert ModelConfig.from_dict(d).to_dict() == d


def test_paper_preset_has_the_papers_parameter_count():
    model = build_model(PRESETS["paper"])
    n = count_parameters(model)
    assert abs(n - 62e6) / 62e6 < 0.10, n
    # ResNet-101 without its classifier, exactly torchvision's 44,549,160 minus the 2,049,000 of fc.
    assert count_parameters(model.backbone) == 42_500_160


def test_lmm_parameter_count_follows_the_formula():
    cfg = PRESETS["paper"]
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
