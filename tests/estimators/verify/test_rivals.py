"""Rival hypotheses (``verify/rivals.py``): the rival rules in closed form, and the near-symmetric half-turns of a
pose as its rivals on rendered RGB-D scenes -- a housing seen from above (its half-turn about the view axis has the
same outline and moves only the small boss) loses its confidence, the asymmetric LM-O cat keeps it."""


import numpy as np
import pytest
from test_refine_verify import CAM, MODELS, VIEWS, render_part

from partpose.data.catalog import Catalog
from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.verify.rivals import add_s_mm, best_distinct, half_turn_rivals, pose_distance_mm, rivalled
from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

FLIPS = VerifyConfig(viewpoints=VIEWS, flip_rivals=True, rival_rule="exclusive")


def test_rival_rules_closed_form():
    assert rivalled(0.99, 0.97, "product") == pytest.approx(0.99 * 0.03)
    assert rivalled(0.99, 0.97, "exclusive") == pytest.approx(0.0297 / (1 - 0.9603))  # 0.748: clearly better
    assert rivalled(0.9, 0.9, "exclusive") == pytest.approx(0.09 / 0.19)  # a tie: 0.474, below 0.5
    for rule in ("product", "exclusive"):
        assert rivalled(0.8, 0.0, rule) == pytest.approx(0.8)
        assert rivalled(0.0, 0.9, rule) == 0.0
    with pytest.raises(ValueError):
        rivalled(0.5, 0.5, "sum")


def test_half_turns_keep_the_centre_and_turn_by_180_degrees():
    class VM:
        centre = np.array([3.0, -2.0, 10.0])

    pose = Pose(axis_angle_to_rotmat([0.3, -1.1, 0.4]), np.array([5.0, 8.0, 600.0]))
    seen = []
    out = half_turn_rivals(lambda q: seen.append(q) or 0.25, VM, pose)
    assert len(out) == 3 and len(seen) == 3 and all(c == 0.25 for _, c in out)
    for q, _ in out:
        assert np.allclose(q.apply(VM.centre[None]), pose.apply(VM.centre[None]))
        assert np.trace(pose.R.T @ q.R) == pytest.approx(-1.0)  # a rotation by 180 degrees


def test_a_half_turn_that_add_s_counts_as_the_same_answer_is_no_rival():
    """Corners of a 40 x 20 mm rectangle: the half-turn about z maps them onto each other (ADD-S 0) while every
    corner moves to the opposite one (MSSD 44.7 mm)."""
    pts = np.array([[20.0, 10, 0], [-20, 10, 0], [-20, -10, 0], [20, -10, 0]])
    pose = Pose(np.eye(3), np.array([0.0, 0, 500]))
    turned = Pose(np.diag([-1.0, -1.0, 1.0]), pose.t)
    ident = [Pose.identity()]
    assert pose_distance_mm(turned, pose, pts, ident) == pytest.approx(np.hypot(40, 20))
    assert add_s_mm(turned, pose, pts) == pytest.approx(0.0)
    group = [(turned, 0.9)]
    assert best_distinct(pose, group, pts, ident, 10.0) == 0.9  # distinct by MSSD: a rival
    assert best_distinct(pose, group, pts, ident, 10.0, same_add_s_mm=5.0) == 0.0  # the same answer by ADD-S
    assert best_distinct(pose, group, pts, ident, 50.0) == 0.0  # nearer than the tolerance


def _render(cat, oid, pose, floor_mm):
    rgb, depth = render_part(cat, oid, pose, floor_mm)
    return Observation(rgb, CAM, depth)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """{name: (catalog, obj_id, GT pose, observation)}: the housing (no colours) from straight above on a floor
    just below it, the cat of the other verifier tests on a wall."""
    import os

    os.environ["PARTPOSE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    from partpose.synth.shapes import housing, write_models

    hcat = Catalog.from_dir(write_models(tmp_path_factory.mktemp("models"), [housing()]))
    top = Pose(np.diag([1.0, -1.0, -1.0]), np.array([10.0, -5.0, 600.0]))  # its z axis (the boss) to the camera
    cat = Catalog.from_dir(MODELS)
    gt = Pose(axis_angle_to_rotmat([1.9, 0.4, -0.3]), np.array([20.0, -10.0, 700.0]))
    yield {"housing": (hcat, 104, top, _render(hcat, 104, top, 621.0)),
           "cat": (cat, 6, gt, _render(cat, 6, gt, 900.0))}
    os.environ.pop("PARTPOSE_CACHE", None)


def _verified(cfg, cat, oid, pose, obs):
    est = PoseEstimates()
    est.append(oid, pose, 0.5, {"group": 0})
    out = PoseVerifier(cfg).verify(obs, cat, est)
    assert len(out) == 1
    return out.scores[0], out.extras[0]


def test_a_near_symmetric_flip_that_fits_as_well_lowers_the_confidence(scenes):
    cat, oid, pose, obs = scenes["housing"]
    alone, _ = _verified(VerifyConfig(viewpoints=VIEWS), cat, oid, pose, obs)
    conf, ex = _verified(FLIPS, cat, oid, pose, obs)
    assert ex["unrivalled_confidence"] == pytest.approx(alone)  # the pose itself scores as without the rule
    assert alone > 0.5 and ex["flip_rival_confidence"] > 0.5  # both the pose and its half-turn look right ...
    assert conf == pytest.approx(rivalled(alone, ex["flip_rival_confidence"], "exclusive"))
    assert conf < alone - 0.1 and not ex["confident"]  # ... so the pose is not confident (0.92 vs 0.92: 0.48)
    assert ex["located_confidence"] == pytest.approx(alone)  # the part is there all the same
    off, _ = _verified(VerifyConfig(viewpoints=VIEWS, rival_rule="exclusive"), cat, oid, pose, obs)
    assert off == pytest.approx(alone)  # flip_rivals off: a single hypothesis has no rival


def test_an_asymmetric_part_keeps_its_confidence(scenes):
    cat, oid, pose, obs = scenes["cat"]
    conf, ex = _verified(FLIPS, cat, oid, pose, obs)
    assert ex["unrivalled_confidence"] > 0.5
    assert ex["flip_rival_confidence"] < 0.1  # its half-turns do not fit
    assert conf == pytest.approx(rivalled(ex["unrivalled_confidence"], ex["flip_rival_confidence"], "exclusive"))
    assert conf > ex["unrivalled_confidence"] - 0.02


def test_only_the_rgbd_preset_uses_flip_rivals():
    from partpose.estimators.presets import make_pipeline

    cat = Catalog.from_dir(MODELS)
    v = make_pipeline("rgbd-registration+refine", cat).verifier.config
    assert v.flip_rivals and v.rival_rule == "exclusive"
    v = make_pipeline("rgb-template+refine", cat).verifier.config
    assert not v.flip_rivals and v.rival_rule == "product"
