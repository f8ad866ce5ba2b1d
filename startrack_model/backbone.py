"""ResNet 18/34/50/101/152 (He et al. 2016, torchvision layout, no downloaded weights) and its uint8 input stage."""

from __future__ import annotations

import torch
from torch import nn

# depth -> (block type, blocks per stage)
RESNET_LAYOUTS = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
    152: ("bottleneck", (3, 8, 36, 3)),
}
IMAGENET_MEAN_RGB = (123.675, 116.28, 103.53)  # 0..255 scale
IMAGENET_STD_RGB = (58.395, 57.12, 57.375)


class ImageNormalizer(nn.Module):
    """uint8 RGB images [V, H, W, 3] -> normalised float [V, 3, H, W]; inside the graph so the runtime ships bytes."""

    def __init__(self, *, mean: tuple[float, ...] = IMAGENET_MEAN_RGB, std: tuple[float, ...] = IMAGENET_STD_RGB):
        super().__init__()
        # Not persistent: constants of the graph, not learned state of the checkpoint.
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("inv_std", 1.0 / torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.to(torch.float32).permute(0, 3, 1, 2)  # [V, 3, H, W]
        return (x - self.mean) * self.inv_std


def _conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int) -> tuple[nn.Conv2d, nn.BatchNorm2d]:
    return nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False), nn.BatchNorm2d(out_ch)


def _shortcut(in_channels: int, out: int, stride: int) -> nn.Sequential | None:
    """1x1 conv + BN projection where the residual changes shape, else None (identity)."""
    if stride != 1 or in_channels != out:
        return nn.Sequential(*_conv_bn(in_channels, out, 1, stride))
    return None


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, *, in_channels: int, width: int, stride: int):
        super().__init__()
        out = width * self.expansion
        self.conv1, self.bn1 = _conv_bn(in_channels, width, 3, stride)
        self.conv2, self.bn2 = _conv_bn(width, out, 3, 1)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_channels, out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + identity)


class Bottleneck(nn.Module):
    """Stride on the 3x3 conv (torchvision / 'pytorch' style)."""

    expansion = 4

    def __init__(self, *, in_channels: int, width: int, stride: int):
        super().__init__()
        out = width * self.expansion
        self.conv1, self.bn1 = _conv_bn(in_channels, width, 1, 1)
        self.conv2, self.bn2 = _conv_bn(width, width, 3, stride)
        self.conv3, self.bn3 = _conv_bn(width, out, 1, 1)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_channels, out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


class ResNet(nn.Module):
    """Stem (7x7/2 + maxpool) and `num_stages` stages of widths w, 2w, 4w, 8w; returns every stage's output.

    norm_eval keeps BatchNorm in eval mode during training (MUTR3D freezes BN statistics when fine-tuning);
    in eval mode BatchNorm is a per-channel affine and exports as such.
    """

    def __init__(self, *, depth: int, base_width: int = 64, num_stages: int = 4, norm_eval: bool = False,
                 zero_init_residual: bool = True):
        super().__init__()
        assert depth in RESNET_LAYOUTS and 1 <= num_stages <= 4
        kind, blocks = RESNET_LAYOUTS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.norm_eval = norm_eval
        self.conv1, self.bn1 = _conv_bn(3, base_width, 7, 2)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        stages, channels = [], base_width
        self.out_channels: list[int] = []
        for i in range(num_stages):
            width = base_width * 2 ** i
            layers = []
            for j in range(blocks[i]):
                layers.append(block(in_channels=channels, width=width, stride=2 if (j == 0 and i > 0) else 1))
                channels = width * block.expansion
            stages.append(nn.Sequential(*layers))
            self.out_channels.append(channels)
        self.stages = nn.ModuleList(stages)
        self._init_weights(zero_init_residual)

    def _init_weights(self, zero_init_residual: bool) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if zero_init_residual:
            # Each residual branch starts at zero (Goyal et al. 2017): the untrained net is a stable chain
            # of downsampling convs, which trains from scratch and stays finite in eval mode.
            for m in self.modules():
                if isinstance(m, BasicBlock):
                    nn.init.zeros_(m.bn2.weight)
                elif isinstance(m, Bottleneck):
                    nn.init.zeros_(m.bn3.weight)

    def freeze_stages(self, num_frozen: int) -> None:
        """Stop gradients into the stem (num_frozen >= 0) and the first num_frozen stages."""
        frozen = [self.conv1, self.bn1] + list(self.stages[:num_frozen]) if num_frozen >= 0 else []
        for m in frozen:
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """x [V, 3, H, W] -> stage outputs, stage i [V, out_channels[i], H / 2^(i+2), W / 2^(i+2)]."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs
