"""Shading consistency (``estimators/verify/shading.py``) and the verifier's pick within a group by it."""

from dataclasses import replace

import numpy as np
import pytest
from test_refine_verify import CAM, GT, OBJ, VIEWS, K, scene  # noqa: F401  (the refiner tests' part, camera, pose, render)

from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.verify.shading import blurred_grey, shading_fit
from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.render.viewpoints import ViewpointCache


@pytest.fixture(scope="module")
def vm_albedo(scene):  # noqa: F811
    cat, _, _ = scene
    views = ViewpointCache(VIEWS)
    vm = views.get(cat[OBJ])
    return views, vm, PoseVerifier(views=views).surface_colours(cat[OBJ], vm).mean(axis=2)


def turned(deg: float, axis) -> Pose:
    """The GT turned by ``deg`` about a camera-frame ``axis`` through the model origin (a 180-deg turn about the
    image's vertical is the part seen from the other side: the mirrored silhouette, other normals)."""
    return Pose(axis_angle_to_rotmat(np.asarray(axis, float) * np.radians(deg)) @ GT.R, GT.t)


def test_a_lambertian_image_is_explained_exactly_and_noise_is_not(vm_albedo):
    _, vm, alb = vm_albedo
    v = vm.closest_view(GT)
    X = GT.apply(vm.surface_pts[v].astype(np.float64))
    n = vm.surface_normals[v].astype(np.float64) @ GT.R.T
    u = np.round(X[:, 0] / X[:, 2] * K[0, 0] + K[0, 2]).astype(int)
    w = np.round(X[:, 1] / X[:, 2] * K[1, 1] + K[1, 2]).astype(int)
    light = np.array([0.3, -0.5, -0.6])  # towards the light, camera frame: shading = l0 + l . n
    value = alb[v] * (0.45 + n @ light * 0.5) * 0.9
    grey = np.zeros((480, 640), np.float32)
    grey[w, u] = value  # every visible point reads exactly its Lambertian value ...
    _, inv, count = np.unique(w * 640 + u, return_inverse=True, return_counts=True)
    shared = count[inv] > 1
    grey[w[shared], u[shared]] = 0.0  # ... except where two points share a pixel: left dark, so the fit skips them
    assert (~shared).sum() > 60
    exact = shading_fit(grey, K, vm, GT, alb, trim=1.0)
    assert exact > 0.99
    rng = np.random.default_rng(1)
    noise = rng.uniform(20, 240, grey.shape).astype(np.float32)
    assert shading_fit(noise, K, vm, GT, alb) < 0.3
    assert shading_fit(np.zeros_like(grey), K, vm, GT, alb) == 0.0  # nothing usable: too dark everywhere
    flat = np.full_like(grey, 128.0) + rng.normal(0, 0.01, grey.shape).astype(np.float32)
    assert 0.0 <= shading_fit(flat, K, vm, GT, alb) < 0.3  # a featureless patch: clipped, not -1e3


def test_the_true_pose_explains_a_renders_shading_better_than_its_twin(scene, vm_albedo):  # noqa: F811
    _, rgb, _ = scene
    _, vm, alb = vm_albedo
    grey = blurred_grey(rgb)
    right = shading_fit(grey, K, vm, GT, alb)
    twin = shading_fit(grey, K, vm, turned(180, [0, 1, 0]), alb)
    assert right > 0.9
    assert twin < right - 0.3


def test_the_group_pick_prefers_the_shading_and_reports_the_calibrated_confidence(scene, vm_albedo):  # noqa: F811
    cat, rgb, _ = scene
    views, _, _ = vm_albedo
    obs = Observation(rgb, CAM)
    # two near poses that the confidence and the shading order differently (on this render: conf 0.25 vs 0.22,
    # shading 0.90 vs 0.94), and the twin, which both put last
    hyps = {"in-plane 3": turned(3, [0, 0, 1]), "tilt 10": turned(10, [1, 0, 0]), "twin": turned(180, [0, 1, 0])}

    def group():
        e = PoseEstimates()
        for tag, pose in hyps.items():
            e.append(OBJ, pose, 0.5, {"group": 0, "tag": tag})
        return e

    base = VerifyConfig(viewpoints=VIEWS, rival_frac_d=None)
    each = PoseVerifier(replace(base, keep_best_per_group=False), views=views).verify(obs, cat, group())
    conf = {e["tag"]: s for s, e in zip(each.scores, each.extras)}
    grey = blurred_grey(rgb)
    vm = views.get(cat[OBJ])
    alb = PoseVerifier(views=views).surface_colours(cat[OBJ], vm).mean(axis=2)
    shade = {tag: shading_fit(grey, K, vm, pose, alb) for tag, pose in hyps.items()}
    assert len(conf) == 3
    assert conf["in-plane 3"] > conf["tilt 10"] > conf["twin"] and shade["tilt 10"] > shade["in-plane 3"] > shade["twin"]

    def pick(weight):
        out = PoseVerifier(replace(base, pick_shading_weight=weight), views=views).verify(obs, cat, group())
        assert len(out) == 1 and len(out.dropped) == 2
        assert {d.extras["reason"] for d in out.dropped} == {"a better hypothesis"}
        return out.extras[0]["tag"], out.scores[0], out.extras[0]

    assert pick(0.0)[0] == "in-plane 3"  # by the confidence alone
    tag, score, extras = pick(10.0)  # by the shading, in effect
    assert tag == "tilt 10" and extras["verify"]["shading"] == pytest.approx(shade["tilt 10"])
    assert score == pytest.approx(conf["tilt 10"])  # the pick rule does not change the reported confidence


def test_the_shipped_calibration_uses_the_shading_term():
    ver = PoseVerifier(VerifyConfig())
    t = {"contour": 0.8, "separation": 0.6, "edge": 0.5, "colour": 0.6}  # a confidence near the threshold
    lo, hi = ver.confidence({**t, "shading": 0.0}), ver.confidence({**t, "shading": 1.0})
    assert hi > lo + 0.01  # a model keyed without the term would score both alike
    assert ver.confidence(t) != pytest.approx(lo)  # without the term: the older model of the other four
    depth = {"depth_fit": 0.8, "depth_close": 0.5, "depth_violation": 0.0}
    assert ver.confidence({**t, **depth, "shading": 1.0}) > ver.confidence({**t, **depth, "shading": 0.0})
