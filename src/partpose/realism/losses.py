"""CycleGAN losses and seed 000's gradient loss. Images (B, 3, H, W) in [-1, 1]."""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Sobel kernels scaled by 1/8 so a unit step gives a unit response.
_SOBEL_X = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0


def image_gradients(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel Sobel gradients (d/dx, d/dy) of (B, C, H, W), replicate-padded, same shape as ``x``."""
    c = x.shape[1]
    kx = _SOBEL_X.to(x).expand(c, 1, 3, 3)
    ky = _SOBEL_X.t().to(x).expand(c, 1, 3, 3)
    xp = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return F.conv2d(xp, kx, groups=c), F.conv2d(xp, ky, groups=c)


def gradient_loss(x: torch.Tensor, y: torch.Tensor, alpha: float = 1.0) -> torch.Tensor:
    """Seed 000's eq. (1), "Research on Robot Monocular Vision-Based 6DOF Object Positioning and Grasping Approach
    Combined With Image Generation Technology": ``LossT = alpha * |Grad(X) - Grad(Y)|``, X the generator's input,
    Y its output; here the mean absolute difference of the Sobel x and y gradients. 0 for identical images."""
    gx1, gy1 = image_gradients(x)
    gx2, gy2 = image_gradients(y)
    return alpha * 0.5 * ((gx1 - gx2).abs().mean() + (gy1 - gy2).abs().mean())


def cycle_loss(x: torch.Tensor, x_rec: torch.Tensor) -> torch.Tensor:
    """Cycle-consistency ``|F(G(x)) - x|_1`` (mean), "Unpaired Image-to-Image Translation using Cycle-Consistent
    Adversarial Networks" (Zhu et al. 2017), eq. 2."""
    return (x_rec - x).abs().mean()


def lsgan_loss(scores: torch.Tensor, real: bool) -> torch.Tensor:
    """Least-squares GAN loss ("Least Squares Generative Adversarial Networks", Mao et al. 2017), as CycleGAN uses:
    ``mean((D - 1)^2)`` for real targets, ``mean(D^2)`` for fake."""
    return ((scores - 1.0) ** 2).mean() if real else (scores**2).mean()


class ImagePool:
    """History of generated images for the discriminators ("Learning from Simulated and Unsupervised Images through
    Adversarial Training", Shrivastava et al. 2017; CycleGAN keeps 50): half the time a stored image is returned."""

    def __init__(self, size: int = 50, seed: int = 0):
        self.size = size
        self.items: list[torch.Tensor] = []
        self.gen = torch.Generator().manual_seed(seed)

    def query(self, batch: torch.Tensor) -> torch.Tensor:
        out = []
        for im in batch.detach():
            if len(self.items) < self.size:
                self.items.append(im.clone())
                out.append(im)
            elif torch.rand(1, generator=self.gen).item() < 0.5:
                j = int(torch.randint(len(self.items), (1,), generator=self.gen))
                out.append(self.items[j].clone())
                self.items[j] = im.clone()
            else:
                out.append(im)
        return torch.stack(out)
