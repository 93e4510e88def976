"""Refiner and verifier on rendered images of a real CAD part (LM-O cat from examples/lmo_mini) with known poses."""

from pathlib import Path

import numpy as np
import pytest

from partpose.data.catalog import Catalog
from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.refine.region import RefineConfig, RegionRefiner, ray_basis, tilted
from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose, half_turns_about
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.render.viewpoints import ViewpointConfig

MODELS = Path(__file__).resolve().parents[2] / "examples" / "lmo_mini" / "models"
K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]])
CAM = Camera(K, 640, 480)
OBJ = 6
GT = Pose(axis_angle_to_rotmat([1.9, 0.4, -0.3]), np.array([20.0, -10.0, 700.0]))
VIEWS = ViewpointConfig(n_views=300)


def render_part(cat, obj_id: int, pose: Pose, background_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """``cat[obj_id]`` rendered at ``pose`` on seeded grey noise: (rgb (480, 640, 3) uint8, depth (480, 640)
    float32 mm, ``background_mm`` where the part is not)."""
    from partpose.render import Renderer

    r = Renderer(640, 480)
    r.add_model(cat[obj_id])
    rng = np.random.default_rng(0)
    bg = np.clip(rng.normal(110, 25, (480, 640, 3)), 0, 255).astype(np.uint8)
    out = r.render([(obj_id, pose)], CAM, background=bg)
    r.release()
    return out.rgb, np.where(out.depth > 0, out.depth, background_mm).astype(np.float32)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import os

    os.environ["PARTPOSE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    cat = Catalog.from_dir(MODELS)
    rgb, depth = render_part(cat, OBJ, GT, 900.0)  # a wall behind the part
    yield cat, rgb, depth
    os.environ.pop("PARTPOSE_CACHE", None)


def perturbed(deg: float, mm: float) -> Pose:
    axis = np.array([0.3, -0.8, 0.5])
    dR = axis_angle_to_rotmat(axis / np.linalg.norm(axis) * np.radians(deg))
    return Pose(dR @ GT.R, GT.t + np.array([mm, -mm, 0.5 * mm]) / np.sqrt(2.25))


def add_mm(cat, p: Pose) -> float:
    pts = cat[OBJ].sample_points(500, seed=1)
    return float(np.linalg.norm(p.apply(pts) - GT.apply(pts), axis=1).mean())


def one(pose: Pose) -> PoseEstimates:
    e = PoseEstimates()
    e.append(OBJ, pose, 0.5, {"source": "test"})
    return e


def refined(out: PoseEstimates) -> Pose:
    poses = [p for p, e in zip(out.poses, out.extras) if e["hypothesis"] == "refined"]
    assert len(poses) == 1
    return poses[0]


def test_rgbd_refinement_recovers_the_pose(scene):
    cat, rgb, depth = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS))
    start = perturbed(10, 10)
    assert add_mm(cat, start) > 10
    out = ref.refine(Observation(rgb, CAM, depth), cat, one(start))
    assert len(out) == 2 and {e["hypothesis"] for e in out.extras} == {"start", "refined"}
    assert all(e["group"] == 0 for e in out.extras)
    assert add_mm(cat, refined(out)) < 1.0


def test_rgb_refinement_reduces_the_error(scene):
    cat, rgb, _ = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS))
    start = perturbed(10, 10)
    p = refined(ref.refine(Observation(rgb, CAM), cat, one(start)))
    # RGB alone: the contour fixes rotation and the image-plane shift; depth along the ray is the weak direction
    uv = lambda q: q.apply(cat[OBJ].sample_points(300, seed=2)) @ K.T  # noqa: E731
    px = lambda q: np.linalg.norm(uv(q)[:, :2] / uv(q)[:, 2:] - uv(GT)[:, :2] / uv(GT)[:, 2:], axis=1).mean()  # noqa: E731
    assert px(start) > 5
    assert px(p) < 0.25 * px(start)
    assert add_mm(cat, p) < 0.5 * add_mm(cat, start)


@pytest.mark.parametrize("factor", [0.97, 1.03])
def test_rgb_refinement_recovers_the_distance(scene, factor):
    """RGB only, the start 3 % (21 mm) off along the viewing ray: the silhouette's size gives the distance back
    (the old regularisation along the ray, 1 / mm^2 and 3 fine steps, left 10-14 mm)."""
    cat, rgb, _ = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS))
    vm = ref.viewpoint_model(cat, OBJ)
    centre = GT.apply(vm.centre[None].astype(np.float64))[0]
    ray = centre / np.linalg.norm(centre)
    start = Pose(GT.R, GT.t + (factor - 1.0) * centre)
    p = refined(ref.refine(Observation(rgb, CAM), cat, one(start)))
    along_mm = float((p.apply(vm.centre[None].astype(np.float64))[0] - centre) @ ray)
    assert abs((factor - 1.0) * np.linalg.norm(centre)) > 20
    assert abs(along_mm) < 5.0
    assert add_mm(cat, p) < 5.0


