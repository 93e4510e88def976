"""Known-answer tests for the moderngl/EGL renderer (planes, polygon edges, occlusion, LM-O round trip)."""

import numpy as np
import pytest

from partpose.data.catalog import ObjectModel
from partpose.errors import InputError
from partpose.geometry.camera import Camera, project
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.render.lighting import Lighting

cv2 = pytest.importorskip("cv2")
pytest.importorskip("moderngl")

W, H = 320, 240
CAM = Camera(np.array([[300.0, 0, 161.3], [0, 305.0, 118.7], [0, 0, 1]]), W, H)
SMALL_CAM = Camera(np.array([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]]), 128, 96)


def quad_model(half=100.0, obj_id=1, color=None):
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    n = np.tile(np.float32([0, 0, 1]), (4, 1))
    c = None if color is None else np.tile(np.uint8(color), (4, 1))
    return ObjectModel(obj_id, v, f, n, c, info={"diameter": 2 * half * np.sqrt(2)})


@pytest.fixture(scope="module")
def renderer():
    from partpose.render import Renderer

    try:
        r = Renderer(W, H)
        r.add_model(quad_model(100.0, 1, (200, 30, 30)), key="quad")
        r.add_model(quad_model(40.0, 2, (30, 200, 30)), key="small")
    except InputError as e:  # no EGL on this machine
        pytest.skip(str(e))
    yield r
    r.release()


def analytic_plane_depth(pose: Pose, cam: Camera) -> np.ndarray:
    n = pose.R[:, 2]  # plane normal (object z) in the camera frame
    d = float(n @ pose.t)
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    return d / (rays @ n)


@pytest.mark.parametrize("angle_deg", [0.0, 35.0, 60.0])
def test_plane_depth_matches_analytic(renderer, angle_deg):
    R = axis_angle_to_rotmat(np.radians(angle_deg) * np.array([0.6, 0.8, 0.0]))
    pose = Pose(R, [12.0, -7.0, 650.0])
    out = renderer.render([("quad", pose)], CAM, rgb=False, masks=False)
    m = out.depth > 0
    assert m.sum() > 1000
    err = np.abs(out.depth[m] - analytic_plane_depth(pose, CAM)[m])
    assert err.max() < 0.5, err.max()
    assert np.array_equal(m, out.inst == 0)
    d2 = renderer.render_depth([("quad", pose)], CAM)
    assert np.abs(d2 - out.depth).max() < 1e-3


def test_mask_edges_match_projected_polygon(renderer):
    cam = Camera(np.array([[600.0, 0, 321.3], [0, 605.0, 238.7], [0, 0, 1]]), 640, 480)
    axis = np.array([0.2, 0.9, 0.4]) / np.linalg.norm([0.2, 0.9, 0.4])
    pose = Pose(axis_angle_to_rotmat(np.radians(30.0) * axis), [5.0, 10.0, 350.0])
    out = renderer.render([("quad", pose)], cam, rgb=False, depth=False)
    h, w = cam.height, cam.width
    corners = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], float)
    uv = project(pose.apply(corners), cam.K)
    pts = np.round(uv * 256).astype(np.int32)
    ref = np.zeros((h, w), np.uint8)
    cv2.fillPoly(ref, [pts], 1, lineType=cv2.LINE_8, shift=8)
    ref = ref.astype(bool)
    mask = out.masks_visib[0]
    iou = (mask & ref).sum() / (mask | ref).sum()
    assert iou > 0.99, iou
    outline = np.zeros((h, w), np.uint8)
    cv2.polylines(outline, [pts], True, 1, 1, cv2.LINE_8, 8)
    band = cv2.dilate(outline, np.ones((3, 3), np.uint8)).astype(bool)
    assert not np.any((mask ^ ref) & ~band)
    assert np.array_equal(out.masks_amodal[0], mask)
    # exact rule: a pixel is covered iff its centre (integer u, v) is inside the projected (convex) quad
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    e = np.roll(uv, -1, axis=0) - uv
    cross = np.stack([e[k, 0] * (v - uv[k, 1]) - e[k, 1] * (u - uv[k, 0]) for k in range(4)])
    inside = np.all(cross > 0, axis=0) | np.all(cross < 0, axis=0)
    assert (inside ^ mask).sum() <= 2


def test_occlusion_visible_vs_amodal(renderer):
    back = Pose(np.eye(3), [0.0, 0.0, 800.0])
    front = Pose(np.eye(3), [20.0, 10.0, 500.0])
    out = renderer.render([("quad", back), ("small", front)], CAM)
    vb, vf = out.masks_visib
    ab, af = out.masks_amodal
    assert vf.sum() > 500 and np.array_equal(vf, af)  # nothing occludes the front one
    assert not np.any(vb & vf)
    assert np.array_equal(vb, ab & ~af)  # the back quad covers the whole small one
    assert np.all(ab[af])
    assert np.allclose(out.depth[vf], 500.0, atol=0.01) and np.allclose(out.depth[vb], 800.0, atol=0.01)
    # order of the list does not change visibility
    out2 = renderer.render([("small", front), ("quad", back)], CAM, rgb=False)
    assert np.array_equal(out2.masks_visib[0], vf)
    # colours: red back quad, green front quad, black background
    assert out.rgb[vf].mean(0)[1] > out.rgb[vf].mean(0)[0]
    assert out.rgb[vb].mean(0)[0] > out.rgb[vb].mean(0)[1]
    assert np.all(out.rgb[out.inst < 0] == 0)


def test_lighting_background_and_size_change(renderer):
    from partpose.render import Light, Lighting

    pose = Pose(axis_angle_to_rotmat([0.4, 0.0, 0.0]), [0.0, 0.0, 600.0])
    bg = np.full((H, W, 3), 77, np.uint8)
    dim = renderer.render([("quad", pose)], CAM, lights=Lighting(ambient=0.1, lights=[]), background=bg)
    bright = renderer.render([("quad", pose)], CAM, lights=Lighting(ambient=0.1, lights=[Light(intensity=1.0)]))
    m = dim.inst == 0
    assert np.all(dim.rgb[~m] == 77)
    assert bright.rgb[m].astype(int).sum() > dim.rgb[m].astype(int).sum()
    blue = renderer.render([("quad", pose)], CAM, lights=Lighting(instance_colors=[(0, 0, 1)], specular=0.0))
    assert blue.rgb[m][:, 2].mean() > 50 and blue.rgb[m][:, :2].max() == 0
    jit = Lighting(color_jitter=0.3, seed=3)
    a = renderer.render([("quad", pose)], CAM, lights=jit, masks=False)
    b = renderer.render([("quad", pose)], CAM, lights=jit, masks=False)
    assert np.array_equal(a.rgb, b.rgb) and a.masks_visib is None
    small = CAM.scaled(0.5)
    out = renderer.render([("quad", pose)], small)
    assert out.depth.shape == (small.height, small.width) and out.rgb.shape == (small.height, small.width, 3)
    again = renderer.render([("quad", pose)], CAM)
    assert again.depth.shape == (H, W)


def test_errors(renderer):
    pose = Pose(np.eye(3), [0, 0, 500.0])
    with pytest.raises(InputError, match="unknown model key"):
        renderer.render([("nope", pose)], CAM)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        renderer.render([("quad", bad)], CAM)
    with pytest.raises(InputError, match="background"):
        renderer.render([("quad", pose)], CAM, background=np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match="pinhole"):
        renderer.render([("quad", pose)], Camera(CAM.K, W, H, np.array([0.1, 0, 0, 0])))
    empty = renderer.render([], CAM)
    assert np.all(empty.inst == -1) and np.all(empty.depth == 0) and empty.masks_amodal == []


def test_textured_model(renderer):
    from partpose.render import Renderer

    m = quad_model(100.0, 7)
    m.uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4] = (255, 0, 0)  # top half of the image red: high v (OBJ/GL convention)
    tex[4:] = (0, 0, 255)
    m.texture = tex
    r = Renderer(W, H)
    r.add_model(m, key="tex")
    out = r.render([("tex", Pose(np.eye(3), [0, 0, 600.0]))], CAM, lights=_flat_lighting())
    rgb = out.rgb
    # object +y (uv v=1, image top = red) is image-down in the OpenCV camera
    v_rows = np.nonzero(out.inst[:, W // 2] == 0)[0]
    low, high = rgb[v_rows[-20], W // 2], rgb[v_rows[20], W // 2]
    assert low[0] > 200 and low[2] < 30 and high[2] > 200 and high[0] < 30
    r.release()


def _flat_lighting():
    from partpose.render import Lighting

    return Lighting(ambient=1.0, lights=[], specular=0.0)


def test_lmo_round_trip(renderer, lmo_root, lmo_catalog):
    from scipy.spatial import cKDTree

    from partpose.data.bop import BopDataset

    ds = BopDataset(lmo_root)
    scene = ds.scene_ids()[0]
    im = ds.image_ids(scene)[0]
    cam = ds.camera(scene, im)
    gts = ds.gt(scene, im)
    # the lightest LM-O meshes (ape, duck, glue) keep PLY loading short; fall back to the first three instances
    light = [g for g in gts if g.obj_id in (1, 9, 11)]
    gts = light if light else gts[:3]
    for g in gts:
        if not renderer.has_model(g.obj_id):
            renderer.add_model(lmo_catalog[g.obj_id])
    out = renderer.render([(g.obj_id, g.cam_from_obj) for g in gts], cam)
    assert out.rgb.reshape(-1, 3).std(0).max() > 10
    for i, g in enumerate(gts):
        model = lmo_catalog[g.obj_id]
        mask = out.masks_visib[i]
        if g.info and g.info.get("px_count_all", 0) > 200:  # BOP's own render of the object alone
            n_all = int(out.masks_amodal[i].sum())
            assert abs(n_all - g.info["px_count_all"]) < 0.02 * g.info["px_count_all"] + 20
        v, u = np.nonzero(mask)
        z = out.depth[v, u].astype(np.float64)
        pts = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], 1)
        pts_obj = g.cam_from_obj.inverse().apply(pts)
        surf = np.concatenate([model.sample_points(200_000, seed=0), model.vertices])
        dist, _ = cKDTree(surf).query(pts_obj)
        assert np.median(dist) < 0.5 and np.percentile(dist, 99) < 1.0, (np.median(dist), dist.max())


def test_two_renderers_interleaved_render_what_each_is_asked(renderer):
    """EGL keeps one current context per thread: a second Renderer drawing (a viewpoint-model build, say) must not
    redirect the first one's later draws (mask coverage went 0.016 -> 0.40 before each call made its own context
    current)."""
    from partpose.render import Renderer

    pose = Pose(axis_angle_to_rotmat([0.2, -0.3, 0.1]), np.array([5.0, -3.0, 900.0]))
    before = renderer.render([("quad", pose)], CAM)
    other = Renderer(128, 96)
    other.add_model(quad_model(60.0, 3, (30, 30, 200)), key="other")
    o = other.render([("other", Pose(np.eye(3), np.array([0.0, 0.0, 300.0])))], SMALL_CAM)
    assert (o.inst >= 0).mean() > 0.2  # the other renderer drew something large
    after = renderer.render([("quad", pose)], CAM)
    assert 0.05 < (before.inst >= 0).mean() < 0.9
    np.testing.assert_array_equal(after.inst, before.inst)
    np.testing.assert_allclose(after.depth, before.depth)
    other.release()
    np.testing.assert_array_equal(renderer.render([("quad", pose)], CAM).inst, before.inst)  # and after its release


def test_model_added_after_another_renderer_goes_to_its_own_context(renderer):
    """The cause of the amodal-count change of the first fix (which only re-entered the context in render): a
    model added to a renderer that already has a context is uploaded at once, and that upload must go to the
    renderer's own context, not to whichever one another renderer left current (or released while current)."""
    from partpose.render import Renderer

    pose = Pose(axis_angle_to_rotmat([0.5, 0.2, 0.0]), np.array([10.0, 5.0, 700.0]))
    renderer.render([("quad", pose)], CAM)  # the fixture has its context
    other = Renderer(W, H)
    other.add_model(quad_model(100.0, 4, (30, 30, 200)), key="q4")
    other.render([("q4", pose)], CAM)
    other.release()
    renderer.add_model(quad_model(70.0, 5, (200, 200, 30)), key="late")
    got = renderer.render([("late", pose), ("quad", Pose(np.eye(3), [0.0, 0.0, 900.0]))], CAM)
    fresh = Renderer(W, H)
    fresh.add_model(quad_model(70.0, 5, (200, 200, 30)), key="late")
    fresh.add_model(quad_model(100.0, 1, (200, 30, 30)), key="quad")
    ref = fresh.render([("late", pose), ("quad", Pose(np.eye(3), [0.0, 0.0, 900.0]))], CAM)
    fresh.release()
    np.testing.assert_array_equal(got.inst, ref.inst)
    np.testing.assert_array_equal(got.rgb, ref.rgb)
    np.testing.assert_array_equal(got.depth, ref.depth)
    for a, b in zip(got.masks_amodal, ref.masks_amodal):
        np.testing.assert_array_equal(a, b)


def _scene(k: int):
    """Thread ``k``'s scene: its own models, poses and camera (so a draw into the wrong context shows)."""
    cam = CAM if k == 0 else SMALL_CAM
    poses = [Pose(axis_angle_to_rotmat([0.15 * (j + 1), -0.2 * k, 0.1 * j]),
                  np.array([6.0 * j - 9.0, 4.0 * j - 3.0 * k, 600.0 + 120 * j])) for j in range(4)]
    models = [quad_model(100.0 - 30 * k, 10 + k, (200, 30 + 100 * k, 30)),
              quad_model(35.0 + 10 * k, 20 + k, (30, 200, 30))]
    inst = [(j % 2, poses[j]) for j in range(4)]
    return models, inst, cam


def _render_all(r, k: int, n: int, barrier=None):
    models, inst, cam = _scene(k)
    for j, m in enumerate(models):
        r.add_model(m, key=j)
    outs = []
    for step in range(n):
        if barrier is not None:
            barrier.wait()  # both threads draw in lock-step, so their GL calls interleave
        lights = Lighting(ambient=0.2 + 0.1 * step, color_jitter=0.2, seed=step)
        outs.append(r.render([inst[step % 4], inst[(step + 1) % 4]], cam, lights=lights))
        outs.append(r.render_depth([inst[(step + 2) % 4]], cam))
    return outs


def test_two_threads_one_renderer_each_equal_single_renderer_renders():
    import threading

    from partpose.render import Renderer

    n = 6
    refs = []
    for k in range(2):  # references: one renderer at a time, main thread
        r = Renderer(W, H)
        refs.append(_render_all(r, k, n))
        r.release()
    results, errors = [None, None], []
    barrier = threading.Barrier(2, timeout=60)

    def work(k):
        try:
            r = Renderer(W, H)
            results[k] = _render_all(r, k, n, barrier)
            r.release()
        except Exception as e:  # noqa: BLE001 - reported below, in the test's thread
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for k in range(2):
        assert len(results[k]) == len(refs[k]) == 2 * n
        for got, ref in zip(results[k], refs[k]):
            if isinstance(ref, np.ndarray):  # render_depth
                assert (ref > 0).sum() > 100  # something was drawn
                np.testing.assert_array_equal(got, ref)
                continue
            assert (ref.inst >= 0).sum() > 100
            np.testing.assert_array_equal(got.inst, ref.inst)
            np.testing.assert_array_equal(got.rgb, ref.rgb)
            np.testing.assert_array_equal(got.depth, ref.depth)
            for a, b in zip(got.masks_amodal, ref.masks_amodal):
                np.testing.assert_array_equal(a, b)


def test_renderer_moves_between_threads(renderer):
    """A renderer leaves no context current between calls, so it may be used by another thread afterwards
    (one thread at a time), e.g. warmed up in one executor thread and used in another."""
    import threading

    pose = Pose(axis_angle_to_rotmat([0.1, 0.4, 0.0]), np.array([0.0, 0.0, 650.0]))
    here = renderer.render([("quad", pose), ("small", Pose(np.eye(3), [0.0, 0.0, 500.0]))], CAM)
    there = {}
    t = threading.Thread(target=lambda: there.update(out=renderer.render(
        [("quad", pose), ("small", Pose(np.eye(3), [0.0, 0.0, 500.0]))], CAM)))
    t.start()
    t.join(60)
    np.testing.assert_array_equal(there["out"].inst, here.inst)
    np.testing.assert_array_equal(there["out"].rgb, here.rgb)
    again = renderer.render([("quad", pose), ("small", Pose(np.eye(3), [0.0, 0.0, 500.0]))], CAM)
    np.testing.assert_array_equal(again.inst, here.inst)
