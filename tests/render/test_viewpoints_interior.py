"""Interior edge points of the sparse viewpoint model (``ViewpointConfig.n_interior``): where they lie on a render
from the view they were taken from, what they leave unchanged, and the cache key."""

from pathlib import Path

import numpy as np
import pytest

from partpose.data.catalog import Catalog
from partpose.estimators.refine.edges import EdgeConfig, image_gradients, measure_edges, projected_interior
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat
from partpose.render.viewpoints import SparseViewpointModel, ViewpointConfig, build_viewpoint_model, model_digest

MODELS = Path(__file__).resolve().parents[2] / "examples" / "lmo_mini" / "models"
OBJ = 10  # the egg box: creases and inner occluding contours
N_VIEWS = 24


@pytest.fixture(scope="module")
def models():
    cat = Catalog.from_dir(MODELS)
    # the full mesh, as the interior model renders it (render_faces is not used with interior edges)
    plain = build_viewpoint_model(cat[OBJ], ViewpointConfig(n_views=N_VIEWS, render_faces=0))
    inner = build_viewpoint_model(cat[OBJ], ViewpointConfig(n_views=N_VIEWS, n_interior=100))
    return cat, plain, inner


def test_interior_points_leave_the_rest_of_the_model_unchanged(models, tmp_path):
    _, plain, inner = models
    assert plain.interior_pts is None
    for name in ("contour_pts", "contour_normals", "fg_dist_mm", "bg_dist_mm", "surface_pts", "surface_normals"):
        assert np.array_equal(getattr(plain, name), getattr(inner, name)), name
    assert inner.interior_pts.shape == (N_VIEWS, 100, 3) and inner.interior_count.shape == (N_VIEWS,)
    assert (inner.interior_count > 20).mean() > 0.8  # the egg box has edges inside its outline from most sides
    n = np.linalg.norm(inner.interior_normals, axis=2)
    assert np.allclose(n[inner.interior_count > 0], 1.0, atol=1e-4)
    # across the edge in the view's image plane: perpendicular to the view direction
    assert np.abs(np.einsum("vej,vj->ve", inner.interior_normals, inner.view_dirs)).max() < 1e-3
    inner.save(tmp_path / "m.npz")
    back = SparseViewpointModel.load(tmp_path / "m.npz")
    assert np.array_equal(back.interior_pts, inner.interior_pts) and np.array_equal(back.interior_count,
                                                                                    inner.interior_count)
    plain.save(tmp_path / "p.npz")
    assert SparseViewpointModel.load(tmp_path / "p.npz").interior_pts is None


def test_cache_key_of_models_without_interior_edges_is_unchanged(models):
    """Adding the option must not rebuild everyone's cached models: without interior edges the key ignores the
    interior settings; with them it depends on them."""
    cat, _, _ = models
    m = cat[OBJ]
    assert model_digest(m, ViewpointConfig()) == model_digest(m, ViewpointConfig(interior_crease_deg=10.0))
    assert model_digest(m, ViewpointConfig()) != model_digest(m, ViewpointConfig(n_interior=100))
    assert model_digest(m, ViewpointConfig(n_interior=100)) != model_digest(
        m, ViewpointConfig(n_interior=100, interior_crease_deg=10.0))


def test_interior_points_lie_on_edges_of_a_render_from_their_view(models):
    """Rendered (flat-lit) from exactly one of the model's views, the interior points project onto image edges:
    the edge found along each point's normal is within half a pixel for most."""
    from partpose.render import Renderer
    from partpose.render.lighting import Lighting

    cat, _, inner = models
    m = cat[OBJ]
    v = int(np.argmax(inner.interior_count))
    d = inner.view_dirs[v].astype(np.float64)
    S, dist = 256, 8.0 * m.diameter
    f = 0.8 * S * dist / m.diameter  # the build's camera
    K = np.array([[f, 0, S / 2 - 0.5], [0, f, S / 2 - 0.5], [0, 0, 1.0]])
    eye = inner.centre + d * dist
    up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
    pose = Pose(look_at_rotmat(eye, inner.centre, up), eye).inverse()
    r = Renderer(S, S)
    r.add_model(m)
    img = r.render([(OBJ, pose)], Camera(K, S, S), lights=Lighting(ambient=1.0, lights=[]),
                   background=np.full((S, S, 3), 110, np.uint8)).rgb
    r.release()
    assert inner.closest_view(pose) == v
    X, uv, n2 = projected_interior(inner, pose, K)
    assert len(uv) == inner.interior_count[v] > 20
    meas = measure_edges(image_gradients(img), uv, n2, 1.0, config=EdgeConfig(min_search_px=3, min_grad=5))
    assert meas.valid.mean() > 0.5
    assert np.median(np.abs(meas.offset_px[meas.valid])) < 0.5  # measured: 78 % found, median 0.27 px
