"""Sparse viewpoint model: a sphere's model against its closed form, the line-length march against testing every
step, the cache key, and damaged cache files (rebuilt, never used)."""

import numpy as np
import pytest

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.render.view_kernels import march
from partpose.render.viewpoints import (
    FORMAT_VERSION,
    SparseViewpointModel,
    ViewpointConfig,
    build_viewpoint_model,
    load_or_build,
    model_digest,
    viewpoint_model_path,
)

R_MM = 50.0
CFG = ViewpointConfig(n_views=32)


def sphere(obj_id: int = 7) -> ObjectModel:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=R_MM)  # 5120 faces: chords within 0.03 mm of the sphere
    v = np.asarray(m.vertices, np.float32)
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       info=compute_model_info(v, diameter=2 * R_MM))


@pytest.fixture(scope="module")
def sphere_model():
    m = sphere()
    return m, build_viewpoint_model(m, CFG)


def test_sphere_contour_is_the_rim_circle(sphere_model):
    """Seen from distance D, a sphere's silhouette is a circle of radius f R / sqrt(D^2 - R^2) px around the image
    centre. The contour points are on the sphere (the depth of their pixel), their pixels are the silhouette's
    boundary pixel centres resampled (within 1.5 px inside the circle, most within one), their normals point
    outwards across the view direction, the inward lines cross the disc and the outward ones never meet it again."""
    from partpose.render.viewpoints import view_poses

    m, vm = sphere_model
    S = CFG.image_px
    D = CFG.distance_frac_d * m.diameter
    f = 0.8 * S * D / m.diameter
    r_img = f * R_MM / np.sqrt(D**2 - R_MM**2)
    p = vm.contour_pts.astype(np.float64) - vm.centre
    # on the sphere: the depth of the nearest pixel at a point between pixel centres, where the surface grazes
    # the ray (measured p99 0.19 mm, 0.4 render px)
    assert np.percentile(np.abs(np.linalg.norm(p, axis=-1) - R_MM), 99) < 0.3
    R_oc, eyes, _ = view_poses(vm.view_dirs.astype(np.float64), vm.centre, D)
    pc = np.einsum("vnj,vjk->vnk", vm.contour_pts.astype(np.float64) - eyes[:, None], R_oc)  # camera frames
    r = np.linalg.norm(pc[..., :2] / pc[..., 2:3] * f, axis=-1)  # px from the image centre
    assert (r_img - r).min() > -0.1 and (r_img - r).max() < 1.5 and np.median(r_img - r) < 1.0
    d = vm.view_dirs.astype(np.float64)[:, None, :]
    radial = p - (p * d).sum(-1)[..., None] * d
    n = vm.contour_normals.astype(np.float64)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    assert np.abs((n * d).sum(-1)).max() < 1e-5
    assert ((n * radial).sum(-1) / np.linalg.norm(radial, axis=-1)).min() > 0.97  # outward, within ~14 deg
    px_per_mm = f / pc[..., 2]
    assert np.abs(vm.fg_dist_mm * px_per_mm - 2 * r).max() < 2.5
    assert np.allclose(vm.bg_dist_mm * px_per_mm, S, rtol=1e-5)  # never: the image edge's S px


def test_sphere_surface_points_are_visible(sphere_model):
    """Surface points lie on the sphere, on the side facing the camera, with outward normals; no two repeat."""
    _, vm = sphere_model
    D = CFG.distance_frac_d * 2 * R_MM
    p = vm.surface_pts.astype(np.float64) - vm.centre
    assert np.abs(np.linalg.norm(p, axis=-1) - R_MM).max() < 0.1
    along = (p * vm.view_dirs[:, None, :]).sum(-1)
    assert along.min() > R_MM**2 / D - 0.5  # in front of the rim
    n = vm.surface_normals.astype(np.float64)
    assert ((n * p).sum(-1) / R_MM).min() > 0.99
    assert all(len(np.unique(s, axis=0)) == CFG.n_surface for s in vm.surface_pts)  # M of ~15000 visible: no repeats


