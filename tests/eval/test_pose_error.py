"""Known answers for the bop_toolkit pose errors."""

import numpy as np
import pytest

from partpose.eval import pose_error as pe
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.geometry.symmetry import symmetry_transforms

RNG = np.random.default_rng(0)
PTS = RNG.uniform(-50, 50, size=(500, 3))
K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
R0 = axis_angle_to_rotmat(np.array([0.2, -0.4, 0.3]))
T0 = np.array([10.0, -20.0, 800.0])


@pytest.mark.parametrize("d", [[3.0, 0, 0], [0, -7.5, 0], [1.0, 2.0, -2.0]])
def test_translation_offset(d):
    d = np.array(d)
    assert pe.add(R0, T0 + d, R0, T0, PTS) == pytest.approx(np.linalg.norm(d))
    assert pe.te(T0 + d, T0) == pytest.approx(np.linalg.norm(d))
    assert pe.mssd(R0, T0 + d, R0, T0, PTS, [Pose.identity()]) == pytest.approx(np.linalg.norm(d))
    assert pe.adi(R0, T0 + d, R0, T0, PTS) <= np.linalg.norm(d) + 1e-9
    assert pe.re(R0, R0) == pytest.approx(0.0, abs=1e-6)


def test_identity_is_zero():
    for f in (pe.add, pe.adi):
        assert f(R0, T0, R0, T0, PTS) == pytest.approx(0.0, abs=1e-9)
    assert pe.proj(R0, T0, R0, T0, K, PTS) == pytest.approx(0.0, abs=1e-9)
    assert pe.mspd(R0, T0, R0, T0, K, PTS, None) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("deg", [0.5, 5.0, 30.0, 90.0, 179.0])
def test_rotation_error_exact(deg):
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R = axis_angle_to_rotmat(axis * np.radians(deg)) @ R0
    assert pe.re(R, R0) == pytest.approx(deg, abs=1e-6)


def test_rotation_about_axis_add_closed_form():
    """Points on a ring of radius r in the xy plane rotated by theta about z move by 2 r sin(theta/2)."""
    r, th = 40.0, np.radians(20.0)
    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    ring = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], 1)
    Rz = axis_angle_to_rotmat(np.array([0, 0, th]))
    expect = 2 * r * np.sin(th / 2)
    assert pe.add(Rz, T0, np.eye(3), T0, ring) == pytest.approx(expect)
    assert pe.mssd(Rz, T0, np.eye(3), T0, ring, [Pose.identity()]) == pytest.approx(expect)


def test_mspd_and_proj_pure_translation_along_z():
    """Two points at x = +-100 mm: at z = 1000 they project 50 px from the centre, at z = 2000 25 px."""
    pts = np.array([[100.0, 0, 0], [-100.0, 0, 0], [0, 0, 0]])
    t_gt, t_est = np.array([0, 0, 1000.0]), np.array([0, 0, 2000.0])
    K2 = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    K2[0, 2] = K2[1, 2] = 0.0  # principal point at 0 so that the centre point projects to 0 in both
    assert pe.mspd(np.eye(3), t_est, np.eye(3), t_gt, K2, pts, None) == pytest.approx(25.0)
    assert pe.proj(np.eye(3), t_est, np.eye(3), t_gt, K2, pts) == pytest.approx(50.0 / 3)


def test_symmetry_gives_zero_mssd_mspd(lmo_root):
    """obj 10 (LM-O eggbox) has a discrete symmetry: the GT rotated by it scores 0 on MSSD/MSPD, not on ADD."""
    import json

    from partpose.data.catalog import load_mesh

    info = json.loads((lmo_root / "models_eval" / "models_info.json").read_text())["10"]
    pts = load_mesh(lmo_root / "models_eval" / "obj_000010.ply", 10).vertices[::4].astype(np.float64)
    syms = symmetry_transforms(info)
    assert len(syms) == 2
    S = syms[1]
    gt = Pose(R0, T0)
    est = gt @ S
    assert pe.mssd(est.R, est.t, gt.R, gt.t, pts, syms) == pytest.approx(0.0, abs=1e-6)
    assert pe.mspd(est.R, est.t, gt.R, gt.t, K, pts, syms) == pytest.approx(0.0, abs=1e-6)
    assert pe.add(est.R, est.t, gt.R, gt.t, pts) > 0.3 * info["diameter"]
    assert pe.adi(est.R, est.t, gt.R, gt.t, pts) < 0.05 * info["diameter"]
    # without the symmetry the same pose is far off
    assert pe.mssd(est.R, est.t, gt.R, gt.t, pts, syms[:1]) > 0.5 * info["diameter"]


def test_mssd_continuous_symmetry():
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transforms(info)
    a = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    cyl = np.stack([40 * np.cos(a), 40 * np.sin(a), np.repeat([-20.0, 20.0], 45)], 1)
    R = R0 @ axis_angle_to_rotmat(np.array([0, 0, 1.234]))
    # the discretisation step bounds the error: 0.01 * diameter at the rim
    assert pe.mssd(R, T0, R0, T0, cyl, syms) <= 0.01 * 100.0 + 1e-9


