"""DETR3D's and MUTR3D's image backbone as published (notes/published_layouts.md 1.3, 1.4, 2.2, 3.1, 3.9):
caffe-style ResNet-101 with DCNv2 in stages 3-4, frozen BN and stages, the caffe BGR input with its padding, the
FPN's extra-conv ReLU and BN variant; and the tiny preset's shipped weights, untouched by all of it."""

import re
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from export.dcn_onnx import DCN_TRANSLATION
from runtime.tracking.model_config import preset
from startrack_model.backbone import (CAFFE_MEAN_BGR, IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, ImageNormalizer,
                                      ResNet, padded_size)
from startrack_model.builder import build_model
from startrack_model.dcn import ModulatedDeformConv2d
from startrack_model.fpn import FPN, ConvBN

from small_model_setup import randomize

ROOT = Path(__file__).resolve().parents[2]
ORT_IR_VERSION = 10  # opset 19 needs IR >= 9; onnxruntime 1.32 may refuse onnx's newer IR


def bn_keys(prefix: str, c: int) -> list[tuple[str, tuple[int, ...]]]:
    return [(f"{prefix}.{s}", (c,)) for s in ("weight", "bias", "running_mean", "running_var")] + \
        [(f"{prefix}.num_batches_tracked", ())]


def mmdet_resnet101_dcn_keys() -> list[tuple[str, tuple[int, ...]]]:
    """DETR3D's `img_backbone` keys and shapes in state_dict order, written from the spec's table (1.3)."""
    keys = [("img_backbone.conv1.weight", (64, 3, 7, 7))] + bn_keys("img_backbone.bn1", 64)
    inplanes = 64
    for i, (planes, blocks, dcn) in enumerate([(64, 3, False), (128, 4, False), (256, 23, True), (512, 3, True)]):
        for j in range(blocks):
            p = f"img_backbone.layer{i + 1}.{j}"
            keys += [(f"{p}.conv1.weight", (planes, inplanes, 1, 1))] + bn_keys(f"{p}.bn1", planes)
            keys += [(f"{p}.conv2.weight", (planes, planes, 3, 3))]
            if dcn:
                keys += [(f"{p}.conv2.conv_offset.weight", (27, planes, 3, 3)), (f"{p}.conv2.conv_offset.bias", (27,))]
            keys += bn_keys(f"{p}.bn2", planes)
            keys += [(f"{p}.conv3.weight", (4 * planes, planes, 1, 1))] + bn_keys(f"{p}.bn3", 4 * planes)
            if j == 0:
                keys += [(f"{p}.downsample.0.weight", (4 * planes, inplanes, 1, 1))]
                keys += bn_keys(f"{p}.downsample.1", 4 * planes)
            inplanes = 4 * planes
    return keys


def ours_from_mmdet_backbone(key: str) -> str:
    """The importer's rename: img_backbone.layer{i+1}.{j}. -> stages.{i}.{j}., the stem without its prefix."""
    key = re.sub(r"^img_backbone\.layer(\d)\.", lambda m: f"stages.{int(m[1]) - 1}.", key)
    return key.removeprefix("img_backbone.")


def shapes(module: nn.Module) -> list[tuple[str, tuple[int, ...]]]:
    return [(k, tuple(v.shape)) for k, v in module.state_dict().items()]


# ---- ResNet: caffe style, DCN stages -------------------------------------------------------------------------