def test_march_gives_the_first_step_of_testing_them_all():
    """``march`` (a compiled loop that stops lines leaving the wanted pixels' box) against testing every step of
    every line, on random blobs with holes and lines from random starts (inside and outside the image) in random
    directions, both signs."""
    import cv2

    rng = np.random.default_rng(3)
    S, B, N = 64, 6, 150
    mask = np.zeros((B, S, S), np.uint8)
    for b in range(B):
        for _ in range(5):
            c = tuple(int(x) for x in rng.integers(8, S - 8, 2))
            cv2.circle(mask[b], c, int(rng.integers(2, 12)), int(rng.integers(0, 2)), -1)
    mask[0, :, :3] = 1  # a silhouette touching the image edge
    mask[B - 1] = 0  # a view with no silhouette
    mask[1] = 0
    mask[1, 28:36, 28:36] = 1  # a small one in the middle: starts far outside the silhouettes' box
    pix = rng.uniform(-8.0, S + 8.0, (B, N, 2))
    a = rng.uniform(0, 2 * np.pi, (B, N))
    nrm2 = np.stack([np.cos(a), np.sin(a)], axis=-1)
    nrm2[:, :10] = [[1.0, 0.0]]  # axis-aligned lines
    nrm2[:, 10:20] = [[np.sqrt(0.5), -np.sqrt(0.5)]]
    k = np.arange(1, S)[None, :, None]
    for sign, want in ((-1.0, 0), (1.0, 1), (1.0, 0), (-1.0, 1)):
        got = march(mask, pix, nrm2, sign, want)
        alone = march(mask[1:2], pix[1:2], nrm2[1:2], sign, want)[0]  # its batch's box: the small square's
        for b in range(B):
            q = np.round(pix[b][:, None, :] + sign * k * nrm2[b][:, None, :]).astype(int)
            off = (q[..., 0] < 0) | (q[..., 0] >= S) | (q[..., 1] < 0) | (q[..., 1] >= S)
            val = mask[b][np.clip(q[..., 1], 0, S - 1), np.clip(q[..., 0], 0, S - 1)]
            hit = (val == want) & ~off
            ref = np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, S)
            assert np.array_equal(got[b], ref), (sign, want, b)
            if b == 1:
                assert np.array_equal(alone, ref), (sign, want)
                assert (ref < S).sum() > 10  # some lines do meet it


def test_cache_key_follows_the_content():
    m = sphere()
    key = model_digest(m, CFG)
    assert key != model_digest(m, ViewpointConfig(n_views=64))
    assert key != model_digest(m, ViewpointConfig(n_views=32, render_faces=1000))
    m2 = sphere()
    m2.vertices[0] += 0.1
    assert key != model_digest(m2, CFG)
    assert FORMAT_VERSION >= 3  # the FORMAT 2 files (another surface-point draw) are not read


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong_shape", "nan", "other_part"])
def test_a_damaged_cache_file_is_rebuilt_not_used(tmp_path, monkeypatch, sphere_model, damage):
    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path))
    m, good = sphere_model
    (path,) = viewpoint_model_path(m, CFG)
    good.save(path)
    if damage == "garbage":
        path.write_bytes(b"not a zip file at all" * 10)
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        bad = SparseViewpointModel.load(path)
        if damage == "wrong_shape":
            bad.contour_pts = bad.contour_pts[:, :10]
        elif damage == "nan":
            bad.surface_pts[3, 5, 0] = np.nan
        else:
            bad.obj_id = 99
        bad.save(path)
    msgs = []
    vm = load_or_build(m, CFG, log=msgs.append)
    assert len(msgs) == 1 and "unusable" in msgs[0]  # it was rebuilt, and said why
    for name in ("contour_pts", "contour_normals", "fg_dist_mm", "bg_dist_mm", "surface_pts", "surface_normals"):
        assert np.array_equal(getattr(vm, name), getattr(good, name)), name
    back = SparseViewpointModel.load(path)  # the damaged file was replaced
    assert np.array_equal(back.contour_pts, good.contour_pts) and back.obj_id == m.obj_id
    msgs.clear()
    load_or_build(m, CFG, log=msgs.append)
    assert msgs == []  # now read from the cache


def test_a_cache_file_of_another_format_version_is_rebuilt(tmp_path, monkeypatch, sphere_model):
    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path))
    m, good = sphere_model
    (path,) = viewpoint_model_path(m, CFG)
    good.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["version"] = np.array(FORMAT_VERSION - 1)
    np.savez_compressed(path, **arrays)
    msgs = []
    load_or_build(m, CFG, log=msgs.append)
    assert len(msgs) == 1 and "format" in msgs[0]


