"""The per-frame scene of the mask-free search: the table plane (``scene.dominant_plane``: a known plane recovered
under noise and clutter, the same plane from every RANSAC start, the moments kernel against numpy, degenerate
input), the search region's point normals (``scene_kernels.pca_normals``: the eigen solver against numpy, planes
recovered exactly, no mixing across a depth jump) and its voxel averages against a per-cell loop."""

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


def test_smallest_eigenvector_equals_numpy():
    from partpose.estimators.coarse.registration.scene_kernels import _smallest_eigvec

    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(200):
        B = rng.normal(size=(3, 3)) * rng.uniform(0.01, 100.0)
        A = B @ B.T
        w, V = np.linalg.eigh(A)
        if w[1] - w[0] < 1e-6 * max(w[2], 1e-12):
            continue  # (nearly) repeated smallest eigenvalue: the vector is not defined
        n = np.array(_smallest_eigvec(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]))
        assert abs(abs(n @ V[:, 0]) - 1.0) < 1e-6
        checked += 1
    assert checked > 150
    assert _smallest_eigvec(0.0, 0.0, 0.0, 0.0, 0.0, 0.0) == (0.0, 0.0, 0.0)


def _organised_plane(n, d, K, shape=(60, 80)):
    """The organised points (H, W, 3) mm of the plane n . p + d = 0 seen by a pinhole camera ``K``."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], axis=-1)
    return rays * (-d / (rays @ n))[..., None]


def test_pca_normals_of_a_tilted_plane_are_its_normal_towards_the_camera():
    from partpose.estimators.coarse.registration.scene_kernels import pca_normals

    K = np.array([[500.0, 0, 40], [0, 500.0, 30], [0, 0, 1]])
    n = np.array([0.2, -0.3, 0.9])
    n /= np.linalg.norm(n)  # facing away from the camera: the normals must come back as -n
    X = _organised_plane(n, -800.0, K)
    region = np.ones(X.shape[:2], bool)
    region[:, :5] = False  # not in the region: neither computed nor used
    v, u = np.nonzero(region)
    N = pca_normals(X, region, v, u, K[0, 0], 6.0, 3.1, 10.0, 15)
    assert N.shape == (len(v), 3) and len(v) > 0
    assert np.abs(N + n).max() < 1e-6
    # an isolated pixel (no region neighbour within the radius) has no normal
    lone = np.zeros_like(region)
    lone[30, 40] = True
    assert np.all(pca_normals(X, lone, np.array([30]), np.array([40]), K[0, 0], 6.0, 3.1, 10.0, 15) == 0)


def test_pca_normals_do_not_mix_surfaces_across_a_depth_jump():
    from partpose.estimators.coarse.registration.scene_kernels import pca_normals

    K = np.array([[500.0, 0, 40], [0, 500.0, 30], [0, 0, 1]])
    X = _organised_plane(np.array([0.0, 0.0, 1.0]), -800.0, K)  # fronto-parallel, 800 mm
    X[:, 40:] = _organised_plane(np.array([0.0, 0.6, 0.8]), -900.0, K)[:, 40:]  # a tilted one behind it
    region = np.ones(X.shape[:2], bool)
    v, u = np.full(2, 30), np.array([39, 40])  # the two pixels either side of the jump
    N = pca_normals(X, region, v, u, K[0, 0], 6.0, 3.1, 10.0, 15)
    assert np.abs(N[0] - [0, 0, -1]).max() < 1e-6 and np.abs(N[1] + [0, 0.6, 0.8]).max() < 1e-6


def test_voxel_average_equals_a_per_cell_loop():
    from partpose.estimators.coarse.registration.scene import voxel_average

    rng = np.random.default_rng(2)
    P = rng.uniform(-50, 50, (3000, 3)) + [0, 0, 900]
    N = rng.normal(size=(3000, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    Pv, Nv = voxel_average(P, N, 7.0)
    cells = {}
    for p, nn, c in zip(P, N, map(tuple, np.floor((P - P.min(axis=0)) / 7.0).astype(int)), strict=True):
        cells.setdefault(c, []).append((p, nn))
    assert len(Pv) == len(cells) > 100
    want = {tuple(np.round(np.mean([p for p, _ in m], axis=0), 6)): np.sum([q for _, q in m], axis=0) for m in cells.values()}
    for p, nn in zip(Pv, Nv, strict=True):
        s = want[tuple(np.round(p, 6))]
        assert np.allclose(nn, s / np.linalg.norm(s))
    assert voxel_average(np.zeros((0, 3)), np.zeros((0, 3)), 5.0)[0].shape == (0, 3)


def _numpy_normal_map(depth, K, u0, v0):
    """The numpy normal map the compiled ``depth_normals`` replaced (central differences, cross product)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + u0, np.arange(h) + v0)
    z = depth.astype(np.float64)
    P = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=-1)
    du, dv = np.zeros_like(P), np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    ok = z > 0
    ok[:, 1:-1] &= (z[:, 2:] > 0) & (z[:, :-2] > 0)
    ok[1:-1] &= (z[2:] > 0) & (z[:-2] > 0)
    ok[[0, -1]] = False
    ok[:, [0, -1]] = False
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(ok[..., None] & (nn > 0), n / np.maximum(nn, 1e-12), 0.0)
    return n * np.where(n[..., 2:3] > 0, -1.0, 1.0)


def test_compiled_normal_map_equals_numpy_and_a_plane():
    from partpose.estimators.coarse.registration.views import normal_map

    rng = np.random.default_rng(3)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    z = 800 + rng.normal(0, 3, (70, 50)).cumsum(axis=1)
    z[rng.uniform(size=z.shape) < 0.05] = 0  # holes: no normal there or beside them
    got = normal_map(z, K, 100.0, 50.0)
    assert got.shape == (70, 50, 3) and np.array_equal(got, _numpy_normal_map(z, K, 100.0, 50.0))
    assert 0.5 < np.mean(np.any(got != 0, axis=-1)) < 0.9
    n = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
    X = _organised_plane(n, -800.0, K, (40, 60))
    plane = normal_map(X[..., 2], K)
    assert np.abs(plane[1:-1, 1:-1] + n).max() < 1e-9 and np.all(plane[0] == 0)


def test_pca_normals_widen_to_the_radius_where_the_depth_is_sparse():
    from partpose.estimators.coarse.registration.scene_kernels import pca_normals

    K = np.array([[500.0, 0, 40], [0, 500.0, 30], [0, 0, 1]])
    n = np.array([0.1, 0.2, -0.97])
    n /= np.linalg.norm(n)
    X = _organised_plane(n, 800.0, K)
    region = np.zeros(X.shape[:2], bool)
    region[::4, ::4] = True  # every 4th pixel: none within the 6 mm disk (3.75 px here), 8 within 10 mm (6.25 px)
    v, u = np.array([28]), np.array([40])
    N = pca_normals(X, region, v, u, K[0, 0], 6.0, 3.1, 10.0, 15)
    assert np.abs(N[0] - n).max() < 1e-6  # n faces the camera already
    assert np.all(pca_normals(X, region, v, u, K[0, 0], 6.0, 3.1, 10.0, 0) == 0)  # without widening: none
