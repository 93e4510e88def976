"""Known answers for the realism losses, networks and metrics."""

import numpy as np
import pytest
import torch
from torch import nn

from partpose.realism.losses import cycle_loss, gradient_loss, lsgan_loss
from partpose.realism.metrics import kid, mmd2_unbiased, psnr, ssim
from partpose.realism.networks import PatchDiscriminator, ResnetGenerator, SelfAttention


def _smooth(b=2, h=32, w=32):
    yy, xx = torch.meshgrid(torch.linspace(-0.5, 0.5, h), torch.linspace(-0.5, 0.5, w), indexing="ij")
    return torch.stack([xx, yy, xx * yy], 0)[None].repeat(b, 1, 1, 1)


def test_cycle_loss_identity_generator_is_zero_and_scaling_generator_is_known():
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    g = f = nn.Identity()
    assert cycle_loss(x, f(g(x))).item() == 0.0
    # G(x) = x / 2, F = identity: |x/2 - x| = |x| / 2
    assert cycle_loss(x, f(x * 0.5)).item() == pytest.approx(0.5 * x.abs().mean().item(), rel=1e-6)


def test_gradient_loss_zero_for_identical_and_grows_with_seam():
    x = _smooth()
    assert gradient_loss(x, x).item() == 0.0
    seam = torch.zeros_like(x)
    seam[:, :, 8:24, 8:24] = 1.0  # a pasted square: its border is the seam
    losses = [gradient_loss(x, x + d * seam).item() for d in (0.05, 0.1, 0.3)]
    assert 0 < losses[0] < losses[1] < losses[2]
    assert losses[2] / losses[0] == pytest.approx(6.0, rel=1e-4)  # L1 of a linear operator: linear in the step


def test_gradient_loss_closed_form_vertical_step():
    # a unit step between columns in one of 3 channels: Sobel/8 gives 0.5 at the 2 columns beside it, each row;
    # mean over (3, H, W) = 1 / (3 W); the y term is 0; loss = 0.5 * (1 / (3 W) + 0) = 1 / (6 W)
    w = 32
    x = torch.zeros(1, 3, 20, w)
    y = x.clone()
    y[:, 0, :, w // 2:] = 1.0
    assert gradient_loss(x, y).item() == pytest.approx(1.0 / (6 * w), rel=1e-6)
    assert gradient_loss(x, y, alpha=4.0).item() == pytest.approx(4.0 / (6 * w), rel=1e-6)


def test_lsgan_loss_targets():
    assert lsgan_loss(torch.ones(3, 1, 4, 4), True).item() == 0.0
    assert lsgan_loss(torch.zeros(3, 1, 4, 4), False).item() == 0.0
    assert lsgan_loss(torch.full((1, 1, 2, 2), 0.5), True).item() == pytest.approx(0.25)


def test_networks_shapes_and_attention_starts_as_identity():
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    for att in (False, True):
        g = ResnetGenerator(ngf=8, blocks=1, attention=att)
        y = g(x)
        assert y.shape == x.shape and y.abs().max() <= 1.0
    sa = SelfAttention(16)
    f = torch.rand(1, 16, 40, 24)  # larger than the 16x16 key grid: keys pooled
    assert torch.equal(sa(f), f)
    with torch.no_grad():
        sa.gamma.fill_(1.0)
    assert not torch.allclose(sa(f), f)
    assert PatchDiscriminator(8)(x).shape == (2, 1, 6, 6)


def test_psnr_ssim_closed_forms():
    rng = np.random.default_rng(0)
    a = rng.integers(20, 200, (48, 64, 3)).astype(np.uint8)
    assert psnr(a, a) == float("inf")
    assert psnr(a, a + 10) == pytest.approx(10 * np.log10(255.0**2 / 100.0))
    assert ssim(a, a) == pytest.approx(1.0)
    # two constant images: SSIM = (2 a b + C1) / (a^2 + b^2 + C1) (structure term C2 / C2 = 1)
    c1 = (0.01 * 255) ** 2
    ca, cb = np.full((32, 32), 100, np.uint8), np.full((32, 32), 150, np.uint8)
    assert ssim(ca, cb) == pytest.approx((2 * 100 * 150 + c1) / (100**2 + 150**2 + c1), rel=1e-9)
    noisy = np.clip(a + rng.normal(0, 25, a.shape), 0, 255).astype(np.uint8)
    assert 0.0 < ssim(a, noisy) < 0.9


def test_mmd_unbiased_hand_computed_case():
    # d = 1, k(u, v) = (u v + 1)^3; X = {0, 1}, Y = {1, 2}:
    # kxx off-diagonal: k(0,1) = 1; kyy: k(1,2) = 27; cross mean: (1 + 1 + 8 + 27) / 4 = 9.25
    # MMD^2 = 1 + 27 - 2 * 9.25 = 9.5
    x, y = np.array([[0.0], [1.0]]), np.array([[1.0], [2.0]])
    assert mmd2_unbiased(x, y) == pytest.approx(9.5)
    assert kid(x, y) == (pytest.approx(9.5), 0.0)


def test_kid_unbiased_near_zero_for_same_distribution_and_positive_for_shift():
    rng = np.random.default_rng(3)
    vals = [mmd2_unbiased(rng.normal(size=(30, 8)), rng.normal(size=(30, 8))) for _ in range(200)]
    se = np.std(vals) / np.sqrt(len(vals))
    assert abs(np.mean(vals)) < 3 * se  # unbiased: expectation 0 (a biased V-statistic would sit well above)
    assert min(vals) < 0 < max(vals)
    far = kid(rng.normal(size=(60, 8)), rng.normal(size=(50, 8)) + 1.0, subsets=10, subset_size=40)[0]
    assert far > 10 * np.std(vals)


def _impulse_centroid_offset(g, h=64, c=20):
    """Centroid of the response to a 2x2 block centred at (2c + 0.5, 2c + 0.5) px, minus that centre, with every
    conv an averaging kernel: a centred architecture gives ~0 (only the borders pull)."""
    for m in g.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.constant_(m.weight, 1.0 / (m.in_channels * m.kernel_size[0] * m.kernel_size[1]))
            nn.init.zeros_(m.bias)
    g.eval()
    x = torch.full((1, 3, h, h), -1.0)
    x[..., 2 * c:2 * c + 2, 2 * c:2 * c + 2] = 1.0
    with torch.no_grad():
        d = (g(x) - g(torch.full_like(x, -1.0))).abs().sum(1)[0]
    ys, xs = torch.meshgrid(torch.arange(h).float(), torch.arange(h).float(), indexing="ij")
    return float((d * xs).sum() / d.sum()) - (2 * c + 0.5), float((d * ys).sum() / d.sum()) - (2 * c + 0.5)


def test_generator_does_not_shift_content():
    # a 3x3 stride-2 encoder with nearest upsampling moved content by 1.4 px in x and y (measured); labels would
    # no longer fit the translated image
    for att in (False, True):
        dx, dy = _impulse_centroid_offset(ResnetGenerator(ngf=8, blocks=1, attention=att))
        assert abs(dx) < 0.15 and abs(dy) < 0.15