def test_a_renderer_that_drew_before_a_build_draws_the_same_after_it():
    """A build makes its own GL context current; the caller's is made current again afterwards (before, a
    ``Renderer`` used across a first-use build, e.g. in the service, drew into a released context)."""
    from partpose.geometry.camera import Camera
    from partpose.geometry.pose import Pose
    from partpose.render import Renderer

    m = sphere()
    cam = Camera(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), 320, 240)
    pose = Pose(np.eye(3), np.array([10.0, -5.0, 600.0]))
    r = Renderer(320, 240)
    r.add_model(m)
    before = r.render_depth([(m.obj_id, pose)], cam)
    build_viewpoint_model(m, ViewpointConfig(n_views=16))
    after = r.render_depth([(m.obj_id, pose)], cam)
    r.release()
    assert (before > 0).sum() > 1000 and np.array_equal(before, after)


def test_culling_the_far_side_of_a_closed_mesh_changes_no_pixel():
    """``front_winding`` tells which side faces the camera (outward or inward wound); drawing that side alone gives
    the masks of drawing both; an open mesh is drawn two-sided."""
    from partpose.render.viewpoints import _DepthBatch, front_winding, view_poses

    m = sphere()
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    assert front_winding(v, f) == "cw" and front_winding(v, f[:, ::-1]) == "ccw"
    assert front_winding(v, f[:-10]) is None  # a hole
    S, D = 128, 800.0
    fl = 0.8 * S * D / m.diameter
    K = np.array([[fl, 0, S / 2 - 0.5], [0, fl, S / 2 - 0.5], [0, 0, 1.0]])
    _, _, T = view_poses(np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -1.0, 0.0]]), np.zeros(3), D)
    out = []
    for faces, front in ((f, None), (f, "cw"), (f[:, ::-1], "ccw")):
        g = _DepthBatch(v, faces, S, batch=4, front=front)
        out.append(g.render(T, K))
        g.release()
    assert (out[0] > 0).sum() > 3 * 0.5 * np.pi * (0.4 * S) ** 2  # three discs of ~0.4 S radius
    for o in out[1:]:
        assert np.array_equal(o > 0, out[0] > 0) and np.abs(o - out[0]).max() < 1e-3


@pytest.mark.parametrize("n", [1000, 2000])
def test_view_spacing_is_that_of_a_hexagonal_cover(n):
    """The consumers take the view closest to the pose's viewing direction, so the sphere's covering radius bounds
    how far that view is. ``n`` views tile 4 pi / n sr each; regular hexagons of that area have circumradius
    sqrt(8 pi / (3 sqrt 3 n)) (1000 views: 3.98 deg, 2000: 2.82 deg); the Fibonacci sphere's is within 1.25x of it
    (measured 1.23x, 1.20x over 200k random directions), and no two views are closer than 1.35x the hexagon's."""
    from partpose.render.viewpoints import fibonacci_sphere

    d = fibonacci_sphere(n)
    q = np.random.default_rng(0).normal(size=(50000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    far = np.degrees(np.arccos(np.clip((q @ d.T).max(axis=1), -1, 1))).max()
    hex_r = np.degrees(np.sqrt(8 * np.pi / (3 * np.sqrt(3) * n)))
    assert hex_r * 1.1 < far < hex_r * 1.25
    g = d @ d.T
    np.fill_diagonal(g, -1)
    assert np.degrees(np.arccos(g.max())) > 1.35 * hex_r


def test_contour_resampling_of_a_square_is_equally_spaced_with_its_tangents():
    """``view_kernels.resample_closed``: a 40 px square traced corner to corner -> points every 160 / n px along its
    perimeter (starting half a spacing in), tangents along the sides mid-side and, 5 px from a corner, from the points
    15 px either side: (20, -10) / |.| at (5, 0)."""
    from partpose.render.view_kernels import resample_closed

    side = np.arange(40.0)
    poly = np.concatenate([np.stack([side, np.zeros(40)], 1), np.stack([np.full(40, 40.0), side], 1),
                           np.stack([40.0 - side, np.full(40, 40.0)], 1), np.stack([np.zeros(40), 40.0 - side], 1)])
    pts, tan = resample_closed(poly, 16)  # 10 px apart
    assert pts.shape == (16, 2) and np.allclose(pts[:4], [[5, 0], [15, 0], [25, 0], [35, 0]])
    assert np.allclose(pts[4:8], [[40, 5], [40, 15], [40, 25], [40, 35]]) and np.allclose(pts[-1], [0, 5])
    assert np.allclose(tan[[1, 2]], [1, 0]) and np.allclose(tan[[5, 6]], [0, 1]) and np.allclose(tan[[9, 10]], [-1, 0])
    assert np.allclose(tan[0], np.array([20.0, -10.0]) / np.sqrt(500.0))
    assert np.allclose(np.linalg.norm(tan, axis=1), 1.0)
