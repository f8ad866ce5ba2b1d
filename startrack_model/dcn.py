"""Modulated deformable convolution v2 (Zhu et al. 2019) with mmcv v1.3.14's semantics, in plain torch, and the
`startrack::deform_conv2d` custom op that export/dcn_onnx.py writes as one ONNX DeformConv node (opset 19).

Letters here: G offset groups, K = kh * kw kernel taps, P = Ho * Wo output positions, Cg = C / G,
Cin = C / groups, O output channels.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _pair(v: int | Sequence[int]) -> tuple[int, int]:
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))


def _out_size(size: int, kernel: int, stride: int, pad: int, dilation: int) -> int:
    return (size + 2 * pad - dilation * (kernel - 1) - 1) // stride + 1


def _sample_taps(x: torch.Tensor, y_pos: torch.Tensor, x_pos: torch.Tensor, mask: torch.Tensor,
                 offset_groups: int) -> torch.Tensor:
    """x [N, C, H, W], y_pos/x_pos/mask [N, P, K, G] (pixel coordinates) -> mask * bilinear sample [N, P, K, G, Cg].

    mmcv's rule: a point outside (-1, H) x (-1, W) gives 0, inside it bilinear with out-of-image neighbours 0.
    Padding one zero pixel on every side and clamping the corner indices onto that border is the same rule
    with no branches: every corner of an outside point lands on the zero border."""
    n, c, h, w = x.shape
    g = offset_groups
    hp, wp = h + 2, w + 2
    src = F.pad(x, (1, 1, 1, 1)).view(n, g, c // g, hp, wp)  # [N, G, Cg, H+2, W+2]
    src = src.permute(0, 1, 3, 4, 2).reshape(n * g * hp * wp, c // g)  # [N*G*(H+2)*(W+2), Cg]: rows of channels
    y0, x0 = torch.floor(y_pos), torch.floor(x_pos)
    ly, lx = y_pos - y0, x_pos - x0  # [N, P, K, G] the fractional parts carry the offsets' gradient
    first = (torch.arange(n, device=x.device).view(n, 1, 1, 1) * g
             + torch.arange(g, device=x.device).view(1, 1, 1, g)) * (hp * wp)  # [N, 1, 1, G] row of pixel (-1, -1)
    rows = [(torch.clamp(y0 + dy, -1, h) + 1).long() for dy in (0, 1)]  # [N, P, K, G] padded row indices
    cols = [(torch.clamp(x0 + dx, -1, w) + 1).long() for dx in (0, 1)]
    wy = ((1 - ly) * mask, ly * mask)  # the mask folded into the corner weights: [N, P, K, G], not Cg wide
    wx = (1 - lx, lx)
    out = None
    for dy in (0, 1):
        for dx in (0, 1):
            index = (first + rows[dy] * wp + cols[dx]).reshape(-1)  # [N*P*K*G]
            corner = F.embedding(index, src).view(*y_pos.shape, c // g)  # [N, P, K, G, Cg] row gather
            weight = (wy[dy] * wx[dx]).unsqueeze(-1)  # [N, P, K, G, 1]
            # in place into the first product (a fresh tensor that no backward needs): no new buffer per corner
            out = corner * weight if out is None else out.addcmul_(corner, weight)
    return out


def deform_conv2d(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
                  bias: torch.Tensor | None = None, stride: int | Sequence[int] = 1, padding: int | Sequence[int] = 0,
                  dilation: int | Sequence[int] = 1, groups: int = 1, offset_groups: int = 1) -> torch.Tensor:
    """x [N, C, H, W], offset [N, G*2*K, Ho, Wo] ((dy, dx) per tap, taps row-major), mask [N, G*K, Ho, Wo],
    weight [O, C/groups, kh, kw], bias [O] -> [N, O, Ho, Wo]. Eager and differentiable; ONNX DeformConv's layout."""
    n, c, h, w = x.shape
    o, c_per_group, kh, kw = weight.shape
    (sh, sw), (ph, pw), (dh, dw) = _pair(stride), _pair(padding), _pair(dilation)
    ho, wo = _out_size(h, kh, sh, ph, dh), _out_size(w, kw, sw, pw, dw)
    g, k, p = offset_groups, kh * kw, ho * wo
    if c != c_per_group * groups or c % g or o % groups:
        raise ValueError(f"deform_conv2d: C={c}, weight {tuple(weight.shape)}, groups={groups}, "
                         f"offset_groups={g} do not fit")
    if offset.shape != (n, g * 2 * k, ho, wo) or mask.shape != (n, g * k, ho, wo):
        raise ValueError(f"deform_conv2d: offset {tuple(offset.shape)} / mask {tuple(mask.shape)}, expected "
                         f"{(n, g * 2 * k, ho, wo)} / {(n, g * k, ho, wo)}")
    off = offset.reshape(n, g, k, 2, p).permute(0, 4, 2, 1, 3)  # [N, P, K, G, 2]
    msk = mask.reshape(n, g, k, p).permute(0, 3, 2, 1)  # [N, P, K, G]
    opts = {"dtype": x.dtype, "device": x.device}
    tap_y = (torch.arange(kh, **opts) * dh).repeat_interleave(kw)  # [K]
    tap_x = (torch.arange(kw, **opts) * dw).repeat(kh)  # [K]
    out_y = (torch.arange(ho, **opts) * sh - ph).repeat_interleave(wo)  # [P]
    out_x = (torch.arange(wo, **opts) * sw - pw).repeat(ho)  # [P]
    y_pos = out_y.view(1, p, 1, 1) + tap_y.view(1, 1, k, 1) + off[..., 0]  # [N, P, K, G]
    x_pos = out_x.view(1, p, 1, 1) + tap_x.view(1, 1, k, 1) + off[..., 1]  # [N, P, K, G]
    sampled = _sample_taps(x, y_pos, x_pos, msk, g)  # [N, P, K, G, Cg]
    # im2col with the taps outside the channels (C = G * Cg = groups * Cin): the weight is reordered to match,
    # so with one conv group the columns feed the matmul with no copy.
    columns = sampled.view(n * p, k, groups, c_per_group).permute(2, 0, 1, 3)  # [groups, N*P, K, Cin]
    columns = columns.reshape(groups, n * p, k * c_per_group)  # [groups, N*P, K*Cin]
    kernel = weight.view(groups, o // groups, c_per_group, k).permute(0, 3, 2, 1)  # [groups, K, Cin, O/groups]
    out = torch.matmul(columns, kernel.reshape(groups, k * c_per_group, o // groups))  # [groups, N*P, O/groups]
    out = out.view(groups, n, ho, wo, o // groups).permute(1, 0, 4, 2, 3).reshape(n, o, ho, wo)  # [N, O, Ho, Wo]
    if bias is not None:
        out = out + bias.view(1, o, 1, 1)
    return out


@torch.library.custom_op("startrack::deform_conv2d", mutates_args=())
def deform_conv2d_op(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
                     bias: torch.Tensor | None, stride: Sequence[int], padding: Sequence[int],
                     dilation: Sequence[int], groups: int, offset_groups: int) -> torch.Tensor:
    """deform_conv2d as one opaque op, so that torch.export keeps it whole for the ONNX translation."""
    return deform_conv2d(x, offset, mask, weight, bias, stride, padding, dilation, groups, offset_groups)


@deform_conv2d_op.register_fake
def _deform_conv2d_fake(x, offset, mask, weight, bias, stride, padding, dilation, groups, offset_groups):
    return x.new_empty((x.shape[0], weight.shape[0], offset.shape[2], offset.shape[3]))


class ModulatedDeformConv2d(nn.Module):
    """mmcv's ModulatedDeformConv2dPack: `conv_offset` (zero-initialised, so training starts as a plain conv)
    predicts per tap (dy, dx) and a mask logit; parameter names match mmcv checkpoints."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int], *,
                 stride: int | Sequence[int] = 1, padding: int | Sequence[int] = 0,
                 dilation: int | Sequence[int] = 1, groups: int = 1, deform_groups: int = 1, bias: bool = False):
        super().__init__()
        kh, kw = _pair(kernel_size)
        self.stride, self.padding, self.dilation = _pair(stride), _pair(padding), _pair(dilation)
        self.groups, self.deform_groups = groups, deform_groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kh, kw))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.kaiming_uniform_(self.weight, a=5 ** 0.5)  # U(+-1/sqrt(fan_in)), as mmcv; checkpoints overwrite it
        self.conv_offset = nn.Conv2d(in_channels, deform_groups * 3 * kh * kw, (kh, kw), stride=self.stride,
                                     padding=self.padding, dilation=self.dilation, bias=True)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, C, H, W] -> [N, O, Ho, Wo]."""
        o1, o2, mask = torch.chunk(self.conv_offset(x), 3, dim=1)  # 3 x [N, G*K (2 for offsets), Ho, Wo]
        offset = torch.cat((o1, o2), dim=1)  # [N, G*2*K, Ho, Wo] (dy, dx) interleaved per tap
        mask = torch.sigmoid(mask)  # [N, G*K, Ho, Wo]
        # The custom op only under export: eager training differentiates the kernel directly (no recompute).
        conv = deform_conv2d_op if torch.compiler.is_exporting() else deform_conv2d
        return conv(x, offset, mask, self.weight, self.bias, self.stride, self.padding, self.dilation,
                    self.groups, self.deform_groups)
