"""startrack::deform_conv2d -> one ONNX DeformConv (opset 19); pass DCN_TRANSLATION as torch.onnx.export's
custom_translation_table (dynamo=True, opset_version >= 19)."""

from __future__ import annotations

import torch
from onnxscript import opset19 as op

import startrack_model.dcn  # noqa: F401 - registers torch.ops.startrack.deform_conv2d

MIN_DCN_OPSET = 19  # DeformConv's first opset


def deform_conv2d_onnx(x, offset, mask, weight, bias=None, stride=(1, 1), padding=(0, 0), dilation=(1, 1),
                       groups=1, offset_groups=1):
    """The op's arguments in ONNX's input order X, W, offset, B, mask; pads are (begin h, w, end h, w)."""
    kernel_shape = [int(weight.shape[2]), int(weight.shape[3])]  # a parameter: its shape is static
    return op.DeformConv(x, weight, offset, bias, mask, dilations=list(dilation), group=groups,
                         kernel_shape=kernel_shape, offset_group=offset_groups,
                         pads=[padding[0], padding[1], padding[0], padding[1]], strides=list(stride))


DCN_TRANSLATION = {torch.ops.startrack.deform_conv2d.default: deform_conv2d_onnx}
