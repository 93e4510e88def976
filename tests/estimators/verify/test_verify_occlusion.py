"""The verifier on a rendered part half hidden behind a nearer block: occlusion-aware terms and explaining away."""

import dataclasses

import numpy as np
import pytest
from test_refine_verify import CAM, GT, OBJ, VIEWS, K, scene  # noqa: F401  (the refiner tests' part, camera, pose, render)

from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.verify.explained import claim, explained_fraction, footprint
from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
from partpose.geometry.pose import Pose

CONFIG = VerifyConfig(viewpoints=VIEWS)


@pytest.fixture(scope="module")
def occluded(scene):  # noqa: F811  (the imported fixture)
    """(catalog, rgb, depth, part mask, hidden mask): the refiner tests' cat in front of a wall at 900 mm, its left
    half behind a blue-grey block at 500 mm."""
    cat, rgb0, depth0 = scene
    part = depth0 < 900.0
    cols = np.flatnonzero(part.any(axis=0))
    cut = int(np.round(cols[0] + 0.45 * (cols[-1] - cols[0])))
    block = np.zeros_like(part)
    block[:, :cut] = True
    block[: int(np.flatnonzero(part.any(axis=1))[0]) - 5] = False  # the block stands below the part's top
    rgb = rgb0.copy()
    rgb[block] = (90, 160, 200)
    depth = depth0.copy()
    depth[block] = 500.0
    return cat, rgb, depth, part, part & block


def _one(pose: Pose, cfg: VerifyConfig, obs: Observation, cat, score: float = 0.5) -> tuple[float, dict]:
    est = PoseEstimates()
    est.append(OBJ, pose, score)
    out = PoseVerifier(cfg).verify(obs, cat, est)
    assert len(out) == 1, [d.extras["reason"] for d in out.dropped]
    return out.scores[0], out.extras[0]


def test_an_occluded_part_is_judged_on_what_the_camera_sees(occluded):
    cat, rgb, depth, part, hidden = occluded
    obs = Observation(rgb, CAM, depth)
    plain, ex_plain = _one(GT, dataclasses.replace(CONFIG, occlusion_aware=False), obs, cat)
    aware, ex = _one(GT, CONFIG, obs, cat)
    assert hidden.sum() > 0.3 * part.sum()  # the block hides a good part of it
    t, t0 = ex["verify"], ex_plain["verify"]
    # the visible fraction of the model's points is the unhidden fraction of its silhouette (pixels, not points:
    # the two samplings differ by a few percent)
    assert t["visible"] == pytest.approx(1 - hidden.sum() / part.sum(), abs=0.1)
    assert "visible" not in t0
    # hidden points and contour lines no longer count against it: its visible points all agree with the depth
    assert t["depth_fit"] > 0.95 > t0["depth_fit"] + 0.2
    assert t["contour"] > t0["contour"] + 0.15
    assert aware > plain and aware >= 0.5 and ex["confident"]


def test_a_pose_without_a_visible_point_of_its_own_is_not_confident_through_occlusion(occluded):
    """The cat put entirely behind the block: every point and contour line hidden -> no evidence, dropped."""
    cat, rgb, depth, part, hidden = occluded
    obs = Observation(rgb, CAM, depth)
    ys, xs = np.nonzero(depth == 500.0)
    u, v = np.median(xs), np.median(ys)
    z = 700.0
    behind = Pose(GT.R, np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]))
    est = PoseEstimates()
    est.append(OBJ, behind, 0.5)
    out = PoseVerifier(CONFIG).verify(obs, cat, est)
    assert len(out) + len(out.dropped) == 1
    assert len(out) == 0 or not out.extras[0]["confident"]
    if len(out) == 0:
        assert "hidden" in out.dropped[0].extras["reason"]


def test_pixels_a_confident_pose_explains_are_no_evidence_for_another(occluded):
    """The same pose twice (two separate estimates): the first keeps its confidence, the second's every
    depth-agreeing point lies in pixels the first claims -> confidence 0."""
    cat, rgb, depth, _, _ = occluded
    obs = Observation(rgb, CAM, depth)
    est = PoseEstimates()
    est.append(OBJ, GT, 0.5)
    est.append(OBJ, GT, 0.4)
    out = PoseVerifier(CONFIG).verify(obs, cat, est)
    assert len(out) == 2
    (s0, s1), (e0, e1) = out.scores, out.extras
    assert e0["explained"] == 0.0 and e0["confident"] and s0 >= 0.5
    assert e1["explained"] == pytest.approx(1.0) and s1 == pytest.approx(0.0) and not e1["confident"]
    off = dataclasses.replace(CONFIG, explain_away=False)
    assert all(e["confident"] for e in PoseVerifier(off).verify(obs, cat, est).extras)


def test_footprints_claim_their_own_pixels_and_not_others():
    depth = np.full((480, 640), 1000.0, np.float32)
    g = np.stack(np.meshgrid(np.linspace(-40, 40, 15), np.linspace(-40, 40, 15)), -1).reshape(-1, 2)
    pts = np.concatenate([g, np.zeros((len(g), 1))], axis=1)  # a flat 80 mm square, facing the camera
    here = Pose(np.eye(3), np.array([0.0, 0.0, 1000.0]))
    fp = footprint(depth, K, pts, here, 10.0)
    assert fp.agree.all() and len(fp.u) == 225
    # the points are 5.7 mm = 3.3 px apart at 1 m: splats of 1.5 x that close the gaps
    assert fp.radius_px == int(np.ceil(1.5 * 5.714 * K[0, 0] / 1000.0))
    mask = np.zeros(depth.shape, bool)
    assert explained_fraction(mask, fp) == 0.0
    claim(mask, fp)
    assert explained_fraction(mask, fp) == 1.0
    side = footprint(depth, K, pts, Pose(np.eye(3), np.array([40.0, 0.0, 1000.0])), 10.0)  # half overlapping
    assert explained_fraction(mask, side) == pytest.approx(8 / 15, abs=1.5 / 15)
    far = footprint(depth, K, pts, Pose(np.eye(3), np.array([200.0, 0.0, 1000.0])), 10.0)
    assert explained_fraction(mask, far) == 0.0
    # points whose depth disagrees are not evidence at all
    off = footprint(depth, K, pts, Pose(np.eye(3), np.array([0.0, 0.0, 950.0])), 10.0)
    assert not off.agree.any() and explained_fraction(mask, off) == 0.0