def test_caffe_style_moves_the_stride_to_conv1_with_the_same_keys():
    torch.manual_seed(0)
    caffe = ResNet(depth=50, base_width=8, style="caffe").eval()
    pytorch = ResNet(depth=50, base_width=8).eval()
    for i in (1, 2, 3):
        assert caffe.stages[i][0].conv1.stride == (2, 2) and caffe.stages[i][0].conv2.stride == (1, 1)
        assert pytorch.stages[i][0].conv1.stride == (1, 1) and pytorch.stages[i][0].conv2.stride == (2, 2)
        assert caffe.stages[i][0].downsample[0].stride == pytorch.stages[i][0].downsample[0].stride == (2, 2)
    assert caffe.stages[0][0].conv1.stride == caffe.stages[0][0].conv2.stride == (1, 1)
    assert shapes(caffe) == shapes(pytorch)
    randomize(caffe)
    pytorch.load_state_dict(caffe.state_dict(), strict=True)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        outs_caffe, outs_pytorch = caffe(x), pytorch(x)
    want = [(1, 32, 16, 24), (1, 64, 8, 12), (1, 128, 4, 6), (1, 256, 2, 3)]
    assert [tuple(o.shape) for o in outs_caffe] == [tuple(o.shape) for o in outs_pytorch] == want
    assert torch.equal(outs_caffe[0], outs_pytorch[0])  # stage 1 has stride 1 in both styles
    assert not torch.allclose(outs_caffe[1], outs_pytorch[1], atol=1e-3)  # the same weights sample elsewhere


def test_dcn_sits_exactly_in_stage_3_and_4_conv2_and_starts_at_zero_offsets():
    net = ResNet(depth=50, base_width=8, style="caffe", dcn_stages=(3, 4))
    dcn = [name for name, m in net.named_modules() if isinstance(m, ModulatedDeformConv2d)]
    assert dcn == [f"stages.2.{j}.conv2" for j in range(6)] + [f"stages.3.{j}.conv2" for j in range(3)]
    assert all(not isinstance(net.stages[i][j].conv2, ModulatedDeformConv2d)
               for i in (0, 1) for j in range(len(net.stages[i])))
    offsets = [p for name, p in net.named_parameters() if "conv_offset" in name]
    assert len(offsets) == 18 and all(not p.any() for p in offsets)
    assert all(net.get_submodule(name).bias is None for name in dcn)


def test_dcn_at_zero_offsets_is_the_plain_conv_at_half_weight():
    # mmcv's mask is sigmoid(conv_offset) = 1/2 at zero offsets: the DCN net is the plain net with conv2 halved
    # (exact in floating point). Both styles, so the strided DCN (pytorch style) is covered too.
    for style in ("caffe", "pytorch"):
        torch.manual_seed(0)
        deform = ResNet(depth=50, base_width=8, style=style, dcn_stages=(3, 4)).eval()
        randomize(deform)
        with torch.no_grad():
            for name, p in deform.named_parameters():
                if "conv_offset" in name:
                    p.zero_()
        plain = ResNet(depth=50, base_width=8, style=style).eval()
        state = {k: v for k, v in deform.state_dict().items() if "conv_offset" not in k}
        for name in (n for n, m in deform.named_modules() if isinstance(m, ModulatedDeformConv2d)):
            state[f"{name}.weight"] = state[f"{name}.weight"] * 0.5
        plain.load_state_dict(state, strict=True)
        x = torch.randn(1, 3, 64, 64)
        with torch.no_grad():
            got, want = deform(x), plain(x)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])  # no DCN before stage 3
        for g, w in zip(got[2:], want[2:]):
            assert w.abs().max() > 0.1
            assert (g - w).abs().max() <= 1e-6 * w.abs().max()  # measured <= 4.7e-7 (3 seeds)


def test_resnet101_caffe_dcn_has_detr3ds_676_keys_one_to_one():
    torch.manual_seed(0)
    net = ResNet(depth=101, base_width=64, style="caffe", dcn_stages=(3, 4), frozen_bn=True, frozen_stages=1)
    spec = mmdet_resnet101_dcn_keys()
    assert len(spec) == 676
    assert shapes(net) == [(ours_from_mmdet_backbone(k), s) for k, s in spec]  # names, shapes and order
    params = dict(net.named_parameters())
    assert sum(p.numel() for p in params.values()) == 44_304_894
    assert sum(p.numel() for k, p in params.items() if "conv_offset" in k) == 1_804_734
    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(bns) == 104
    assert sum(m.running_mean.numel() + m.running_var.numel() for m in bns) == 105_344
    assert net.out_channels == [256, 512, 1024, 2048]


# ---- ResNet: frozen BN and frozen stages ---------------------------------------------------------------------

