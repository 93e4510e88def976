import numpy as np
import pytest
from reg_helpers import DictCatalog, add_error, l_part

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates, PoseEstimator
from partpose.estimators.coarse.registration import (
    MaskedConfig,
    RegistrationConfig,
    RegistrationEstimator,
    ViewSelectionConfig,
    mask_detections,
    shape_nms,
)
from partpose.synth.depth_scenes import NoiseConfig, make_scene


@pytest.fixture(scope="module")
def setup():
    part = l_part()
    cat = DictCatalog({1: part})
    cfg = RegistrationConfig(masked=MaskedConfig(views=ViewSelectionConfig(n_views=60, n_inplane=8), ransac_restarts=3,
                                                 refine_top=5))
    est = RegistrationEstimator(cat, cfg)
    assert isinstance(est, PoseEstimator)
    return part, cat, est


def test_masked_registration_on_noisy_synthetic_rgbd(setup):
    part, cat, est = setup
    rng = np.random.default_rng(3)
    ok, n = 0, 0
    for _ in range(3):
        sc = make_scene([part], rng, n_objects=2, distance_mm=600, spread_mm=80, noise=NoiseConfig(sigma_mm=1.0))
        frame = Observation(None, sc.camera, sc.depth)
        res = est.estimate(frame, detections=mask_detections(sc.masks, sc.obj_ids, [0.9] * len(sc.masks)))
        assert isinstance(res, PoseEstimates) and len(res) == len(sc.masks)
        for (oid, pose, score, extras), gt, v in zip(res, sc.poses, sc.visib):
            assert oid == 1 and 0.0 <= score <= 1.0 and {"fit", "coverage", "time", "hypothesis"} <= set(extras)
            assert extras["source"] == "registration" and extras["mode"] == "masked"
            assert extras["detection_score"] == 0.9 and extras["hypothesis"] in ("ransac", "view", "flip")
            if v < 0.7:
                continue
            n += 1
            err = add_error(pose, gt, part.vertices)
            ok += err < 0.1 * part.diameter
            if err < 0.1 * part.diameter:
                assert score > 0.3
    assert n >= 2 and ok / n >= 0.8


def test_bad_pose_gets_a_low_score(setup):
    part, cat, est = setup
    rng = np.random.default_rng(5)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600)
    frame = Observation(None, sc.camera, sc.depth)
    gt = sc.poses[0]
    good = est.masked.scorer.score(1, gt, frame.depth, frame.camera, part.diameter)
    from partpose.geometry.pose import Pose
    from partpose.geometry.rotations import axis_angle_to_rotmat

    bad = Pose(axis_angle_to_rotmat([0, 0, np.pi / 2]) @ gt.R, gt.t + np.array([40.0, 0, 0]))
    worse = est.masked.scorer.score(1, bad, frame.depth, frame.camera, part.diameter)
    assert good.score > 0.6 and worse.score < 0.5 * good.score


def test_shape_nms_drops_duplicates():
    a = np.zeros((20, 20), bool)
    a[2:10, 2:10] = True
    b = a.copy()
    b[2:10, 10] = True  # near-duplicate of a
    c = np.zeros((20, 20), bool)
    c[12:18, 12:18] = True
    assert shape_nms([a, b, c], [0.9, 0.95, 0.5], 0.5) == [1, 2]
    with pytest.raises(InputError):
        shape_nms([a], [0.1, 0.2])


def test_bad_inputs_are_clear_errors(setup):
    part, cat, est = setup
    from partpose.geometry.camera import Camera

    cam = Camera(np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]]), 64, 48)
    with pytest.raises(InputError, match="all zero"):
        Observation(None, cam, np.zeros((48, 64)))
    with pytest.raises(InputError, match="camera is 64x48"):
        Observation(None, cam, np.ones((48, 60)))
    d = np.zeros((48, 64), np.float32)
    d[:, :20] = 600
    frame = Observation(None, cam, d)
    m = np.zeros((48, 64), bool)
    m[:, 40:] = True
    with pytest.raises(InputError, match="no depth under the mask"):
        est.estimate(frame, detections=[Detection2D(1, (40, 0, 24, 48), 0.9, m)])
    with pytest.raises(InputError, match="2 masks need as many obj_ids"):
        mask_detections([m, m], [1])
    with pytest.raises(InputError, match="unknown obj_id 7"):
        est.estimate(frame, detections=[Detection2D(7, (0, 0, 64, 48))])
    with pytest.raises(InputError, match="needs depth"):
        est.estimate(Observation(np.zeros((48, 64, 3), np.uint8), cam))
    with pytest.raises(InputError, match="takes an Observation"):
        est.estimate(d)
    assert len(est.estimate(frame, detections=[])) == 0  # a detector that found nothing: no estimates
    with pytest.raises(InputError, match="needs a catalog"):
        RegistrationEstimator().estimate(frame)


def test_masked_confidence_counts_only_the_unoccluded_silhouette():
    from partpose.estimators.coarse.registration import DepthScore, masked_confidence

    half_hidden = DepthScore(score=0.36, fit=0.9, coverage=0.4, n_rendered=100, n_inliers=40, n_occluded=50)
    assert masked_confidence(half_hidden) == pytest.approx(0.9**2 * 40 / 50)
    mostly_hidden = DepthScore(score=0.09, fit=0.9, coverage=0.1, n_rendered=100, n_inliers=10, n_occluded=90)
    assert masked_confidence(mostly_hidden) == pytest.approx(0.9**2 * 10 / 30)  # at least 30 % of the pixels count
    assert masked_confidence(DepthScore(0.0, 0.0, 0.0, 0)) == 0.0


def test_no_expensive_ransac_retry_for_a_tiny_instance(setup):
    from dataclasses import replace

    part, cat, est = setup
    rng = np.random.default_rng(3)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    frame = Observation(None, sc.camera, sc.depth)
    v, u = np.nonzero(sc.masks[0])
    tiny = np.zeros_like(sc.masks[0])
    cv, cu = int(np.median(v)), int(np.median(u))
    tiny[cv - 10 : cv + 10, cu - 10 : cu + 10] = True
    tiny &= sc.masks[0]
    cfg = replace(est.config, masked=replace(est.config.masked, retry_fit=1.01))  # every fit is "poor"
    always_poor = RegistrationEstimator(cat, cfg)
    r = always_poor.masked.estimate_one(frame, 1, tiny)
    assert r.extras[0]["n_target"] < 100 and r.extras[0]["stage"] == 2
    full = always_poor.masked.estimate_one(frame, 1, sc.masks[0])
    assert full.extras[0]["n_target"] >= 100 and full.extras[0]["stage"] == 3


def test_masked_icp_sees_the_observed_depth_only_when_occlusion_aware(setup):
    from dataclasses import replace

    part, cat, est = setup
    rng = np.random.default_rng(3)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    frame = Observation(None, sc.camera, sc.depth)
    for flag in (True, False):
        e = RegistrationEstimator(cat, replace(est.config, masked=replace(est.config.masked, icp_occlusion=flag)))
        seen = []
        orig = e.models.visible_points

        def spy(*a, _orig=orig, _seen=seen, **k):
            _seen.append(len(a) > 4 and a[4] is not None)
            return _orig(*a, **k)

        e.models.visible_points = spy
        r = e.masked.estimate_one(frame, 1, sc.masks[0])
        assert add_error(r.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
        assert any(seen) == flag