def test_syms_as_dicts_match_poses():
    syms = [Pose.identity(), Pose(axis_angle_to_rotmat(np.array([0, 0, np.pi])), [0, 0, 0])]
    dicts = [{"R": s.R, "t": s.t.reshape(3, 1)} for s in syms]
    R = R0 @ axis_angle_to_rotmat(np.array([0, 0, 3.0]))
    assert pe.mssd(R, T0, R0, T0, PTS, syms) == pytest.approx(pe.mssd(R, T0, R0, T0, PTS, dicts))


def test_keypoint_sigma_eq9():
    gt = [np.zeros((4, 2)), np.zeros((2, 2))]
    est = [np.array([[3.0, 4.0], [0, 0], [0, 1.0], [0, 0]]), np.array([[6.0, 8.0], [0, 0]])]
    # image 1: (5 + 0 + 1 + 0) / 4 = 1.5; image 2: (10 + 0) / 2 = 5; sigma = 3.25
    assert pe.keypoint_sigma(est, gt) == pytest.approx(3.25)
    kp = PTS[:9]
    assert pe.kpt_proj(R0, T0, R0, T0, K, kp) == pytest.approx(0.0, abs=1e-9)


# ---- VSD ---------------------------------------------------------------------------------------------------------


class _FakeRenderer:
    """Renders a 100 x 100 px square at depth t_z whose left column is 50 + t_x (t_x read as pixels)."""

    def render_depth(self, instances, camera):
        ((_, pose),) = instances
        d = np.zeros((camera.height, camera.width), np.float32)
        u0 = 50 + int(round(pose.t[0]))
        d[50:150, u0 : u0 + 100] = pose.t[2]
        return d


def test_vsd_step_cost_known_answer():
    K1 = np.array([[500.0, 0, 100.0], [0, 500.0, 100.0], [0, 0, 1]])
    depth_test = np.zeros((200, 300), np.float32)  # no measurement: everything counts as visible (bop19 mode)
    r = _FakeRenderer()
    t = np.array([0, 0, 1000.0])
    taus = [0.05, 0.1]
    assert pe.vsd(np.eye(3), t, np.eye(3), t, depth_test, K1, 15, taus, True, 100.0, r, 1) == [0.0, 0.0]
    # 8 mm further (distances differ by 8.0..8.2 mm = 0.08 d): above tau 0.05, below tau 0.1
    e1 = pe.vsd(np.eye(3), t + [0, 0, 8.0], np.eye(3), t, depth_test, K1, 15, taus, True, 100.0, r, 1)
    assert e1 == [1.0, 0.0]
    # shifted by 50 px at the same depth: intersection 50x100, union 150x100 -> 2/3 for every tau
    e2 = pe.vsd(np.eye(3), t + [50.0, 0, 0], np.eye(3), t, depth_test, K1, 15, taus, True, 100.0, r, 1)
    assert e2 == pytest.approx([2 / 3, 2 / 3])
    # a wall in front of the GT square (occluder 100 mm closer): GT not visible where the wall covers it
    wall = depth_test.copy()
    wall[:, :100] = 900.0
    e3 = pe.vsd(np.eye(3), t + [50.0, 0, 0], np.eye(3), t, wall, K1, 15, taus, True, 100.0, r, 1)
    # visib_gt = cols 100..150, visib_est = cols 100..200: inter 50, union 100 -> 1/2
    assert e3 == pytest.approx([0.5, 0.5])
    # tlinear cost
    e4 = pe.vsd(np.eye(3), t + [0, 0, 2.5], np.eye(3), t, depth_test, K1, 15, [0.05], True, 100.0, r, 1,
                cost_type="tlinear")
    assert e4[0] == pytest.approx(0.5, rel=0.02)


def test_vsd_real_depth_frame(lmo_root, lmo_catalog):
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.errors import InputError

    pytest.importorskip("moderngl")
    from partpose.render import Renderer

    ds = BopDataset(lmo_root)
    depth = ds.depth(2, 3)
    cam = ds.camera(2, 3)
    gt = [g for g in ds.gt(2, 3) if g.obj_id == 5][0]
    cat = Catalog.from_dir(lmo_root / "models_eval")
    try:
        r = Renderer(cam.width, cam.height)
        r.add_model(cat[5], key=5)
    except InputError as e:
        pytest.skip(f"no renderer: {e}")
    d = cat.info(5)["diameter"]
    taus = [0.05, 0.1, 0.2]
    P = gt.cam_from_obj
    e_gt = pe.vsd(P.R, P.t, P.R, P.t, depth, cam.K, 15, taus, True, d, r, 5)
    assert e_gt == [0.0, 0.0, 0.0]
    e_small = pe.vsd(P.R, P.t + [2.0, 0, 0], P.R, P.t, depth, cam.K, 15, taus, True, d, r, 5)
    assert max(e_small) < 0.25
    e_far = pe.vsd(P.R, P.t + [50.0, 0, 0], P.R, P.t, depth, cam.K, 15, taus, True, d, r, 5)
    assert min(e_far) > 0.6
    # the rendered GT is consistent with the real depth: most rendered pixels are visible within delta
    dg = r.render_depth([(5, P)], cam)
    m = (dg > 0) & (depth > 0)
    assert np.mean(np.abs(dg[m] - depth[m]) < 15) > 0.8
