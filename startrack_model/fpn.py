"""Feature pyramid (Lin et al. 2017, mmdet FPN with add_extra_convs='on_output' as DETR3D/MUTR3D use it)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

FPN_NORMS = ("none", "bn")


class ConvBN(nn.Module):
    """mmcv's ConvModule with norm_cfg BN and act_cfg None: a conv without bias, then BatchNorm2d, no activation.
    The children are named as mmcv's (`conv`, `bn`), so MUTR3D's keys map one to one."""

    def __init__(self, *, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2,
                              bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [V, C_in, H, W] -> [V, C_out, H / stride, W / stride]."""
        return self.bn(self.conv(x))


def _conv(in_channels: int, out_channels: int, kernel_size: int, stride: int, norm: str) -> nn.Module:
    """norm 'none': a plain nn.Conv2d with bias (DETR3D's FPN, and this model's own keys); 'bn': ConvBN (MUTR3D)."""
    if norm == "bn":
        return ConvBN(in_channels=in_channels, out_channels=out_channels, kernel_size=kernel_size, stride=stride)
    return nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2)


class FPN(nn.Module):
    """Laterals (1x1) on the given stages, nearest top-down sum, 3x3 output convs, then extra stride-2 3x3
    convs on the last output until there are num_outs levels. As mmdet's relu_before_extra_convs=True, the first
    extra conv (mmdet's fpn_convs[len(in_channels)]) reads the last output as it is, each later one its ReLU."""

    def __init__(self, *, in_channels: list[int], out_channels: int, num_outs: int, norm: str = "none"):
        super().__init__()
        assert num_outs >= len(in_channels) >= 1 and norm in FPN_NORMS
        c = out_channels
        self.lateral_convs = nn.ModuleList(_conv(ci, c, 1, 1, norm) for ci in in_channels)
        self.fpn_convs = nn.ModuleList(_conv(c, c, 3, 1, norm) for _ in in_channels)
        self.extra_convs = nn.ModuleList(_conv(c, c, 3, 2, norm) for _ in range(num_outs - len(in_channels)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        """inputs: stage maps [V, C_i, H_i, W_i], finest first -> num_outs maps [V, C, H_l, W_l], finest first."""
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for i in range(len(laterals) - 1, 0, -1):
            # size= (not scale_factor) so odd sizes such as 900 / 8 = 113 -> 57 -> 29 line up.
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                              mode="nearest")
        outs = [conv(x) for conv, x in zip(self.fpn_convs, laterals)]
        for k, conv in enumerate(self.extra_convs):
            # mmdet applies the ReLU only from the second extra conv on (its loop starts at index levels + 1).
            outs.append(conv(outs[-1] if k == 0 else F.relu(outs[-1])))
        return outs
