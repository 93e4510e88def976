"""The table plane of the mask-free search (``scene.dominant_plane``): a known plane recovered under noise and
clutter, the same plane from every RANSAC start, the moments kernel against numpy, and degenerate input."""

import numpy as np
import pytest

from partpose.estimators.coarse.registration.scene import dominant_plane
from partpose.estimators.coarse.registration.scene_kernels import tukey_plane_moments


def _table_scene(seed=0, n_table=20000, n_clutter=8000, sigma_mm=2.0):
    """A tilted table (n . p + d = 0, 1 m away) with Gaussian depth noise, boxes of clutter standing on it and a
    wall behind it; returns (points, n, d)."""
    rng = np.random.default_rng(seed)
    n = np.array([0.05, -0.45, -0.89])
    n /= np.linalg.norm(n)
    d = 950.0
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    centre = -d * n
    uv = rng.uniform(-400, 400, (n_table, 2))
    table = centre + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, sigma_mm, (n_table, 1)) * n
    uvh = np.column_stack([rng.uniform(-150, 150, (n_clutter, 2)), rng.uniform(10, 120, n_clutter)])
    clutter = centre + uvh[:, :1] * a + uvh[:, 1:2] * b + uvh[:, 2:] * n  # above the table (camera side)
    wall = np.column_stack([rng.uniform(-600, 600, 3000), rng.uniform(-500, 0, 3000), np.full(3000, 1600.0)])
    return np.vstack([table, clutter, wall]), n, d


def test_a_known_plane_is_recovered_under_noise_and_clutter():
    pts, n, d = _table_scene()
    (n2, d2), inl = dominant_plane(pts, 8.0)
    if n2 @ n < 0:
        n2, d2 = -n2, -d2
    assert np.degrees(np.arccos(min(1.0, n2 @ n))) < 0.1
    assert abs(d2 - d) < 0.5
    # the table's points are the inliers (2 mm noise, 8 mm band: all but a few 4-sigma ones), no clutter point
    assert 19900 <= len(inl) and inl.max() < 20000


def test_every_ransac_start_reaches_the_same_plane():
    pts, _, _ = _table_scene(seed=3)
    planes = []
    for seed in range(5):
        (n2, d2), _ = dominant_plane(pts, 8.0, seed=seed)
        s = 1.0 if n2[2] < 0 else -1.0
        planes.append(np.r_[s * n2, s * d2])
    planes = np.array(planes)
    assert len(planes) == 5
    assert np.abs(planes[:, :3] - planes[0, :3]).max() < 1e-4 and np.abs(planes[:, 3] - planes[0, 3]).max() < 0.05


def test_tukey_moments_equal_numpy():
    rng = np.random.default_rng(1)
    P = rng.normal(0, 30, (500, 3)) + [0, 0, 1000]
    n, d, c = np.array([0.0, 0.0, -1.0]), 1000.0, 25.0
    o = P.mean(axis=0)
    sw, s, S = tukey_plane_moments(P, o, n, d, c)
    r = (P @ n + d) / c
    w = np.where(np.abs(r) < 1, (1 - r * r) ** 2, 0.0)
    X = P - o
    assert sw == pytest.approx(w.sum()) and np.allclose(s, w @ X) and np.allclose(S, (X * w[:, None]).T @ X)


def test_too_few_or_collinear_points_give_no_plane():
    (n, d), inl = dominant_plane(np.zeros((2, 3)), 8.0)
    assert len(inl) == 0 and np.allclose(n, [0, 0, 1])
    line = np.column_stack([np.arange(50.0), np.zeros(50), np.full(50, 900.0)])
    (_, _), inl = dominant_plane(line, 8.0)
    assert len(inl) == 0
