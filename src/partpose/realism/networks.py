"""Small CPU-sized CycleGAN networks.

Generator: the ResNet generator of "Unpaired Image-to-Image Translation using Cycle-Consistent Adversarial
Networks" (Zhu et al. 2017; after Johnson et al. 2016) with few blocks; optionally the hybrid attention of seed 000
("Research on Robot Monocular Vision-Based 6DOF Object Positioning and Grasping Approach Combined With Image
Generation Technology", Fig. 6: self-attention + channel attention + spatial attention in the generator).
Discriminator: the 70x70-style PatchGAN of "Image-to-Image Translation with Conditional Adversarial Networks"
(Isola et al. 2017), 3 layers. Images are (B, 3, H, W) RGB in [-1, 1]; H, W multiples of 4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from partpose.models.blocks import CBAM


class SelfAttention(nn.Module):
    """Self-attention of "Self-Attention Generative Adversarial Networks" (Zhang et al. 2019):
    ``y = x + gamma * V softmax(Q^T K)``, gamma starts at 0 (the block starts as the identity).

    Keys/values are average-pooled to at most ``kv_grid`` x ``kv_grid`` positions (SAGAN pools them by 2) so the
    cost stays linear in the number of query positions on full 640x480 images; at training patch size
    (64-128 px -> 16-32 px bottleneck) the pooling is mild or none."""

    def __init__(self, channels: int, kv_grid: int = 16):
        super().__init__()
        inner = max(channels // 8, 4)
        self.q = nn.Conv2d(channels, inner, 1)
        self.k = nn.Conv2d(channels, inner, 1)
        self.v = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))
        self.kv_grid = kv_grid

    def forward(self, x):
        b, c, h, w = x.shape
        kv = x
        if h > self.kv_grid or w > self.kv_grid:
            kv = F.adaptive_avg_pool2d(x, (min(h, self.kv_grid), min(w, self.kv_grid)))
        q = self.q(x).flatten(2).transpose(1, 2)  # (B, HW, C')
        k = self.k(kv).flatten(2)  # (B, C', N)
        v = self.v(kv).flatten(2)  # (B, C, N)
        att = torch.softmax(q @ k / q.shape[-1] ** 0.5, dim=-1)  # (B, HW, N)
        out = (v @ att.transpose(1, 2)).view(b, c, h, w)
        return x + self.gamma * out


class HybridAttention(nn.Module):
    """Seed 000's hybrid attention: self-attention (SAGAN) then channel and spatial attention (CBAM,
    "CBAM: Convolutional Block Attention Module", Woo et al. 2018), as one residual block."""

    def __init__(self, channels: int):
        super().__init__()
        self.self_att = SelfAttention(channels)
        self.cbam = CBAM(channels)

    def forward(self, x):
        return self.cbam(self.self_att(x))


class ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), nn.InstanceNorm2d(ch), nn.ReLU(inplace=True),
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), nn.InstanceNorm2d(ch))

    def forward(self, x):
        return x + self.body(x)


class ResnetGenerator(nn.Module):
    """c7s1-ngf, d2ngf, d4ngf (4x4 stride 2), ``blocks`` x R4ngf, [hybrid attention], u2ngf, ungf, c7s1-3, tanh.
    Upsampling is nearest + 3x3 conv (no transposed-conv checkerboard). (B,3,H,W) -> (B,3,H,W)."""

    def __init__(self, ngf: int = 32, blocks: int = 3, attention: bool = False):
        super().__init__()
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(3, ngf, 7), nn.InstanceNorm2d(ngf),
                                   nn.ReLU(inplace=True)]
        ch = ngf
        for _ in range(2):
            # k4 s2 p1: output i is centred on input 2i + 0.5, where nearest x2 upsampling puts it back (k3 s2 p1
            # would centre on 2i: a built-in half-pixel shift per level that moves content against the labels)
            layers += [nn.Conv2d(ch, ch * 2, 4, stride=2, padding=1), nn.InstanceNorm2d(ch * 2), nn.ReLU(inplace=True)]
            ch *= 2
        layers += [ResBlock(ch) for _ in range(blocks)]
        if attention:
            layers.append(HybridAttention(ch))
        for _ in range(2):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.ReflectionPad2d(1), nn.Conv2d(ch, ch // 2, 3),
                       nn.InstanceNorm2d(ch // 2), nn.ReLU(inplace=True)]
            ch //= 2
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(ch, 3, 7), nn.Tanh()]
        self.net = nn.Sequential(*layers)

    def forward(self, x):
        return self.net(x)


class PatchDiscriminator(nn.Module):
    """PatchGAN (Isola et al. 2017) with ``layers`` stride-2 convs: (B,3,H,W) -> (B,1,h,w) real/fake scores."""

    def __init__(self, ndf: int = 32, layers: int = 3):
        super().__init__()
        seq: list[nn.Module] = [nn.Conv2d(3, ndf, 4, 2, 1), nn.LeakyReLU(0.2, inplace=True)]
        ch = ndf
        for i in range(1, layers + 1):
            nxt = ndf * min(2 ** i, 8)
            stride = 2 if i < layers else 1
            seq += [nn.Conv2d(ch, nxt, 4, stride, 1), nn.InstanceNorm2d(nxt), nn.LeakyReLU(0.2, inplace=True)]
            ch = nxt
        seq.append(nn.Conv2d(ch, 1, 4, 1, 1))
        self.net = nn.Sequential(*seq)

    def forward(self, x):
        return self.net(x)


def init_weights(module: nn.Module, std: float = 0.02) -> None:
    """N(0, 0.02) conv weights, zero biases (CycleGAN's init)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.normal_(m.weight, 0.0, std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