def test_frozen_bn_stays_in_eval_without_gradients_and_keeps_its_keys():
    net = ResNet(depth=50, base_width=8, frozen_bn=True).train()
    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(bns) == 1 + 3 * (3 + 4 + 6 + 3) + 4  # the stem, 3 per block, 4 downsamples
    assert all(not m.training for m in bns) and net.stages[0][0].conv1.training
    assert all(not p.requires_grad for m in bns for p in m.parameters())
    assert all(p.requires_grad for name, p in net.named_parameters() if ".conv" in name or name == "conv1.weight")
    assert list(net.state_dict()) == list(ResNet(depth=50, base_width=8).state_dict())
    stats = {k: v.clone() for k, v in net.state_dict().items() if "running" in k or "num_batches" in k}
    sum(o.sum() for o in net(torch.randn(2, 3, 32, 32) + 5.0)).backward()
    assert all(torch.equal(net.state_dict()[k], v) for k, v in stats.items())
    assert net.conv1.weight.grad is not None and net.bn1.weight.grad is None


def test_frozen_stages_1_freezes_the_stem_and_stage_1_only():
    net = ResNet(depth=50, base_width=8, frozen_stages=1).train()
    assert not any(p.requires_grad for p in [*net.conv1.parameters(), *net.bn1.parameters()])
    assert not any(p.requires_grad for p in net.stages[0].parameters())
    assert all(p.requires_grad for stage in net.stages[1:] for p in stage.parameters())
    assert not net.bn1.training and not any(m.training for m in net.stages[0].modules())
    assert all(m.training for m in net.stages[1].modules())
    before = net.state_dict()["stages.0.0.bn1.running_mean"].clone()
    net(torch.randn(2, 3, 32, 32) + 5.0)
    assert torch.equal(net.stages[0][0].bn1.running_mean, before)  # frozen stages keep their statistics
    assert net.stages[1][0].bn1.num_batches_tracked.item() == 1
    stem_only = ResNet(depth=50, base_width=8, frozen_stages=0).train()
    assert not stem_only.conv1.weight.requires_grad and not stem_only.bn1.training
    assert all(p.requires_grad for p in stem_only.stages.parameters())


def test_basic_blocks_refuse_dcn():
    with pytest.raises(AssertionError):
        ResNet(depth=18, base_width=8, dcn_stages=(3,))


# ---- input normalisation and padding -------------------------------------------------------------------------

def test_caffe_bgr_flips_to_bgr_and_subtracts_the_caffe_mean_without_scaling():
    img = np.array([[[255, 0, 0], [0, 255, 0]],
                    [[0, 0, 255], [10, 20, 30]]], dtype=np.uint8)[None]  # [1, 2, 2, 3] RGB
    out = ImageNormalizer(mode="caffe_bgr")(torch.from_numpy(img))
    b, g, r = (np.float32(m) for m in (103.530, 116.280, 123.675))  # float32 arithmetic, as the graph's
    want = np.array([[[0 - b, 0 - b], [255 - b, 30 - b]],  # channel 0 is the input's blue
                     [[0 - g, 255 - g], [0 - g, 20 - g]],
                     [[255 - r, 0 - r], [0 - r, 10 - r]]], dtype=np.float32)[None]
    assert out.dtype == torch.float32 and out.shape == (1, 3, 2, 2)
    assert np.array_equal(out.numpy(), want)
    assert out[0, 2, 0, 0].item() == pytest.approx(131.325) and out[0, 0, 0, 0].item() == pytest.approx(-103.53)
    assert CAFFE_MEAN_BGR == tuple(reversed(IMAGENET_MEAN_RGB))


def test_padded_size_rounds_each_side_up():
    assert padded_size(450, 800, 32) == (480, 800)
    assert padded_size(900, 1600, 32) == (928, 1600)
    assert padded_size(928, 1600, 32) == (928, 1600)
    assert padded_size(450, 801, 1) == (450, 801)


