"""Edge term of the refiner (``estimators/refine/edges.py``): sub-pixel edge measurements on synthetic and rendered images,
the Gauss-Newton block, and the refiner driven by edges alone. Renders are flat-lit (ambient 1, no light): the
default point light at the camera darkens the rim of the part, a shading edge ~1.3 px inside the silhouette that
is stronger than the silhouette's own edge on the grey background."""

from pathlib import Path

import numpy as np
import pytest
from test_refine_verify import CAM, GT, OBJ, K, add_mm, perturbed  # the refiner tests' part, camera and pose

from partpose.data.catalog import Catalog
from partpose.estimators.base import Observation
from partpose.estimators.common.contour import LineConfig, measure_lines, projected_contour
from partpose.estimators.refine.edges import EdgeConfig, edge_system, image_gradients, measure_edges, side_contrast
from partpose.estimators.refine.region import RefineConfig, RegionRefiner
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.render.viewpoints import ViewpointConfig

MODELS = Path(__file__).resolve().parents[3] / "examples" / "lmo_mini" / "models"
VIEWS = ViewpointConfig(n_views=300)
SHIFT_PX = np.array([0.6, -0.35])  # image-plane shift of the second render


def step_image(x_edge: float, left=200.0, right=60.0, h=60, w=200) -> np.ndarray:
    """A vertical step edge at ``x_edge`` (pixel centres at integers), anti-aliased by pixel coverage."""
    x = np.arange(w)
    cover = np.clip(x_edge - (x - 0.5), 0.0, 1.0)  # fraction of pixel x left of the edge
    row = right + (left - right) * cover
    return np.repeat(np.tile(row[None, :], (h, 1))[..., None], 3, axis=2).round().astype(np.uint8)


def test_a_step_edge_is_found_to_a_tenth_of_a_pixel():
    x_edge = 100.3
    g = image_gradients(step_image(x_edge))
    ys = np.arange(20.0, 40.0)
    # lines from either side of the edge, one slanted (|n . g| / |g| = 0.8, at the threshold), one nearly along it
    centres = np.concatenate([np.stack([np.full(20, 97.0), ys], 1), np.stack([np.full(20, 103.0), ys], 1),
                              np.stack([np.full(20, 98.0), ys], 1), np.stack([np.full(20, 98.0), ys], 1)])
    normals = np.concatenate([np.tile([1.0, 0.0], (20, 1)), np.tile([-1.0, 0.0], (20, 1)),
                              np.tile([0.8, 0.6], (20, 1)), np.tile([0.6, 0.8], (20, 1))])
    m = measure_edges(g, centres, normals, 1.0, config=EdgeConfig(min_cos=0.79))
    assert m.valid[:60].all() and not m.valid[60:].any()  # the last lines cross the edge at 53 deg: refused
    assert np.abs(m.offset_px[:20] - (x_edge - 97.0)).max() < 0.1
    assert np.abs(m.offset_px[20:40] - (103.0 - x_edge)).max() < 0.1
    assert np.abs(m.offset_px[40:60] - (x_edge - 98.0) / 0.8).max() < 0.15
    assert (m.strength[:20] > 30).all()  # a 140-level step: ~70 grey levels / px at its centre


def test_side_contrast_prefers_the_silhouette_to_an_edge_inside_the_part():
    """A red part on a blue background with a strong brightness edge inside it (a dark red rim 4 px wide): the
    strongest gradient is the rim's inner edge; with the region posteriors the silhouette's is chosen."""
    img = np.zeros((60, 200, 3), np.uint8)
    img[:, :100] = (250, 60, 60)  # bright red interior (grey 116)
    img[:, 96:100] = (60, 5, 5)  # dark red rim (grey 21)
    img[:, 100:] = (40, 40, 160)  # blue background (grey 54): the silhouette is the weaker edge
    ys = np.arange(20.0, 40.0)
    centres = np.stack([np.full(20, 100.5), ys], 1)  # 1 px outside the silhouette (x = 99.5)
    normals = np.tile([1.0, 0.0], (20, 1))
    g = image_gradients(img)
    meas = measure_lines(img, centres, normals, 1.0, LineConfig(alpha=0.36))
    plain = measure_edges(g, centres, normals, 1.0, config=EdgeConfig(min_search_px=7))
    aware = measure_edges(g, centres, normals, 1.0, config=EdgeConfig(min_search_px=7, min_contrast=0.4),
                          region_pf=meas.pf, region_step_px=1.0)
    assert plain.valid.all() and aware.valid.all()
    assert np.abs(plain.offset_px + 5.0).max() < 0.2  # the rim's inner edge at x = 95.5
    assert np.abs(aware.offset_px + 1.0).max() < 0.2  # the silhouette at x = 99.5
    con = side_contrast(meas.pf, np.array([[-1.0, -5.0]] * 20), 1.0, 3.0)
    assert (con[:, 0] > 0.5).all() and (np.abs(con[:, 1]) < 0.2).all()


