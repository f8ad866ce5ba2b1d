"""ResNet layouts, the FPN's levels and strides, and the uint8 input normalisation."""

import dataclasses

import numpy as np
import pytest
import torch

from startrack_model.backbone import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, ImageNormalizer, ResNet
from startrack_model.builder import build_model, count_parameters

from small_model_setup import SMALL


def test_normalizer_keeps_rgb_order_and_moves_channels_first():
    img = np.zeros((2, 4, 5, 3), dtype=np.uint8)
    img[..., 0] = 255  # pure red
    out = ImageNormalizer()(torch.from_numpy(img))
    assert out.shape == (2, 3, 4, 5) and out.dtype == torch.float32
    expected = [(v - m) / s for v, m, s in zip((255, 0, 0), IMAGENET_MEAN_RGB, IMAGENET_STD_RGB)]
    for ch in range(3):
        assert torch.allclose(out[:, ch], torch.full((2, 4, 5), expected[ch]), atol=1e-6)


def test_resnet18_matches_torchvision_parameter_count():
    # torchvision resnet18: 11,689,512 parameters, 513,000 of them in fc.
    assert count_parameters(ResNet(depth=18, base_width=64)) == 11_176_512


@pytest.mark.parametrize("depth,expansion", [(18, 1), (50, 4)])
def test_stage_channels_and_strides(depth, expansion):
    net = ResNet(depth=depth, base_width=8).eval()
    outs = net(torch.zeros(1, 3, 64, 96))
    assert net.out_channels == [8 * expansion, 16 * expansion, 32 * expansion, 64 * expansion]
    assert [tuple(o.shape[1:]) for o in outs] == [(c, 64 // s, 96 // s)
                                                  for c, s in zip(net.out_channels, (4, 8, 16, 32))]


@pytest.mark.parametrize("start,levels,strides", [(2, 3, (8, 16, 32)), (2, 4, (8, 16, 32, 64)),
                                                  (2, 2, (8, 16)), (1, 5, (4, 8, 16, 32, 64))])
def test_fpn_levels_and_strides(start, levels, strides):
    cfg = dataclasses.replace(SMALL, fpn_start_stage=start, fpn_levels=levels, image_height=128, image_width=192)
    model = build_model(cfg).eval()
    with torch.no_grad():
        feats = model.extract_features(torch.zeros(cfg.num_cams, 128, 192, 3, dtype=torch.uint8))
    assert [tuple(f.shape) for f in feats] == [(cfg.num_cams, cfg.embed_dims, 128 // s, 192 // s) for s in strides]
    # Stages past the last one the FPN reads are not built at all.
    assert len(model.backbone.stages) == min(4, start + levels - 1)


def test_odd_sizes_line_up_in_the_top_down_path():
    cfg = dataclasses.replace(SMALL, fpn_levels=4, image_height=90, image_width=160)
    with torch.no_grad():
        feats = build_model(cfg).eval().extract_features(torch.zeros(2, 90, 160, 3, dtype=torch.uint8))
    assert [tuple(f.shape[2:]) for f in feats] == [(12, 20), (6, 10), (3, 5), (2, 3)]


def test_norm_eval_keeps_batchnorm_statistics_frozen_in_training():
    net = ResNet(depth=18, base_width=8, norm_eval=True).train()
    before = net.bn1.running_mean.clone()
    net(torch.randn(2, 3, 32, 32) + 5.0)
    assert not net.bn1.training and torch.equal(net.bn1.running_mean, before)
    free = ResNet(depth=18, base_width=8).train()
    free(torch.randn(2, 3, 32, 32) + 5.0)
    assert not torch.equal(free.bn1.running_mean, before)


def test_freeze_stages_stops_gradients_into_stem_and_first_stages():
    net = ResNet(depth=18, base_width=8)
    net.freeze_stages(1)
    assert not any(p.requires_grad for p in net.conv1.parameters())
    assert not any(p.requires_grad for p in net.stages[0].parameters())
    assert all(p.requires_grad for p in net.stages[1].parameters())
