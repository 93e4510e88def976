"""Lazy viewpoint models: the views a pose asks for are rendered then, with the same contours as a full build; a
complete fill is the full build bit for bit; a lazy cache writes nothing until a full ``get``; the view cameras of
all views at once are ``look_at_rotmat``'s."""

import numpy as np
import pytest

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat
from partpose.render.viewpoints import (
    ViewpointCache,
    ViewpointConfig,
    build_viewpoint_model,
    lazy_viewpoint_model,
    load_or_build,
    view_poses,
    viewpoint_model_path,
)

CFG = ViewpointConfig(n_views=48, n_contour=64, n_surface=32, image_px=96, surface_samples=3000)
PER_VIEW = ("contour_pts", "contour_normals", "fg_dist_mm", "bg_dist_mm")
ALL = (*PER_VIEW, "surface_pts", "surface_normals")


def brick(obj_id: int = 3) -> ObjectModel:
    """A 60 x 40 x 20 mm box: every view direction gives another silhouette."""
    import trimesh

    m = trimesh.creation.box(extents=(60.0, 40.0, 20.0))
    v = np.asarray(m.vertices, np.float32)
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       info=compute_model_info(v))


@pytest.fixture(scope="module")
def full():
    m = brick()
    return m, build_viewpoint_model(m, CFG)


def looking_from(direction, dist_mm: float = 500.0) -> Pose:
    """A cam_from_obj pose whose camera sits along ``direction`` from the origin, looking at it."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
    return Pose(look_at_rotmat(d * dist_mm, np.zeros(3), up), d * dist_mm).inverse()


def test_a_lazy_model_renders_the_view_a_pose_asks_for_as_the_full_build_does(full):
    m, ref = full
    lz = lazy_viewpoint_model(m, CFG)
    assert lz.missing == CFG.n_views and not np.any(lz.contour_pts)
    pose = looking_from([0.3, -0.8, 0.5])
    v = lz.closest_view(pose)
    assert v == ref.closest_view(pose)
    built = lz.builder.ready.copy()
    assert built[v] and 1 < built.sum() <= 16 and lz.missing == CFG.n_views - built.sum()
    # the batch is the views nearest to v
    cos = ref.view_dirs @ ref.view_dirs[v]
    assert cos[built].min() >= cos[~built].max() - 1e-6
    for k in PER_VIEW:
        assert np.array_equal(getattr(lz, k)[built], getattr(ref, k)[built]), k
    # surface points: their own draw, from what the view sees (the box's faces towards the camera)
    s = lz.surface_pts[v].astype(np.float64)
    assert np.all(np.abs(s).max(axis=1) <= 30.0 + 1e-3)
    assert np.all((lz.surface_normals[v] @ ref.view_dirs[v]) > 0)
    # asking again renders nothing more
    assert lz.closest_view(pose) == v and np.array_equal(lz.builder.ready, built)


def test_filling_every_view_gives_the_full_build_bit_for_bit(full):
    m, ref = full
    lz = lazy_viewpoint_model(m, CFG)
    lz.closest_view(looking_from([1.0, 0.2, 0.1]))
    lz.closest_view(looking_from([-0.1, 0.1, -1.0]))
    lz.fill()
    assert lz.missing == 0 and lz.builder is None
    for k in ALL:
        assert np.array_equal(getattr(lz, k), getattr(ref, k)), k


def test_a_lazy_cache_writes_nothing_until_a_full_get(tmp_path, monkeypatch, full):
    m, ref = full
    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path))
    said = []
    cache = ViewpointCache(CFG, log=said.append, lazy=True)
    vm = cache.get(m)
    assert vm.missing == CFG.n_views and not any(p.exists() for p in viewpoint_model_path(m, CFG))
    assert "rendered as they are needed" in said[0]
    vm.closest_view(looking_from([0.0, 1.0, 0.3]))
    assert cache.get(m, full=True) is vm and vm.missing == 0
    files = [p for p in viewpoint_model_path(m, CFG) if p.exists()]
    assert len(files) == 1
    back = load_or_build(m, CFG, lazy=True)  # from the file now: complete, not lazy
    assert back.missing == 0
    for k in ALL:
        assert np.array_equal(getattr(back, k), getattr(ref, k)), k


def test_interior_edge_models_are_never_lazy(tmp_path, monkeypatch):
    from dataclasses import replace

    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path))
    cfg = replace(CFG, n_views=8, n_interior=20)
    with pytest.raises(ValueError, match="interior"):
        lazy_viewpoint_model(brick(), cfg)
    assert load_or_build(brick(), cfg, lazy=True).missing == 0  # built in full instead


def test_view_cameras_of_all_views_at_once_are_look_at_rotations():
    from partpose.render.view_build import fibonacci_sphere

    dirs = np.concatenate([fibonacci_sphere(200), [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    centre, dist = np.array([1.0, -2.0, 3.0]), 700.0
    R_oc, eyes, T = view_poses(dirs, centre, dist)
    for d, R, e, Ti in zip(dirs, R_oc, eyes, T, strict=True):
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
        assert np.allclose(e, centre + d * dist)
        assert np.allclose(R, look_at_rotmat(e, centre, up), atol=1e-12)
        assert np.allclose(Ti, Pose(R, e).inverse().matrix, atol=1e-9)
        # the object centre lies on the optical axis, dist mm ahead
        assert np.allclose(Ti[:3, :3] @ centre + Ti[:3, 3], [0.0, 0.0, dist], atol=1e-9)
