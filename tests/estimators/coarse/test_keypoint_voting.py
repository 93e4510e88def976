import numpy as np
import torch

from partpose.estimators.coarse.voting import ransac_vote, separate_instances


def _field(center, n=400, seed=0, outlier_frac=0.3, noise_deg=1.0, box=(0, 100, 0, 80), noise_seed=None):
    rng = np.random.default_rng(seed)
    pix = np.stack([rng.uniform(box[0], box[1], n), rng.uniform(box[2], box[3], n)], 1)
    if noise_seed is not None:
        rng = np.random.default_rng(noise_seed)
    d = np.asarray(center)[None] - pix
    ang = np.arctan2(d[:, 1], d[:, 0]) + np.radians(noise_deg) * rng.standard_normal(n)
    n_out = int(outlier_frac * n)
    ang[:n_out] = rng.uniform(-np.pi, np.pi, n_out)  # outliers point anywhere
    vec = np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.5, 2.0, (n, 1))  # any length
    return torch.tensor(pix, dtype=torch.float32), torch.tensor(vec, dtype=torch.float32)


def test_voting_recovers_keypoint_with_outliers():
    kps = [(37.3, 21.9), (120.0, -15.0), (50.0, 40.0)]  # inside, outside the pixel box, centre
    pix, _ = _field(kps[0])
    dirs = torch.stack([_field(k, noise_seed=i)[1] for i, k in enumerate(kps)])
    r = ransac_vote(pix, dirs, n_hyp=256, generator=torch.Generator().manual_seed(0))
    err = (r.mean - torch.tensor(kps)).norm(dim=1)
    assert (err < 1.0).all(), err
    assert r.cov.shape == (3, 2, 2)
    ev = torch.linalg.eigvalsh(r.cov)
    assert (ev >= -1e-4).all()
    assert ((r.inlier_ratio > 0.55) & (r.inlier_ratio < 0.8)).all()  # ~70 % inliers


def test_voting_exact_without_noise():
    pix, d = _field((10.0, 60.0), outlier_frac=0.0, noise_deg=0.0)
    r = ransac_vote(pix, d.unsqueeze(0))
    assert torch.allclose(r.mean[0], torch.tensor([10.0, 60.0]), atol=1e-2)


def test_covariance_grows_with_noise():
    pix, d1 = _field((50.0, 40.0), noise_deg=0.5, outlier_frac=0.0)
    _, d2 = _field((50.0, 40.0), noise_deg=4.0, outlier_frac=0.0)
    r1 = ransac_vote(pix, d1.unsqueeze(0), generator=torch.Generator().manual_seed(1))
    r2 = ransac_vote(pix, d2.unsqueeze(0), cos_thresh=0.99, generator=torch.Generator().manual_seed(1))
    assert torch.trace(r2.cov[0]) > torch.trace(r1.cov[0])


def test_separate_two_instances_by_voted_centre():
    pa, da = _field((20.0, 20.0), n=200, outlier_frac=0.05, box=(0, 40, 0, 40), seed=1)
    pb, db = _field((80.0, 60.0), n=150, outlier_frac=0.05, box=(60, 100, 40, 80), seed=2)
    pix, d = torch.cat([pa, pb]), torch.cat([da, db])
    groups = separate_instances(pix, d, max_instances=3, generator=torch.Generator().manual_seed(0))
    assert len(groups) == 2
    a, b = groups
    assert (a < 200).float().mean() > 0.9 and (b >= 200).float().mean() > 0.9