def test_padding_adds_zeros_bottom_and_right_after_normalisation():
    gen = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, 450, 800, 3), dtype=torch.uint8, generator=gen)
    plain = ImageNormalizer(mode="caffe_bgr")(img)
    padded = ImageNormalizer(mode="caffe_bgr", pad_divisor=32)(img)
    assert plain.shape == (2, 3, 450, 800) and padded.shape == (2, 3, 480, 800)
    assert torch.equal(padded[:, :, :450], plain) and not padded[:, :, 450:].any()
    odd = ImageNormalizer(mode="caffe_bgr", pad_divisor=32)(torch.zeros(1, 900, 1590, 3, dtype=torch.uint8))
    assert odd.shape == (1, 3, 928, 1600)
    assert not odd[:, :, 900:].any() and not odd[:, :, :, 1590:].any()
    assert torch.equal(odd[0, :, 899, 1589], -torch.tensor(CAFFE_MEAN_BGR))  # the last real pixel, not padding


def test_imagenet_mode_is_the_default_and_unpadded():
    img = torch.randint(0, 256, (1, 33, 47, 3), dtype=torch.uint8)
    out = ImageNormalizer()(img)
    assert out.shape == (1, 3, 33, 47)
    mean = torch.tensor(IMAGENET_MEAN_RGB).view(1, 3, 1, 1)
    inv_std = 1.0 / torch.tensor(IMAGENET_STD_RGB).view(1, 3, 1, 1)
    assert torch.equal(out, (img.float().permute(0, 3, 1, 2) - mean) * inv_std)


# ---- FPN ----------------------------------------------------------------------------------------------------

def _identity_fpn(num_outs: int) -> FPN:
    """One channel; every conv passes its input through (the extra convs subsample by 2)."""
    fpn = FPN(in_channels=[1], out_channels=1, num_outs=num_outs)
    with torch.no_grad():
        for conv in [*fpn.lateral_convs, *fpn.fpn_convs, *fpn.extra_convs]:
            conv.weight.zero_()
            conv.weight[0, 0, conv.weight.shape[2] // 2, conv.weight.shape[3] // 2] = 1.0
            conv.bias.zero_()
    return fpn


def test_first_extra_conv_reads_the_last_output_without_relu_and_later_ones_with_it():
    x = (torch.arange(64, dtype=torch.float32).view(1, 1, 8, 8) - 40.0) / 4.0  # mostly negative
    with torch.no_grad():
        outs = _identity_fpn(num_outs=4)([x])
    assert [tuple(o.shape[2:]) for o in outs] == [(8, 8), (4, 4), (2, 2), (1, 1)]
    assert torch.equal(outs[0], x)
    assert torch.equal(outs[1], x[..., ::2, ::2]) and (outs[1] < 0).sum() == 12  # negatives pass: no ReLU
    assert torch.equal(outs[2], F.relu(x[..., ::4, ::4]))  # ReLU before the second extra conv
    assert torch.equal(outs[3], F.relu(x[..., ::8, ::8]))
    # The tiny preset has no extra conv, so this fix leaves it as it was (checked in the tiny test below).


def test_fpn_keys_map_to_detr3d_and_mutr3d_necks():
    c_in, c = [32, 64, 128], 16
    detr3d = FPN(in_channels=c_in, out_channels=c, num_outs=4)
    mutr3d = FPN(in_channels=c_in, out_channels=c, num_outs=4, norm="bn")

    def conv(p, ci, k):
        return [(f"{p}.conv.weight", (c, ci, k, k))]

    spec_plain, spec_bn = [], []
    for i, ci in enumerate(c_in):
        spec_plain += conv(f"lateral_convs.{i}", ci, 1) + [(f"lateral_convs.{i}.conv.bias", (c,))]
        spec_bn += conv(f"lateral_convs.{i}", ci, 1) + bn_keys(f"lateral_convs.{i}.bn", c)
    for i in range(4):
        spec_plain += conv(f"fpn_convs.{i}", c, 3) + [(f"fpn_convs.{i}.conv.bias", (c,))]
        spec_bn += conv(f"fpn_convs.{i}", c, 3) + bn_keys(f"fpn_convs.{i}.bn", c)
    assert len(spec_plain) == 14 and len(spec_bn) == 42

    def ours(key: str, norm: bool) -> str:  # mmdet's fpn_convs.{levels} is our extra_convs.0
        key = key.replace("fpn_convs.3.", "extra_convs.0.")
        return key if norm else key.replace(".conv.", ".")

    assert shapes(detr3d) == [(ours(k, False), s) for k, s in spec_plain]
    assert shapes(mutr3d) == [(ours(k, True), s) for k, s in spec_bn]
    assert isinstance(mutr3d.extra_convs[0], ConvBN) and mutr3d.extra_convs[0].conv.stride == (2, 2)
    assert all(type(m) is nn.Conv2d for m in [*detr3d.lateral_convs, *detr3d.fpn_convs, *detr3d.extra_convs])


def test_conv_bn_is_conv_then_batchnorm_with_no_activation():
    block = ConvBN(in_channels=1, out_channels=1, kernel_size=1).eval()
    with torch.no_grad():
        block.conv.weight.fill_(2.0)
        block.bn.running_mean.fill_(1.0)
        block.bn.running_var.fill_(4.0 - block.bn.eps)
        block.bn.weight.fill_(3.0)
        block.bn.bias.fill_(-1.0)
        x = torch.tensor([-2.0, 0.0, 0.5, 4.0]).view(1, 1, 1, 4)
        got = block(x).flatten()
    want = (2.0 * x.flatten() - 1.0) / 2.0 * 3.0 - 1.0  # [-8.5, -2.5, -1, 9.5]: negatives stay
    assert torch.allclose(got, want, atol=1e-6) and (got < 0).sum() == 3


# ---- the tiny preset, bit for bit ----------------------------------------------------------------------------

def reference_tiny_features(state: dict, images: torch.Tensor) -> list[torch.Tensor]:
    """The tiny preset's input stage, ResNet-18 (torchvision style) and FPN written out in torch.functional from
    the checkpoint: the behaviour every default keyword must keep."""
    def bn(x, p):
        return F.batch_norm(x, state[f"{p}.running_mean"], state[f"{p}.running_var"], state[f"{p}.weight"],
                            state[f"{p}.bias"], False, 0.1, 1e-5)

    mean = torch.tensor(IMAGENET_MEAN_RGB, dtype=torch.float32).view(1, 3, 1, 1)
    inv_std = 1.0 / torch.tensor(IMAGENET_STD_RGB, dtype=torch.float32).view(1, 3, 1, 1)
    x = (images.to(torch.float32).permute(0, 3, 1, 2) - mean) * inv_std  # [V, 3, H, W]
    x = F.max_pool2d(F.relu(bn(F.conv2d(x, state["backbone.conv1.weight"], stride=2, padding=3), "backbone.bn1")),
                     3, 2, 1)
    stage_outs = []
    for i in range(4):  # 4 stages: the FPN reads stages 2-4
        for j in range(2):
            p = f"backbone.stages.{i}.{j}"
            stride = 2 if (i > 0 and j == 0) else 1
            identity = x
            if f"{p}.downsample.0.weight" in state:
                identity = bn(F.conv2d(x, state[f"{p}.downsample.0.weight"], stride=stride), f"{p}.downsample.1")
            y = F.relu(bn(F.conv2d(x, state[f"{p}.conv1.weight"], stride=stride, padding=1), f"{p}.bn1"))
            y = bn(F.conv2d(y, state[f"{p}.conv2.weight"], padding=1), f"{p}.bn2")
            x = F.relu(y + identity)
        stage_outs.append(x)
    laterals = [F.conv2d(s, state[f"fpn.lateral_convs.{k}.weight"], state[f"fpn.lateral_convs.{k}.bias"])
                for k, s in enumerate(stage_outs[1:])]
    for k in (2, 1):
        laterals[k - 1] = laterals[k - 1] + F.interpolate(laterals[k], size=laterals[k - 1].shape[-2:],
                                                          mode="nearest")
    return [F.conv2d(lat, state[f"fpn.fpn_convs.{k}.weight"], state[f"fpn.fpn_convs.{k}.bias"], padding=1)
            for k, lat in enumerate(laterals)]


def test_tiny_checkpoint_loads_strictly_and_its_features_are_bit_identical():
    state = torch.load(ROOT / "artifacts" / "tiny.pt", weights_only=True, map_location="cpu")["model"]
    cfg = preset("tiny")
    model = build_model(cfg).eval()
    model.load_state_dict(state, strict=True)
    assert len(model.fpn.extra_convs) == 0  # FPN from stage 2, 3 levels: the extra-conv ReLU fix cannot reach it
    ours = [k for k in model.state_dict() if k.startswith(("backbone.", "fpn."))]
    assert ours == [k for k in state if k.startswith(("backbone.", "fpn."))] and len(ours) == 132
    gen = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (cfg.num_cams, cfg.image_height, cfg.image_width, 3), dtype=torch.uint8,
                           generator=gen)
    with torch.no_grad():
        got = model.extract_features(images)
        want = reference_tiny_features(state, images)
    assert [tuple(f.shape) for f in got] == [(6, 128, 24, 44), (6, 128, 12, 22), (6, 128, 6, 11)]
    assert all(torch.equal(g, w) for g, w in zip(got, want))
    # Fingerprint of the shipped weights' features (float64 sums of |f|), measured when they shipped, by code that
    # gave the model shipped before them the fingerprint of the code before the published-backbone options.
    abs_sums = [f.double().abs().sum().item() for f in got]
    assert np.allclose(abs_sums, [1242613.784262952, 285179.4873307139, 69066.56504732545], rtol=1e-5, atol=0)


