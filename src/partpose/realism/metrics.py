"""Image-set metrics: PSNR, SSIM (seed 000's Table 1) and KID on EfficientNet-Lite0 features.

Seed 000 reports PSNR/SSIM "between the original images captured by the visual system and the images generated";
its images are unpaired, and it does not say how pairs are formed or which SSIM window it uses. Here: PSNR on
RGB uint8 (peak 255), SSIM with the reference settings of Wang et al. 2004 on grayscale, each averaged over a fixed
pairing of every image of a set with real images (``paired_scores``)."""

from __future__ import annotations

import numpy as np


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    """Peak signal-to-noise ratio ``10 log10(peak^2 / MSE)`` in dB of two same-shape uint8 images (inf if equal)."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0.0 else 10.0 * np.log10(peak**2 / mse)


def _gray(im: np.ndarray) -> np.ndarray:
    im = np.asarray(im, np.float64)
    if im.ndim == 3:  # ITU-R BT.601 luma, as MATLAB rgb2gray
        im = im[..., 0] * 0.299 + im[..., 1] * 0.587 + im[..., 2] * 0.114
    return im


def ssim(a: np.ndarray, b: np.ndarray, peak: float = 255.0) -> float:
    """Mean SSIM, "Image Quality Assessment: From Error Visibility to Structural Similarity" (Wang et al. 2004):
    ``((2 mu_a mu_b + C1)(2 s_ab + C2)) / ((mu_a^2 + mu_b^2 + C1)(s_a^2 + s_b^2 + C2))`` with an 11x11 Gaussian
    window (sigma 1.5), C1 = (0.01 peak)^2, C2 = (0.03 peak)^2, on grayscale (H, W[, 3]) images."""
    import cv2

    x, y = _gray(a), _gray(b)
    if x.shape != y.shape:
        raise ValueError(f"ssim: shapes differ {x.shape} vs {y.shape}")
    c1, c2 = (0.01 * peak) ** 2, (0.03 * peak) ** 2

    def blur(z):
        return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s[5:-5, 5:-5].mean()) if min(s.shape) > 10 else float(s.mean())


def paired_scores(images: list[np.ndarray], real: list[np.ndarray]) -> dict:
    """Mean PSNR / SSIM of image i against real image i mod len(real) (a fixed, reproducible pairing; images of
    different size are resized to the real one's)."""
    import cv2

    if not images or not real:
        raise ValueError("paired_scores: empty image set")
    ps, ss = [], []
    for i, im in enumerate(images):
        r = real[i % len(real)]
        if im.shape != r.shape:
            im = cv2.resize(im, (r.shape[1], r.shape[0]), interpolation=cv2.INTER_AREA)
        ps.append(psnr(im, r))
        ss.append(ssim(im, r))
    return {"psnr_db": float(np.mean(ps)), "ssim": float(np.mean(ss)), "pairs": len(ps)}


def polynomial_kernel(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """KID's kernel ``k(x, y) = (x.y / d + 1)^3`` for (m, d) and (n, d) features -> (m, n)."""
    d = x.shape[1]
    return (x @ y.T / d + 1.0) ** 3


def mmd2_unbiased(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased MMD^2 with the polynomial kernel, "Demystifying MMD GANs" (Binkowski et al. 2018), eq. (3):
    ``1/(m(m-1)) sum_{i!=j} k(x_i,x_j) + 1/(n(n-1)) sum_{i!=j} k(y_i,y_j) - 2/(mn) sum_{i,j} k(x_i,y_j)``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    m, n = len(x), len(y)
    if m < 2 or n < 2:
        raise ValueError("KID needs at least 2 samples per set")
    kxx, kyy, kxy = polynomial_kernel(x, x), polynomial_kernel(y, y), polynomial_kernel(x, y)
    return float((kxx.sum() - np.trace(kxx)) / (m * (m - 1)) + (kyy.sum() - np.trace(kyy)) / (n * (n - 1))
                 - 2.0 * kxy.mean())


def kid(x: np.ndarray, y: np.ndarray, subsets: int = 50, subset_size: int = 100, seed: int = 0) -> tuple[float, float]:
    """Kernel Inception Distance (Binkowski et al. 2018) of feature sets (m, d), (n, d): mean and std of the unbiased
    MMD^2 over ``subsets`` random subsets of min(subset_size, m, n) samples each (without replacement)."""
    rng = np.random.default_rng(seed)
    s = min(subset_size, len(x), len(y))
    if s == len(x) == len(y):
        v = mmd2_unbiased(x, y)
        return v, 0.0
    vals = [mmd2_unbiased(x[rng.choice(len(x), s, replace=False)], y[rng.choice(len(y), s, replace=False)])
            for _ in range(subsets)]
    return float(np.mean(vals)), float(np.std(vals))


class FeatureExtractor:
    """Global-average-pooled last-stage (320-d, stride 32) features of the shared EfficientNet-Lite0 encoder
    (``partpose.models.encoders``, ImageNet weights) for KID, on full (H, W, 3) uint8 RGB images."""

    def __init__(self, max_side: int = 640):
        import torch

        from partpose.models.encoders import INPUT_MEAN, INPUT_STD, build_encoder

        self.torch = torch
        self.net = build_encoder("efficientnet_lite0", pretrained=True, cbam=False).eval()
        self.mean, self.std, self.max_side = INPUT_MEAN, INPUT_STD, max_side

    def __call__(self, images: list[np.ndarray]) -> np.ndarray:
        import cv2

        torch = self.torch
        out = []
        with torch.no_grad():
            for im in images:
                s = self.max_side / max(im.shape[:2])
                if s < 1.0:
                    im = cv2.resize(im, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                t = (torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).float()[None] - self.mean) / self.std
                out.append(self.net(t)[-1].mean(dim=(2, 3))[0].numpy())
        return np.stack(out).astype(np.float64)
