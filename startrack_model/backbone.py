"""ResNet 18/34/50/101/152 (He et al. 2016; torchvision's 'pytorch' or mmdet's 'caffe' stride placement, optional
DCNv2 stages, no downloaded weights) and its uint8 input stage."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from startrack_model.dcn import ModulatedDeformConv2d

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
CAFFE_MEAN_BGR = (103.530, 116.280, 123.675)  # DETR3D / MUTR3D (detectron2 caffe weights): std 1, no / 255
NORMALIZER_MODES = ("imagenet_rgb", "caffe_bgr")
RESNET_STYLES = ("pytorch", "caffe")


def padded_size(height: int, width: int, divisor: int) -> tuple[int, int]:
    """(H_pad, W_pad): each side rounded up to a multiple of divisor, as mmcv's impad_to_multiple (1: unchanged)."""
    assert divisor >= 1
    return -(-height // divisor) * divisor, -(-width // divisor) * divisor


class ImageNormalizer(nn.Module):
    """uint8 RGB images [V, H, W, 3] -> normalised float [V, 3, H_pad, W_pad]; inside the graph so the runtime
    ships bytes. imagenet_rgb: (x - mean) / std in RGB. caffe_bgr: DETR3D's test pipeline, BGR minus the caffe mean,
    then zeros (in normalised space) bottom and right up to a multiple of pad_divisor (PadMultiViewImage)."""

    def __init__(self, *, mode: str = "imagenet_rgb", pad_divisor: int = 1):
        super().__init__()
        assert mode in NORMALIZER_MODES and pad_divisor >= 1
        mean, std = (IMAGENET_MEAN_RGB, IMAGENET_STD_RGB) if mode == "imagenet_rgb" else (CAFFE_MEAN_BGR, (1.0,) * 3)
        self.to_bgr = mode == "caffe_bgr"
        self.pad_divisor = pad_divisor
        # Not persistent: constants of the graph, not learned state of the checkpoint.
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("inv_std", 1.0 / torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images uint8 [V, H, W, 3] RGB -> [V, 3, H_pad, W_pad] float32."""
        x = images.to(torch.float32).permute(0, 3, 1, 2)  # [V, 3, H, W]
        if self.to_bgr:
            x = x.flip(1)  # [V, 3, H, W] channels B, G, R
        x = (x - self.mean) * self.inv_std  # mmcv.imnormalize's form: multiply by 1 / std
        h, w = x.shape[-2:]
        # The graph's input size is static, so the pad is a Python constant of the export.
        h_pad, w_pad = padded_size(h, w, self.pad_divisor)
        if (h_pad, w_pad) != (h, w):
            x = F.pad(x, (0, w_pad - w, 0, h_pad - h))  # [V, 3, H_pad, W_pad]
        return x


def _conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int) -> tuple[nn.Conv2d, nn.BatchNorm2d]:
    return nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False), nn.BatchNorm2d(out_ch)


def _shortcut(in_channels: int, out: int, stride: int) -> nn.Sequential | None:
    """1x1 conv + BN projection where the residual changes shape, else None (identity)."""
    if stride != 1 or in_channels != out:
        return nn.Sequential(*_conv_bn(in_channels, out, 1, stride))
    return None


class BasicBlock(nn.Module):
    """Two 3x3 convs, the stride on the first (the same in both styles, as mmdet's BasicBlock)."""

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
    """1x1, 3x3, 1x1. The stride is on the 3x3 conv2 ('pytorch', torchvision) or on the 1x1 conv1 ('caffe', mmdet);
    dcn makes conv2 a DCNv2 (mmcv's ModulatedDeformConv2dPack, deform_groups 1, no bias)."""

    expansion = 4

    def __init__(self, *, in_channels: int, width: int, stride: int, style: str = "pytorch", dcn: bool = False):
        super().__init__()
        assert style in RESNET_STYLES
        out = width * self.expansion
        stride1, stride2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1, self.bn1 = _conv_bn(in_channels, width, 1, stride1)
        if dcn:
            self.conv2 = ModulatedDeformConv2d(width, width, 3, stride=stride2, padding=1, deform_groups=1,
                                               bias=False)
            self.bn2 = nn.BatchNorm2d(width)
        else:
            self.conv2, self.bn2 = _conv_bn(width, width, 3, stride2)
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
    in eval mode BatchNorm is a per-channel affine and exports as such. frozen_bn adds requires_grad False on the
    BN affine (mmdet's norm_cfg requires_grad=False, norm_eval=True). frozen_stages as mmdet: -1 none, 0 the stem,
    s the stem and stages 1..s, without gradients and in eval mode. dcn_stages: 1-based stages whose Bottleneck
    conv2 is DCNv2 (DETR3D and MUTR3D: (3, 4)).

    Key names are ours; an importer maps mmdet's `img_backbone.conv1.weight` / `img_backbone.bn1.*` to `conv1.weight`
    / `bn1.*` and `img_backbone.layer{i+1}.{j}.<rest>` to `stages.{i}.{j}.<rest>`, rest (conv1..3, bn1..3,
    conv2.conv_offset.*, downsample.0/1) one to one and in the same order.
    """

    def __init__(self, *, depth: int, base_width: int = 64, num_stages: int = 4, norm_eval: bool = False,
                 zero_init_residual: bool = True, style: str = "pytorch", dcn_stages: tuple[int, ...] = (),
                 frozen_bn: bool = False, frozen_stages: int = -1):
        super().__init__()
        assert depth in RESNET_LAYOUTS and 1 <= num_stages <= 4 and style in RESNET_STYLES
        assert all(1 <= s <= 4 for s in dcn_stages) and -1 <= frozen_stages <= num_stages
        kind, blocks = RESNET_LAYOUTS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        assert kind == "bottleneck" or not dcn_stages, "DCN is only built into Bottleneck blocks"
        self.norm_eval = norm_eval or frozen_bn
        self.frozen_stages = frozen_stages
        self.conv1, self.bn1 = _conv_bn(3, base_width, 7, 2)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        stages, channels = [], base_width
        self.out_channels: list[int] = []
        for i in range(num_stages):
            width = base_width * 2 ** i
            # Basic blocks take neither: their stride is on the first 3x3 in both styles.
            options = dict(style=style, dcn=i + 1 in dcn_stages) if kind == "bottleneck" else {}
            layers = []
            for j in range(blocks[i]):
                layers.append(block(in_channels=channels, width=width, stride=2 if (j == 0 and i > 0) else 1,
                                    **options))
                channels = width * block.expansion
            stages.append(nn.Sequential(*layers))
            self.out_channels.append(channels)
        self.stages = nn.ModuleList(stages)
        self._init_weights(zero_init_residual)
        if frozen_bn:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.requires_grad_(False)
        self.freeze_stages(frozen_stages)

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
        for m in self.modules():
            # As mmcv: the DCN weight keeps its own init, its offsets start at zero (a plain conv at first).
            if isinstance(m, ModulatedDeformConv2d):
                nn.init.zeros_(m.conv_offset.weight)
                nn.init.zeros_(m.conv_offset.bias)

    def _stem_and_stages(self, num_frozen: int) -> list[nn.Module]:
        return [self.conv1, self.bn1] + list(self.stages[:num_frozen]) if num_frozen >= 0 else []

    def freeze_stages(self, num_frozen: int) -> None:
        """Stop gradients into the stem (num_frozen >= 0) and the first num_frozen stages."""
        for m in self._stem_and_stages(num_frozen):
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        super().train(mode)
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        if mode:
            for m in self._stem_and_stages(self.frozen_stages):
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