# ---- export --------------------------------------------------------------------------------------------------

class CaffeInput(nn.Module):
    """uint8 RGB -> caffe BGR padded to 32 -> the first two stages of a caffe ResNet-50 layout, DCN in stage 2."""

    def __init__(self):
        super().__init__()
        self.normalizer = ImageNormalizer(mode="caffe_bgr", pad_divisor=32)
        self.backbone = ResNet(depth=50, base_width=8, num_stages=2, style="caffe", dcn_stages=(2,), frozen_bn=True)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """images uint8 [V, H, W, 3] -> stages 1-2 [V, 32 / 64, H_pad / 4 / 8, W_pad / 4 / 8]."""
        return tuple(self.backbone(self.normalizer(images)))


def test_caffe_input_and_dcn_stage_export_to_onnx_and_match_onnxruntime(tmp_path):
    torch.manual_seed(0)
    model = CaffeInput().eval()
    randomize(model, std=0.05)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):  # caffe-scale inputs (+-128): keep the activations O(1)
                m.running_var.fill_(1e3)
            if isinstance(m, ModulatedDeformConv2d):  # offsets of a few pixels, so the DCN really deforms
                m.conv_offset.weight.normal_(0, 0.2)
                m.conv_offset.bias.normal_(0, 1.0)
    images = torch.randint(0, 256, (2, 50, 70, 3), dtype=torch.uint8)
    path = tmp_path / "caffe_backbone.onnx"
    torch.onnx.export(model, (images,), str(path), dynamo=True, opset_version=19, external_data=False,
                      custom_translation_table=DCN_TRANSLATION, verbose=False, optimize=False)  # 2 s less
    proto = onnx.load(str(path))
    proto.ir_version = min(proto.ir_version, ORT_IR_VERSION)
    assert [n.op_type for n in proto.graph.node].count("DeformConv") == 4
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(proto.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    got = sess.run(None, {proto.graph.input[0].name: images.numpy()})
    with torch.no_grad():
        want = [o.numpy() for o in model(images)]
    assert [g.shape for g in got] == [w.shape for w in want] == [(2, 32, 16, 24), (2, 64, 8, 12)]
    for g, w in zip(got, want):
        assert np.abs(w).max() > 0.1
        assert np.abs(g - w).max() <= 1e-4 * np.abs(w).max()  # measured <= 3.1e-7, offsets up to 2 pixels