def test_verifier_prefers_the_true_pose(scene):
    cat, rgb, depth = scene
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS))
    for obs in (Observation(rgb, CAM), Observation(rgb, CAM, depth)):
        est = PoseEstimates()
        est.append(OBJ, GT, 0.1)
        est.append(OBJ, perturbed(20, 0), 0.9)
        est.append(OBJ, perturbed(45, 0), 0.9)
        out = ver.verify(obs, cat, est)
        assert len(out) == 3
        s_gt, s_20, s_45 = out.scores
        assert s_gt > s_20 > s_45
        assert s_45 < 0.35 and not out.extras[2]["confident"] and not out.extras[1]["confident"]
        if obs.has_depth:
            assert s_gt >= ver.threshold and out.extras[0]["confident"]
        else:  # from RGB alone the margin is wide in log-odds
            assert np.log(s_gt / (1 - s_gt)) - np.log(s_20 / (1 - s_20)) > 2.0
        assert set(out.extras[0]["verify"]) >= {"contour", "separation", "edge", "colour"}


def test_verifier_keeps_the_best_of_a_group(scene):
    cat, rgb, _ = scene
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS))
    est = PoseEstimates()
    est.append(OBJ, perturbed(20, 0), 0.9, {"group": 0})
    est.append(OBJ, GT, 0.1, {"group": 0})
    out = ver.verify(Observation(rgb, CAM), cat, est)
    assert len(out) == 1 and out.poses[0] is GT
    assert [d.extras["reason"] for d in out.dropped] == ["a better hypothesis"]


def test_impossible_poses_are_dropped_with_a_reason(scene):
    cat, rgb, _ = scene
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS))
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS))
    est = PoseEstimates()
    est.append(OBJ, Pose(GT.R, [5000.0, 0.0, 700.0]), 0.9)  # projects far outside the image
    est.append(OBJ, Pose(GT.R, [0.0, 0.0, 126000.0]), 0.9)  # 126 m: outside the working range
    est.append(OBJ, Pose(GT.R, [0.0, 0.0, -700.0]), 0.9)  # behind the camera
    out = ver.verify(Observation(rgb, CAM), cat, ref.refine(Observation(rgb, CAM), cat, est))
    assert len(out) == 0
    reasons = " | ".join(d.extras["reason"] for d in out.dropped)
    assert "misses the image" in reasons or "no contour" in reasons
    assert "outside the working range" in reasons
    assert len(out.dropped) >= 3


def test_flips_are_half_turns_about_the_centre():
    c = np.array([1.0, 2.0, 3.0])
    fl = half_turns_about(GT, c)
    assert len(fl) == 3
    for p in fl:
        assert np.allclose(p.apply(c[None]), GT.apply(c[None]))
        ang = np.degrees(np.arccos(np.clip((np.trace(p.R.T @ GT.R) - 1) / 2, -1, 1)))
        assert abs(ang - 180.0) < 1e-4


def test_refiner_needs_an_image_or_depth(scene):
    from partpose.errors import InputError

    cat, _, depth = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS, use_depth=False))
    with pytest.raises(InputError, match="needs an RGB image or depth"):
        ref.refine(Observation(None, CAM, depth), cat, one(GT))


def test_a_pose_the_depth_image_contradicts_is_refused(scene):
    cat, rgb, depth = scene
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS))
    est = PoseEstimates()
    est.append(OBJ, GT, 0.5)
    est.append(OBJ, Pose(GT.R, GT.t + np.array([180.0, 0.0, 0.0])), 0.5)  # in front of the wall, where no part is
    out = ver.verify(Observation(rgb, CAM, depth), cat, est)
    assert len(out) == 1 and out.poses[0] is GT
    assert len(out.dropped) == 1 and "disagrees with the depth image" in out.dropped[0].extras["reason"]
    # without depth the same pose is scored, not refused
    assert len(ver.verify(Observation(rgb, CAM), cat, est)) == 2


def test_tilted_starts_join_the_group_and_the_verifier_keeps_one(scene):
    """``tilt_starts_deg``: four more hypotheses per angle (out-of-plane turns of the start), all in the estimate's
    group; the verifier keeps one pose per group and it is at least as good as the plain refinement."""
    cat, rgb, _ = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS, tilt_starts_deg=(10.0,)))
    out = ref.refine(Observation(rgb, CAM), cat, one(perturbed(10, 10)))
    tags = sorted(e["hypothesis"] for e in out.extras)
    assert tags == ["refined", "start", "tilt0", "tilt1", "tilt2", "tilt3"]
    assert {e["group"] for e in out.extras} == {0}
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS)).verify(Observation(rgb, CAM), cat, out)
    assert len(ver) == 1 and len([d for d in ver.dropped if d.extras["reason"] == "a better hypothesis"]) == 5
    plain = refined(out)
    uv = lambda q: q.apply(cat[OBJ].sample_points(300, seed=2)) @ K.T  # noqa: E731
    px = lambda q: np.linalg.norm(uv(q)[:, :2] / uv(q)[:, 2:] - uv(GT)[:, :2] / uv(GT)[:, 2:], axis=1).mean()  # noqa: E731
    assert px(ver.poses[0]) < 0.25 * px(perturbed(10, 10))
    assert px(ver.poses[0]) <= px(plain) + 0.5


