"""Feature pyramid (Lin et al. 2017, mmdet FPN with add_extra_convs='on_output' as DETR3D/MUTR3D use it)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class FPN(nn.Module):
    """Laterals (1x1) on the given stages, nearest top-down sum, 3x3 output convs, then extra stride-2 3x3
    convs on the last output (ReLU before each, relu_before_extra_convs=True) until there are num_outs levels."""

    def __init__(self, *, in_channels: list[int], out_channels: int, num_outs: int):
        super().__init__()
        assert num_outs >= len(in_channels) >= 1
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        self.extra_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, stride=2, padding=1)
                                         for _ in range(num_outs - len(in_channels)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        """inputs: stage maps [V, C_i, H_i, W_i], finest first -> num_outs maps [V, C, H_l, W_l], finest first."""
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for i in range(len(laterals) - 1, 0, -1):
            # size= (not scale_factor) so odd sizes such as 900 / 8 = 113 -> 57 -> 29 line up.
            laterals[i - 1] = laterals[i - 1] + F.interpolate(laterals[i], size=laterals[i - 1].shape[-2:],
                                                              mode="nearest")
        outs = [conv(x) for conv, x in zip(self.fpn_convs, laterals)]
        for conv in self.extra_convs:
            outs.append(conv(F.relu(outs[-1])))
        return outs
