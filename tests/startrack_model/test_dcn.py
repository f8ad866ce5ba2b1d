"""DCNv2: the eager kernel against a float64 loop reference (taps far outside, exactly on the borders, integer
and fractional), plain conv2d at zero offsets, gradcheck, and the export to one ONNX DeformConv that
onnxruntime and onnx's reference evaluator run to the same numbers."""

import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from onnx.reference import ReferenceEvaluator
from torch import nn

from export.dcn_onnx import DCN_TRANSLATION
from startrack_model.dcn import ModulatedDeformConv2d, deform_conv2d, deform_conv2d_op

# (stride, padding, dilation, groups, offset_groups) on x [2, 4, 7, 8], weight [4, 4 / groups, 3, 3]
CASES = [(1, 1, 1, 1, 1), (2, 1, 2, 2, 2), (1, 0, 1, 1, 4), (2, 1, 1, 4, 2)]
ORT_IR_VERSION = 10  # opset 19 needs IR >= 9; onnxruntime 1.32 may refuse onnx 1.23's IR 14
SAMPLING_OPS = {"GridSample", "Gather", "GatherElements", "GatherND", "ScatterND", "Floor"}


def _bilinear(img: np.ndarray, y: float, x: float) -> float:
    """mmcv's dmcn_im2col_bilinear, guarded by its (-1, H) x (-1, W) test."""
    h, w = img.shape
    if not (-1 < y < h and -1 < x < w):
        return 0.0
    y0, x0 = math.floor(y), math.floor(x)
    total = 0.0
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < h and 0 <= xx < w:
                total += wy * wx * img[yy, xx]
    return total


def reference_dcn(x, offset, mask, weight, bias, stride, pad, dil, groups, offset_groups):
    """Loops in float64 over batch, output channel, input channel, output pixel and tap."""
    x, offset, mask, weight = (np.asarray(a, dtype=np.float64) for a in (x, offset, mask, weight))
    n, c, _, _ = x.shape
    o, cpg, kh, kw = weight.shape
    k = kh * kw
    ho, wo = offset.shape[2:]
    out = np.zeros((n, o, ho, wo)) + (0 if bias is None else np.asarray(bias, np.float64).reshape(1, o, 1, 1))
    for b in range(n):
        for oc in range(o):
            grp = oc // (o // groups)
            for ic in range(grp * cpg, (grp + 1) * cpg):
                d = ic // (c // offset_groups)
                for i in range(ho):
                    for j in range(wo):
                        for ki in range(kh):
                            for kj in range(kw):
                                t = ki * kw + kj
                                py = i * stride - pad + ki * dil + offset[b, d * 2 * k + 2 * t, i, j]
                                px = j * stride - pad + kj * dil + offset[b, d * 2 * k + 2 * t + 1, i, j]
                                out[b, oc, i, j] += (weight[oc, ic - grp * cpg, ki, kj] * mask[b, d * k + t, i, j]
                                                     * _bilinear(x[b, ic], py, px))
    return out


def _out(size, stride, pad, dil):
    return (size + 2 * pad - 2 * dil - 1) // stride + 1


