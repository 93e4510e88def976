"""Training-free template search (estimators/coarse/template.py) on a rendered part (real OpenGL renderer)."""

from dataclasses import replace

import numpy as np
import pytest
from pipeline_cases import CAMERA, GT, K_LMO, OBJ, GivenBoxes, case_rgb_template

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation
from partpose.estimators.coarse.template import (
    PaddedMaps,
    TemplateSearchConfig,
    candidate_pose,
    distinct,
    ray_rotation,
    response_maps,
    search_box,
)
from partpose.estimators.presets import make_pipeline


def rot_err_deg(R, R_gt) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    import os

    old = os.environ.get("PARTPOSE_CACHE")
    os.environ["PARTPOSE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield case_rgb_template()
    if old is None:
        os.environ.pop("PARTPOSE_CACHE", None)
    else:
        os.environ["PARTPOSE_CACHE"] = old


def test_search_with_the_true_box_has_the_true_rotation_in_its_top_k(case):
    stage, det = case.bare.stage, case.bare.detections[0]
    res = stage.estimate(case.observation, case.catalog, [det])
    k = stage.config.top_k
    assert len(res) == k and all(e["group"] == 0 for e in res.extras)
    assert [e["rank"] for e in res.extras] == list(range(k))
    errs = [rot_err_deg(p.R, GT.R) for p in res.poses]
    assert min(errs) < 10.0, f"rotation errors of the top {k}: {np.round(errs, 1)}"
    best = res.poses[int(np.argmin(errs))]
    c = best.apply(case.catalog[OBJ].bbox_corners.mean(axis=0)[None])[0]
    c_gt = GT.apply(case.catalog[OBJ].bbox_corners.mean(axis=0)[None])[0]
    assert abs(c[2] - c_gt[2]) < 0.08 * c_gt[2]  # the distance from the box size
    # hypotheses of one box are distinct rotations
    R = np.stack([p.R for p in res.poses])
    pair = [rot_err_deg(R[i], R[j]) for i in range(k) for j in range(i + 1, k)]
    assert min(pair) >= stage.config.distinct_deg - 1e-6


def test_refine_and_verify_pick_the_true_pose_with_confidence(case):
    pipe = make_pipeline("rgb-template+refine", case.catalog, **case.overrides)
    res = pipe.estimate(case.observation, case.catalog)
    assert len(res) == 1  # one group per box: the verifier keeps its best
    pose, score = res.best(OBJ)
    pts = np.asarray(case.catalog[OBJ].vertices, np.float64)
    add = np.linalg.norm(pose.apply(pts) - GT.apply(pts), axis=1).mean()
    # confident by the image terms (a verifier that also discounts rival hypotheses may report less: the group holds
    # a contour-alike twin)
    conf = res.extras[0].get("unrivalled_confidence", score)
    assert add < 9.0 and conf >= pipe.min_score, (add, conf)
    assert rot_err_deg(pose.R, GT.R) < 3.0


def test_blank_image_gives_no_confident_pose(case):
    det = case.bare.detections[0]
    blank = Observation(np.full((480, 640, 3), 90, np.uint8), CAMERA)
    pipe = make_pipeline("rgb-template+refine", case.catalog, detector=GivenBoxes([det]), search=case.overrides["search"])
    coarse = pipe.coarse.estimate(blank, case.catalog, [det])
    assert len(coarse) == pipe.coarse.config.top_k and max(coarse.scores) == 0.0  # no edge answers any template
    res = pipe.estimate(blank, case.catalog)
    assert len(res) + len(res.dropped) > 0
    assert all(s < pipe.min_score for s in res.scores), res.scores


def test_response_maps_of_a_step_edge():
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, 20:] = 200  # vertical edge between columns 19 and 20: gradient along +x (orientation 0)
    m = response_maps(img, 8, 2, 12.0)
    assert m.shape == (8, 40, 40)
    assert m[0, 20, 19] == pytest.approx(1.0)  # a template normal along the gradient
    assert m[1, 20, 19] == pytest.approx(np.cos(np.pi / 8), abs=1e-6)  # one bin (22.5 deg) off
    assert m[4, 20, 19] == pytest.approx(0.0, abs=1e-6)  # a template normal along the edge
    assert m[0, 20, 22] > 0.9 and m[0, 20, 23] == 0.0  # spread 2 px: the edge pixels are columns 19, 20
    assert m[:, 20, 5].max() == 0.0  # far from the edge
    pm = PaddedMaps(m)
    u = np.array([[19.0, 5.0, -50.0]])
    assert pm.score(u, np.full_like(u, 20.0), np.zeros_like(u, np.int32))[0] == pytest.approx(m[0, 20, 19] / 3, 1e-5)


