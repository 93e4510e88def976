"""Building blocks: conv-BN-ReLU, CBAM (seed 001) and additive attention gates (seed 002)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class ConvBNReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1):
        super().__init__(
            nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )


class SeparableConv(nn.Sequential):
    """Depthwise 3x3 + pointwise 1x1 (cheap on CPU)."""

    def __init__(self, cin: int, cout: int):
        super().__init__(ConvBNReLU(cin, cin, 3, groups=cin), ConvBNReLU(cin, cout, 1))


class CBAM(nn.Module):
    """Convolutional Block Attention Module (Woo et al. 2018): channel attention (avg + max pooled MLP)
    followed by spatial attention (7x7 conv over channel-wise avg and max). Used in the encoder stages as in
    CB-PVNet (seed 001)."""

    def __init__(self, channels: int, reduction: int = 8, kernel: int = 7):
        super().__init__()
        hidden = max(channels // reduction, 4)
        self.mlp = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, channels, 1))
        self.spatial = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, x):
        ca = torch.sigmoid(self.mlp(F.adaptive_avg_pool2d(x, 1)) + self.mlp(F.adaptive_max_pool2d(x, 1)))
        x = x * ca
        s = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.spatial(s))


class AttentionGate(nn.Module):
    """Additive attention gate (Oktay et al. 2018, attention U-Net; seed 002): the coarser decoder signal ``g``
    gates the encoder skip ``x`` with a per-pixel coefficient in (0, 1)."""

    def __init__(self, x_channels: int, g_channels: int, inter: int | None = None):
        super().__init__()
        inter = inter or max(x_channels // 2, 8)
        self.wx = nn.Conv2d(x_channels, inter, 1, bias=False)
        self.wg = nn.Conv2d(g_channels, inter, 1, bias=True)
        self.psi = nn.Conv2d(inter, 1, 1, bias=True)
        nn.init.constant_(self.psi.bias, 2.0)  # start open (sigmoid(2) ~ 0.88) so skips work from step 1

    def forward(self, x, g):
        g = F.interpolate(g, size=x.shape[-2:], mode="bilinear", align_corners=False)
        a = torch.sigmoid(self.psi(F.relu(self.wx(x) + self.wg(g), inplace=True)))
        return x * a