def hard_inputs(case, seed=0):
    """Offsets that put each tap at a chosen absolute position: far outside, exactly -1 / 0 / H-1 / H, half
    a pixel outside, integer and fractional inside; masks in (0, 1)."""
    stride, pad, dil, groups, og = case
    rng = np.random.default_rng(seed)
    n, c, h, w, o = 2, 4, 7, 8, 4
    ho, wo = _out(h, stride, pad, dil), _out(w, stride, pad, dil)
    base_y = (np.arange(ho) * stride - pad)[:, None] + (np.arange(3) * dil)[:, None, None]  # [3, Ho, 1]
    base_x = (np.arange(wo) * stride - pad)[None, :] + (np.arange(3) * dil)[:, None, None]  # [3, 1, Wo]

    def targets(size, shape):
        special = np.array([-40.0, -1.0, -0.5, 0.0, size - 1.0, size - 0.5, size, size + 25.0, 2.0, 3.0])
        pick = rng.choice(special, size=shape)
        frac = rng.uniform(-1.5, size + 0.5, size=shape)
        return np.where(rng.random(shape) < 0.6, pick, frac)

    ty = targets(h, (n, og, 3, 3, ho, wo))  # [N, G, kh, kw, Ho, Wo] absolute sample positions
    tx = targets(w, (n, og, 3, 3, ho, wo))
    dy = ty - base_y[None, None, :, None]  # [N, G, kh, kw, Ho, Wo]
    dx = tx - base_x[None, None, None, :]
    offset = np.stack([dy, dx], axis=4).reshape(n, og * 18, ho, wo).astype(np.float32)  # [N, G*2*K, Ho, Wo]
    mask = rng.uniform(0.05, 1.0, size=(n, og * 9, ho, wo)).astype(np.float32)
    x = rng.standard_normal((n, c, h, w)).astype(np.float32)
    weight = rng.standard_normal((o, c // groups, 3, 3)).astype(np.float32)
    bias = rng.standard_normal(o).astype(np.float32)
    return x, offset, mask, weight, bias


@pytest.mark.parametrize("case", CASES)
def test_eager_kernel_matches_float64_loops(case):
    stride, pad, dil, groups, og = case
    x, offset, mask, weight, bias = hard_inputs(case)
    want = reference_dcn(x, offset, mask, weight, bias, stride, pad, dil, groups, og)
    got = deform_conv2d(*(torch.from_numpy(a) for a in (x, offset, mask, weight, bias)), stride=stride,
                        padding=pad, dilation=dil, groups=groups, offset_groups=og)
    assert got.dtype == torch.float32 and got.shape == want.shape
    # float32 rounding only: measured <= 2.9e-7 of max |out| (2.2e-6 at |out| 11.5), seeds 0-2
    assert np.abs(got.numpy() - want).max() < 1e-6 * np.abs(want).max()


def test_outside_taps_contribute_nothing():
    x = torch.randn(1, 2, 5, 6)
    weight = torch.randn(3, 2, 3, 3)
    mask = torch.ones(1, 9, 5, 6)
    for shift in (-1.0, 5.0, -100.0):  # y = -1 and y = H are outside (-1, H): exactly 0, as far-off taps
        offset = torch.zeros(1, 18, 5, 6)
        base_y = torch.arange(5.0).view(1, 5, 1) - 1 + torch.arange(3.0).repeat_interleave(3).view(9, 1, 1)
        offset[0, 0::2] = shift - base_y  # every tap's row at `shift`
        out = deform_conv2d(x, offset, mask, weight, padding=1)
        assert torch.equal(out, torch.zeros(1, 3, 5, 6))


@pytest.mark.parametrize("case", CASES)
def test_zero_offsets_and_unit_mask_are_conv2d(case):
    stride, pad, dil, groups, og = case
    x = torch.randn(2, 4, 7, 8)
    weight = torch.randn(6 if groups < 4 else 4, 4 // groups, 3, 3)
    bias = torch.randn(weight.shape[0])
    want = F.conv2d(x, weight, bias, stride=stride, padding=pad, dilation=dil, groups=groups)
    ho, wo = want.shape[2:]
    got = deform_conv2d(x, torch.zeros(2, og * 18, ho, wo), torch.ones(2, og * 9, ho, wo), weight, bias,
                        stride=stride, padding=pad, dilation=dil, groups=groups, offset_groups=og)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_fresh_module_is_half_a_plain_conv_with_mmcv_keys():
    # conv_offset starts at zero: no offsets and mask sigmoid(0) = 0.5, as mmcv's ModulatedDeformConv2dPack.
    m = ModulatedDeformConv2d(8, 16, 3, stride=2, padding=1, deform_groups=2)
    assert {k: tuple(v.shape) for k, v in m.state_dict().items()} == {
        "weight": (16, 8, 3, 3), "conv_offset.weight": (54, 8, 3, 3), "conv_offset.bias": (54,)}
    x = torch.randn(2, 8, 9, 11)
    with torch.no_grad():
        torch.testing.assert_close(m(x), 0.5 * F.conv2d(x, m.weight, stride=2, padding=1), atol=1e-5, rtol=0)


def test_gradcheck_float64():
    torch.manual_seed(0)
    n, c, h, w = 1, 4, 4, 5
    x = torch.randn(n, c, h, w, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(2, dtype=torch.float64, requires_grad=True)
    # offsets = integer + a fraction in (0.2, 0.8): away from the kinks of bilinear, some taps off the image
    whole = torch.randint(-3, 3, (n, 2 * 18, h, w)).double()
    offset = (whole + 0.2 + 0.6 * torch.rand(n, 2 * 18, h, w, dtype=torch.float64)).requires_grad_()
    mask = torch.rand(n, 2 * 9, h, w, dtype=torch.float64, requires_grad=True)

    def f(x, offset, mask, weight, bias):
        return deform_conv2d(x, offset, mask, weight, bias, padding=1, groups=2, offset_groups=2)

    assert torch.autograd.gradcheck(f, (x, offset, mask, weight, bias), eps=1e-6, atol=1e-6)


class DeformOnly(nn.Module):
    """The op with offsets and mask as graph inputs, so onnxruntime sees the hand-made border cases."""

    def __init__(self, weight, bias, case):
        super().__init__()
        self.weight = nn.Parameter(torch.from_numpy(weight))
        self.bias = nn.Parameter(torch.from_numpy(bias))
        self.case = case

    def forward(self, x, offset, mask):
        stride, pad, dil, groups, og = self.case
        return deform_conv2d_op(x, offset, mask, self.weight, self.bias, [stride] * 2, [pad] * 2, [dil] * 2,
                                groups, og)


class DcnBlock(nn.Module):
    """conv -> ReLU -> DCNv2 (mmcv's Pack, stride 2, two deform groups) -> ReLU, as a ResNet block's middle."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 8, 1)
        self.conv2 = ModulatedDeformConv2d(8, 8, 3, stride=2, padding=1, deform_groups=2)

    def forward(self, x):
        return torch.relu(self.conv2(torch.relu(self.conv1(x))))


def export_onnx(module, args, path):
    torch.onnx.export(module.eval(), args, str(path), dynamo=True, opset_version=19, external_data=False,
                      custom_translation_table=DCN_TRANSLATION, verbose=False)
    model = onnx.load(str(path))
    model.ir_version = min(model.ir_version, ORT_IR_VERSION)
    onnx.save_model(model, str(path), save_as_external_data=False)
    onnx.checker.check_model(str(path), full_check=True)
    return model


def session(path):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def test_block_exports_to_one_deform_conv_that_onnxruntime_matches(tmp_path):
    torch.manual_seed(0)
    block = DcnBlock()
    with torch.no_grad():  # non-zero conv_offset: offsets of several pixels, many taps off the image
        block.conv2.conv_offset.weight.normal_(0, 0.5)
        block.conv2.conv_offset.bias.normal_(0, 2.0)
    x = torch.randn(2, 3, 15, 25)
    model = export_onnx(block, (x,), tmp_path / "block.onnx")
    ops = [node.op_type for node in model.graph.node]
    assert ops.count("DeformConv") == 1 and not SAMPLING_OPS & set(ops)
    (deform,) = [node for node in model.graph.node if node.op_type == "DeformConv"]
    attrs = {a.name: onnx.helper.get_attribute_value(a) for a in deform.attribute}
    assert attrs == {"dilations": [1, 1], "group": 1, "kernel_shape": [3, 3], "offset_group": 2,
                     "pads": [1, 1, 1, 1], "strides": [2, 2]}
    with torch.no_grad():
        offset = torch.cat(torch.chunk(block.conv2.conv_offset(torch.relu(block.conv1(x))), 3, dim=1)[:2], 1)
        want = block(x).numpy()
    assert offset.abs().max() > 5  # the test reaches far-off taps
    (got,) = session(tmp_path / "block.onnx").run(None, {model.graph.input[0].name: x.numpy()})
    assert got.shape == want.shape == (2, 8, 8, 13)
    assert np.abs(got - want).max() < 1e-5 * np.abs(want).max()  # measured <= 1.1e-6 of max |out| (3 seeds)


@pytest.mark.parametrize("case", CASES[:2])
def test_onnxruntime_and_onnx_reference_match_the_loops(case, tmp_path):
    x, offset, mask, weight, bias = hard_inputs(case, seed=1)
    want = reference_dcn(x, offset, mask, weight, bias, *case)
    path = tmp_path / "deform.onnx"
    model = export_onnx(DeformOnly(weight, bias, case),
                        tuple(torch.from_numpy(a) for a in (x, offset, mask)), path)
    assert [node.op_type for node in model.graph.node] == ["DeformConv"]
    feed = dict(zip([i.name for i in model.graph.input], (x, offset, mask)))
    (got_ort,) = session(path).run(None, feed)
    (got_ref,) = ReferenceEvaluator(model).run(None, feed)
    scale = np.abs(want).max()
    assert np.abs(got_ort - want).max() < 1e-6 * scale  # measured <= 3.6e-7 of max |out|, seeds 0-2
    assert np.abs(got_ref - want).max() < 1e-6 * scale  # measured <= 2.6e-7 of max |out|