def test_local_histograms_option_refines_a_render(scene):
    """``local_stages`` (local colour histograms at the finest scale) still brings the 2D error down by 4x."""
    cat, rgb, _ = scene
    ref = RegionRefiner(RefineConfig(viewpoints=VIEWS, local_stages=(False, False, False, True)))
    start = perturbed(10, 10)
    p = refined(ref.refine(Observation(rgb, CAM), cat, one(start)))
    uv = lambda q: q.apply(cat[OBJ].sample_points(300, seed=2)) @ K.T  # noqa: E731
    px = lambda q: np.linalg.norm(uv(q)[:, :2] / uv(q)[:, 2:] - uv(GT)[:, :2] / uv(GT)[:, 2:], axis=1).mean()  # noqa: E731
    assert px(p) < 0.25 * px(start)


def test_tilted_starts_are_out_of_plane_turns_about_the_centre():
    pose = Pose(axis_angle_to_rotmat([0.3, -0.2, 1.0]), np.array([40.0, -30.0, 900.0]))
    centre = np.array([1.0, 2.0, -3.0])
    c = pose.apply(centre[None])[0]
    ts = tilted(pose, centre, (10.0, 20.0))
    assert len(ts) == 8
    ray = ray_basis(c)[:, 2]
    for i, p in enumerate(ts):
        assert np.allclose(p.apply(centre[None])[0], c)
        dR = p.R @ pose.R.T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        assert abs(ang - (10.0 if i < 4 else 20.0)) < 1e-6
        axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
        assert abs(axis @ ray) < 1e-6 * np.linalg.norm(axis)  # about an axis across the viewing ray


def test_pose_distance_is_the_symmetry_aware_max_surface_distance():
    from partpose.estimators.verify.rivals import pose_distance_mm

    cat = Catalog.from_dir(MODELS)
    pts = cat[OBJ].sample_surface(200, seed=0)[0].astype(np.float64)
    shifted = Pose(GT.R, GT.t + np.array([3.0, 4.0, 0.0]))
    assert pose_distance_mm(shifted, GT, pts, [Pose.identity()]) == pytest.approx(5.0)  # a shift: 5 mm everywhere
    egg = cat[10]  # the egg box: a 180-degree symmetry
    assert len(egg.symmetries) > 1
    ept = egg.sample_surface(200, seed=0)[0].astype(np.float64)
    twin = GT @ egg.symmetries[1]  # the same surface, the model turned by its symmetry
    assert pose_distance_mm(twin, GT, ept, egg.symmetries) == pytest.approx(0.0, abs=1e-6)
    assert pose_distance_mm(twin, GT, ept, [Pose.identity()]) > 0.3 * egg.diameter


def test_a_group_best_with_a_distinct_rival_loses_confidence(scene):
    """conf x (1 - rival): the 45-degree pose (> 0.3 d from the GT) is a rival, the 2-degree one is not."""
    cat, rgb, depth = scene
    obs = Observation(rgb, CAM, depth)
    ver = PoseVerifier(VerifyConfig(viewpoints=VIEWS))
    far, near = perturbed(45, 0), perturbed(2, 0)
    alone = {n: ver.verify(obs, cat, one(p)).scores[0] for n, p in (("gt", GT), ("far", far), ("near", near))}
    assert alone["far"] > 0.001  # it must score for the rule to matter
    est = PoseEstimates()
    for p in (GT, far, near):
        est.append(OBJ, p, 0.5, {"group": 3})
    out = ver.verify(obs, cat, est)
    assert len(out) == 1 and out.poses[0] is GT
    ex = out.extras[0]
    assert ex["rival_confidence"] == pytest.approx(alone["far"])
    assert ex["unrivalled_confidence"] == pytest.approx(alone["gt"])
    assert out.scores[0] == pytest.approx(alone["gt"] * (1 - alone["far"]))
    est2 = PoseEstimates()
    for p in (GT, near):
        est2.append(OBJ, p, 0.5, {"group": 3})
    assert ver.verify(obs, cat, est2).scores[0] == pytest.approx(alone["gt"])  # a near twin is no rival
    off = PoseVerifier(VerifyConfig(viewpoints=VIEWS, rival_frac_d=None))
    assert off.verify(obs, cat, est).scores[0] == pytest.approx(alone["gt"])