def test_candidate_pose_puts_the_centre_on_its_pixel_at_the_range_of_its_scale(case):
    stage, det = case.bare.stage, case.bare.detections[0]
    tpl = stage.templates(case.catalog[OBJ])
    maps = stage.maps(case.observation.image)
    cands = search_box(maps[0], maps[1], tpl, det.box_xywh, stage.config)
    assert len(cands) == stage.config.fine_keep and np.all(np.diff(cands.score) <= 1e-7)
    for i in (0, 7):
        p = candidate_pose(tpl, cands, i, K_LMO)
        c = p.apply(tpl.centre[None])[0]
        uv = K_LMO @ c / c[2]
        assert np.allclose(uv[:2], cands.centre_px[i], atol=1e-6)
        f = 0.5 * (K_LMO[0, 0] + K_LMO[1, 1])
        assert np.linalg.norm(c) == pytest.approx(f / cands.px_per_mm[i], rel=1e-6)
    r = np.array([0.3, -0.2, 1.0])
    assert np.allclose(ray_rotation(r) @ [0, 0, 1.0], r / np.linalg.norm(r))


def test_distinct_keeps_rotations_apart():
    from partpose.geometry.rotations import axis_angle_to_rotmat

    Rs = np.stack([axis_angle_to_rotmat([0, 0, np.radians(a)]) for a in (0, 5, 30, 33, 60)])
    assert distinct(Rs, 20.0, 10) == [0, 2, 4]
    assert distinct(Rs, 20.0, 2) == [0, 2]


@pytest.mark.parametrize("bad", [{"inplane_step_deg": 0}, {"n_points": 3}, {"orientations": 1},
                                 {"spread_px": -1}, {"top_k": 0}, {"scales": (0.9, -1.0)}, {"shifts_frac": ()},
                                 {"blur_px": -0.5}, {"distinct_deg": -1}, {"aspect_sigma": -0.1},
                                 {"fine_orientations": 40}])
def test_bad_config_values_are_input_errors(bad):
    with pytest.raises(InputError, match="template search"):
        replace(TemplateSearchConfig(), **bad)


def test_detections_are_required_and_weights_refused(case):
    stage = case.bare.stage
    assert len(stage.estimate(case.observation, case.catalog, [])) == 0
    other = Detection2D(OBJ + 1, (10, 10, 20, 20))
    assert len(stage.estimate(case.observation, case.catalog, [other])) == 0  # not in the catalog
    with pytest.raises(InputError, match="needs a catalog"):
        stage.estimate(case.observation, None, [other])
    with pytest.raises(InputError, match="no network of its own"):
        make_pipeline("rgb-template+refine", case.catalog, weights="x.pt")


def test_union_detector_keeps_each_object_box_once_and_bad_boxes_are_refused(case):
    from partpose.estimators.presets.stages import UnionDetector, box_iou

    a = Detection2D(OBJ, (100, 100, 50, 40))
    near = Detection2D(OBJ, (102, 101, 50, 40))  # IoU 0.88 with a
    far = Detection2D(OBJ, (300, 200, 50, 40))
    other = Detection2D(OBJ + 1, (101, 100, 50, 40))
    assert box_iou(a.box_xywh, near.box_xywh) == pytest.approx(48 * 39 / (2 * 2000 - 48 * 39))
    u = UnionDetector([GivenBoxes([a, other]), GivenBoxes([near, far])])
    assert u.detect(case.observation) == [a, other, far]
    with pytest.raises(InputError, match="boxes must be"):
        make_pipeline("rgb-template+refine", case.catalog, boxes="gt")
