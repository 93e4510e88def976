"""RANSAC keypoint voting in plain, vectorised torch ("PVNet: Pixel-wise Voting Network for 6DoF Pose
Estimation"). No custom CUDA op; runs where the tensors are (CPU or GPU).

Every object pixel p with predicted unit vector d votes for the line p + a d. A hypothesis is the intersection of
two pixels' lines; its score is the number of pixels whose vector points at it (cosine > ``cos_thresh``). The best
hypothesis is refined by least squares over its inliers, and the keypoint's mean and 2x2 covariance come from all
hypotheses weighted by their inlier counts (PVNet's uncertainty-driven variant).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class VoteResult:
    mean: torch.Tensor  # (K, 2) px
    cov: torch.Tensor  # (K, 2, 2) px^2
    inlier_ratio: torch.Tensor  # (K,) best hypothesis' inlier fraction
    inliers: torch.Tensor  # (K, N) bool


def _line_intersections(p1, d1, p2, d2):
    """Intersections of lines p1 + a d1 and p2 + b d2. Shapes (..., 2). Returns points and a validity mask."""
    # a d1 - b d2 = p2 - p1  ->  [d1, -d2] [a, b]^T = p2 - p1
    det = d1[..., 0] * (-d2[..., 1]) - d1[..., 1] * (-d2[..., 0])
    r = p2 - p1
    a = (r[..., 0] * (-d2[..., 1]) - r[..., 1] * (-d2[..., 0])) / det.where(det.abs() > 1e-6, torch.ones_like(det))
    pts = p1 + a.unsqueeze(-1) * d1
    return pts, det.abs() > 1e-6


def _inliers(hyp, pix, dirs, cos_thresh):
    """hyp (K, H, 2), pix (N, 2), dirs (K, N, 2) unit -> (K, H, N) bool: the pixel's vector points at the hypothesis
    (cosine > ``cos_thresh``). Written as batched matmuls so no (K, H, N, 2) tensor is formed."""
    pd = (pix.unsqueeze(0) * dirs).sum(-1)  # (K, N)
    dot = hyp @ dirs.transpose(1, 2) - pd.unsqueeze(1)  # (v . d) with v = hyp - pix
    v2 = (hyp * hyp).sum(-1, keepdim=True) - 2.0 * (hyp @ pix.T) + (pix * pix).sum(-1)
    return (dot > 0) & (dot * dot > (cos_thresh * cos_thresh) * v2)


def ransac_vote(pix: torch.Tensor, dirs: torch.Tensor, n_hyp: int = 128, cos_thresh: float = 0.99,
                refine_iters: int = 2, generator: torch.Generator | None = None) -> VoteResult:
    """``pix``: (N, 2) pixel positions; ``dirs``: (K, N, 2) predicted vectors (any length) -> per-keypoint vote.

    N >= 2 required. All K keypoints are voted at once: (K, n_hyp, N) work.
    """
    n = pix.shape[0]
    k = dirs.shape[0]
    origin = pix.float().mean(0)
    pix = pix.float() - origin  # centred coordinates keep the float32 matmuls in _inliers precise
    dirs = dirs.float()
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    dev = pix.device
    i1 = torch.randint(0, n, (k, n_hyp), device=dev, generator=generator)
    i2 = torch.randint(0, n, (k, n_hyp), device=dev, generator=generator)
    kk = torch.arange(k, device=dev).unsqueeze(1).expand(k, n_hyp)
    hyp, ok = _line_intersections(pix[i1], dirs[kk, i1], pix[i2], dirs[kk, i2])  # (K, H, 2)
    inl = _inliers(hyp, pix, dirs, cos_thresh)  # (K, H, N)
    counts = inl.sum(-1).float() * ok.float()  # (K, H)
    best = counts.argmax(dim=1)  # (K,)
    ar = torch.arange(k, device=dev)
    best_inl = inl[ar, best]  # (K, N)
    mean = hyp[ar, best]
    # least-squares intersection of the inlier lines: sum_i (I - d d^T)(x - p_i) = 0
    eye = torch.eye(2, device=dev)
    for _ in range(refine_iters):
        w = best_inl.float()  # (K, N)
        A = eye - dirs.unsqueeze(-1) * dirs.unsqueeze(-2)  # (K, N, 2, 2)
        Aw = A * w.view(k, n, 1, 1)
        M = Aw.sum(1)  # (K, 2, 2)
        b = (Aw @ pix.view(1, n, 2, 1)).sum(1).squeeze(-1)  # (K, 2)
        good = (torch.linalg.det(M).abs() > 1e-6) & (w.sum(1) >= 2)
        sol = torch.linalg.solve(M.where(good.view(k, 1, 1), eye.expand(k, 2, 2)), b.unsqueeze(-1)).squeeze(-1)
        mean = torch.where(good.unsqueeze(-1), sol, mean)
        best_inl = _inliers(mean.unsqueeze(1), pix, dirs, cos_thresh).squeeze(1)
    # covariance from count-weighted hypotheses around the mean (hypotheses with few votes dropped)
    wts = counts * (counts >= 0.5 * counts.max(dim=1, keepdim=True).values).float()
    wsum = wts.sum(1).clamp(min=1e-6)
    diff = hyp - mean.unsqueeze(1)
    cov = (wts.view(k, -1, 1, 1) * diff.unsqueeze(-1) * diff.unsqueeze(-2)).sum(1) / wsum.view(k, 1, 1)
    return VoteResult(mean + origin, cov, best_inl.float().mean(1), best_inl)


def separate_instances(pix: torch.Tensor, center_dirs: torch.Tensor, max_instances: int = 3, min_pixels: int = 12,
                       n_hyp: int = 128, cos_thresh: float = 0.99, min_inlier_frac: float = 0.3,
                       generator: torch.Generator | None = None) -> list[torch.Tensor]:
    """Split one class's pixels into instances by their voted centres.

    ``pix`` (N, 2), ``center_dirs`` (N, 2) vectors to the object centre. Repeatedly vote a centre on the pixels
    not yet explained; the first centre is always kept (the class has >= ``min_pixels`` pixels), further ones when
    they gather >= ``min_pixels`` votes and ``min_inlier_frac`` of the remaining pixels; then assign every pixel to
    the centre its vector points at best.
    Returns a list of index tensors (into ``pix``), largest instance first.
    """
    n = pix.shape[0]
    if n < max(min_pixels, 2):
        return []
    d = center_dirs.float() / center_dirs.float().norm(dim=-1, keepdim=True).clamp(min=1e-6)
    remaining = torch.ones(n, dtype=torch.bool, device=pix.device)
    centers = []
    for _ in range(max_instances):
        idx = remaining.nonzero().squeeze(1)
        if idx.numel() < max(min_pixels, 2):
            break
        r = ransac_vote(pix[idx], d[idx].unsqueeze(0), n_hyp=n_hyp, cos_thresh=cos_thresh, refine_iters=1,
                        generator=generator)
        inl_all = _inliers(r.mean.view(1, 1, 2), pix, d.unsqueeze(0), cos_thresh).view(-1)
        got = int((inl_all & remaining).sum())
        if centers and (got < min_pixels or got < min_inlier_frac * idx.numel()):
            break  # a further instance needs its own well-supported centre
        if not centers and got < 3:
            break
        centers.append(r.mean[0])
        remaining &= ~inl_all
    if not centers:
        return []
    c = torch.stack(centers)  # (C, 2)
    v = c.unsqueeze(1) - pix.float().unsqueeze(0)  # (C, N, 2)
    cos = (v * d.unsqueeze(0)).sum(-1) / v.norm(dim=-1).clamp(min=1e-6)
    assign = cos.argmax(0)
    groups = [(assign == i).nonzero().squeeze(1) for i in range(len(centers))]
    groups = [g for g in groups if g.numel() >= min_pixels]
    return sorted(groups, key=lambda g: -g.numel())