def test_edge_system_solves_a_known_image_shift():
    """Contour points on a circle at 700 mm, edges found shifted by (1.5, -0.8) px: the Gauss-Newton step is the
    translation across the ray that makes that shift."""
    ang = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    X = np.stack([40 * np.cos(ang), 40 * np.sin(ang), np.full_like(ang, 700.0)], 1)
    n2 = np.stack([np.cos(ang), np.sin(ang)], 1)
    du = np.array([1.5, -0.8])
    from partpose.estimators.refine.edges import EdgeMeasurements

    m = EdgeMeasurements(n2 @ du, np.full(90, 0.25), np.ones(90, bool), np.full(90, 50.0))
    H, b, n = edge_system(X, n2, m, np.array([0.0, 0.0, 700.0]), K[0, 0], K[1, 1], tukey_px=4.0)
    assert n == 90
    H += np.eye(6) * 1e-6  # rotation about the ray and the distance are not seen by a shift-only fit
    d = np.linalg.lstsq(H, b, rcond=None)[0]
    assert np.allclose(d[3:5], du * 700.0 / np.array([K[0, 0], K[1, 1]]), rtol=0.05)
    far = EdgeMeasurements(n2 @ (du * 10), np.full(90, 0.25), np.ones(90, bool), np.full(90, 50.0))
    n_far = edge_system(X, n2, far, np.array([0.0, 0.0, 700.0]), K[0, 0], K[1, 1], tukey_px=4.0)[2]
    assert n_far == int(np.sum(np.abs(n2 @ (du * 10)) < 4.0)) < 20  # Tukey: residuals beyond 4 px weigh 0


@pytest.fixture(scope="module")
def flat_scene(tmp_path_factory):
    """The cat rendered flat-lit on grey noise at GT and shifted by SHIFT_PX; 4x super-sampled (anti-aliased
    edges) for the sub-pixel test, plain for the refiner. Rendered before the viewpoint model is built (one
    renderer at a time)."""
    import os

    import cv2

    from partpose.render import Renderer
    from partpose.render.lighting import Lighting

    os.environ["PARTPOSE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    cat = Catalog.from_dir(MODELS)
    flat = Lighting(ambient=1.0, lights=[])
    S = 4
    K4 = K.copy()
    K4[:2, :2] *= S
    K4[:2, 2] = (K[:2, 2] + 0.5) * S - 0.5
    r = Renderer(640 * S, 480 * S)
    r.add_model(cat[OBJ])
    dt = np.array([SHIFT_PX[0] * GT.t[2] / K[0, 0], SHIFT_PX[1] * GT.t[2] / K[1, 1], 0.0])
    grey = np.full((480 * S, 640 * S, 3), 110, np.uint8)
    aa = [cv2.resize(r.render([(OBJ, p)], Camera(K4, 640 * S, 480 * S), lights=flat, background=grey).rgb,
                     (640, 480), interpolation=cv2.INTER_AREA) for p in (GT, Pose(GT.R, GT.t + dt))]
    r.release()
    r = Renderer(640, 480)
    r.add_model(cat[OBJ])
    rng = np.random.default_rng(0)
    bg = np.clip(rng.normal(110, 25, (480, 640, 3)), 0, 255).astype(np.uint8)
    rgb = r.render([(OBJ, GT)], CAM, lights=flat, background=bg).rgb
    r.release()
    yield cat, aa, rgb
    os.environ.pop("PARTPOSE_CACHE", None)


def test_a_rendered_edge_shifted_by_a_known_sub_pixel_amount_is_found(flat_scene):
    cat, (at_gt, shifted), _ = flat_scene
    vm = RegionRefiner(RefineConfig(viewpoints=VIEWS)).viewpoint_model(cat, OBJ)
    outset = 0.5 * vm.diameter_mm / (0.8 * VIEWS.image_px)  # the model's contour: boundary-pixel centres
    _, uv, n2, fg, bg, _ = projected_contour(vm, GT, K, outset)
    expect = n2 @ SHIFT_PX
    m0 = measure_edges(image_gradients(at_gt), uv, n2, 1.0, fg_len_px=fg, bg_len_px=bg)
    m1 = measure_edges(image_gradients(shifted), uv, n2, 1.0, fg_len_px=fg, bg_len_px=bg)
    both = m0.valid & m1.valid
    assert both.sum() >= 120  # of 200 lines (some cross the grey-on-grey parts of the cat)
    moved = m1.offset_px[both] - m0.offset_px[both]  # the measured shift of each line's edge (measured 0.06 px)
    assert np.median(np.abs(moved - expect[both])) < 0.2
    assert np.quantile(np.abs(moved - expect[both]), 0.8) < 0.3
    err = m1.offset_px[m1.valid] - expect[m1.valid]  # absolute: edge to the model's (outset) contour, 0.18 px
    assert np.median(np.abs(err)) < 0.3


def test_the_edge_term_alone_recovers_a_pose_on_a_render(flat_scene):
    """Region term off, edges only, RGB: from 10 deg / 10 mm to < 1 mm ADD (measured 0.82 mm; the region term
    alone on the same image: 1.18 mm with the same contour outset, 7.1 mm without it)."""
    cat, _, rgb = flat_scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS, region_weight=0.0, edge_weight=1.0, contour_outset_px=0.5))
    start = perturbed(10, 10)
    assert add_mm(cat, start) > 10
    p, info = ref.refine_pose(Observation(rgb, CAM), ref.viewpoint_model(cat, OBJ), start)
    assert info["edges"] > 100 and info["lines"] == 0
    assert add_mm(cat, p) < 1.0


def test_edge_weight_zero_is_the_region_refiner(flat_scene):
    """edge_weight 0 (the default): the same pose to the last bit whatever the edge settings; > 0 changes it."""
    cat, _, rgb = flat_scene
    obs = Observation(rgb, CAM)
    start = perturbed(10, 10)
    base = RegionRefiner(RefineConfig(viewpoints=VIEWS))
    vm = base.viewpoint_model(cat, OBJ)
    p0, _ = base.refine_pose(obs, vm, start)
    off = RegionRefiner(RefineConfig(viewpoints=VIEWS, edge_weight=(0.0, 0.0, 0.0, 0.0),
                                     edges=EdgeConfig(colour=True, min_contrast=0.4, search_frac=1.0)))
    p1, info = off.refine_pose(obs, vm, start)
    assert np.array_equal(p0.R, p1.R) and np.array_equal(p0.t, p1.t) and "edges" not in info
    on = RegionRefiner(RefineConfig(viewpoints=VIEWS, edge_weight=1.0))
    p2, info2 = on.refine_pose(obs, vm, start)
    assert info2["edges"] > 0 and np.abs(p2.t - p0.t).max() > 1e-3


def test_the_edge_option_refines_a_render(flat_scene):
    """``EDGE_OPTION`` (edges at every scale beside the region term) on the flat-lit render, RGB, from 10 deg /
    10 mm: closer than the region term alone (measured 5.1 vs 7.1 mm ADD, both mostly the distance: the model's
    contour lies ~0.3 px inside the silhouette, ``contour_outset_px`` is off)."""
    from partpose.estimators.refine.region import EDGE_OPTION

    cat, _, rgb = flat_scene
    obs, start = Observation(rgb, CAM), perturbed(10, 10)
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS, **EDGE_OPTION))
    vm = ref.viewpoint_model(cat, OBJ)
    p, info = ref.refine_pose(obs, vm, start)
    p_region, _ = RegionRefiner(RefineConfig(viewpoints=VIEWS)).refine_pose(obs, vm, start)
    assert info["edges"] > 100
    assert add_mm(cat, p) < 6.0 and add_mm(cat, p) < add_mm(cat, p_region) - 1.0
