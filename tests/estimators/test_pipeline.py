"""Conformance suite: every registered preset (``presets.list_presets()``) and every bare estimator follows
``base.PoseEstimator``, returns ``base.PoseEstimates`` of the right types, and finds a known answer (fake networks
computed from a ground-truth pose; a rendered depth scene for registration). A preset added later is covered
automatically: it names an existing case in ``Preset.known_answer`` or gets its own in ``pipeline_cases.CASES``."""

import numpy as np
import pytest
from pipeline_cases import CASES

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates, PoseEstimator
from partpose.estimators.pipeline import STAGES, Pipeline
from partpose.estimators.presets import get_preset, list_presets, make_pipeline, register_preset
from partpose.eval.pose_error import add
from partpose.geometry.pose import Pose


def test_registry_is_not_empty_and_has_the_builtin_presets():
    names = list_presets()
    assert names and {"rgb-keypoint", "rgb-dense", "rgbd-registration"} <= set(names)
    assert get_preset("rgbd-registration").needs_depth and not get_preset("rgb-dense").needs_depth
    with pytest.raises(InputError, match="unknown method 'nope'.*rgb-dense"):
        get_preset("nope")


def _case(name: str):
    key = get_preset(name).known_answer or name
    if key not in CASES:
        pytest.fail(f"preset {name!r} has no known-answer case: set known_answer= to one of {sorted(CASES)} in its "
                    "register_preset call, or add a case to tests/estimators/pipeline_cases.py CASES")
    return CASES[key]()


def check_estimates(res, catalog) -> None:
    """Output types every estimator must return."""
    assert isinstance(res, PoseEstimates)
    n = len(res)
    assert len(res.obj_ids) == len(res.scores) == len(res.extras) == n
    for oid, pose, score, extras in res:
        assert isinstance(oid, int) and oid in catalog
        assert isinstance(pose, Pose) and np.allclose(pose.R @ pose.R.T, np.eye(3), atol=1e-5)
        assert np.isfinite(pose.t).all() and pose.t[2] > 0
        assert isinstance(score, float) and 0.0 <= score <= 1.0
        assert isinstance(extras, dict) and isinstance(extras.get("source"), str) and extras["source"]
    assert all(isinstance(v, float) for v in res.timings.values())


def check_known_answer(res, case) -> None:
    best = res.best(case.obj_id)
    assert best is not None, f"no estimate of obj {case.obj_id}"
    pose = best[0]
    err = add(pose.R, pose.t, case.gt.R, case.gt.t, np.asarray(case.catalog[case.obj_id].vertices, np.float64))
    assert err < case.tol_mm, f"ADD {err:.2f} mm >= {case.tol_mm:.2f} mm"


@pytest.mark.parametrize("name", list_presets())
def test_preset_conforms_and_finds_the_known_answer(name):
    case = _case(name)
    pipe = make_pipeline(name, case.catalog, **case.overrides)
    assert isinstance(pipe, Pipeline) and isinstance(pipe, PoseEstimator) and pipe.name == name
    res = pipe.estimate(case.observation, case.catalog)
    check_estimates(res, case.catalog)
    assert set(STAGES) <= set(res.timings) and res.timings["total"] >= res.timings["coarse"] > 0
    check_known_answer(res, case)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bare_estimator_conforms_and_finds_the_known_answer(name):
    case = CASES[name]()
    assert isinstance(case.bare, PoseEstimator)
    res = case.bare.estimate(case.observation, case.catalog)
    check_estimates(res, case.catalog)
    check_known_answer(res, case)


@pytest.mark.parametrize("name", list_presets())
def test_preset_refuses_a_missing_modality_with_a_clear_error(name):
    from partpose.geometry.camera import Camera

    p = get_preset(name)
    case = _case(name)
    cam = Camera(np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]]), 64, 48)
    pipe = make_pipeline(name, case.catalog, **case.overrides)
    if p.needs_depth:
        with pytest.raises(InputError, match="needs depth"):
            pipe.estimate(Observation(np.zeros((48, 64, 3), np.uint8), cam), case.catalog)
    if p.needs_rgb:
        with pytest.raises(InputError, match="needs an RGB image"):
            pipe.estimate(Observation(None, cam, np.full((48, 64), 500.0, np.float32)), case.catalog)


class _Shift:
    """A refiner that moves every pose by +1 mm in x (a known effect on the output) and a verifier that halves
    scores: the pipeline must apply both, in order, and time them."""

    def refine(self, observation, catalog, estimates):
        out = PoseEstimates(timings=dict(estimates.timings))
        for o, p, s, e in estimates:
            out.append(o, Pose(p.R, p.t + [1.0, 0, 0]), s, {**e, "refined": True})
        return out

    def verify(self, observation, catalog, estimates):
        out = PoseEstimates(timings=dict(estimates.timings))
        for o, p, s, e in estimates:
            out.append(o, p, s / 2, {**e, "verify": {"half": True}})
        return out


def test_pipeline_chains_detector_refiners_and_verifier():
    case = CASES["rgb-dense"]()
    base = make_pipeline("rgb-dense", case.catalog, **case.overrides)
    plain = base.estimate(case.observation, case.catalog)
    stage = _Shift()
    pipe = Pipeline(base.coarse, detector=base.detector, refiners=(stage, stage), verifier=stage, name="t")
    res = pipe.estimate(case.observation, case.catalog)
    assert np.allclose(res.poses[0].t, plain.poses[0].t + [2.0, 0, 0], atol=1e-6)
    assert res.scores[0] == pytest.approx(plain.scores[0] / 2)
    assert res.extras[0]["refined"] and res.extras[0]["source"] == "dense" and "coarse.network" in res.timings
    # detections given to the pipeline replace its detector's: an empty list gives no pose
    assert len(pipe.estimate(case.observation, case.catalog, detections=[])) == 0
    far = [Detection2D(1, (0, 0, 20, 20), 0.9)]  # a box far from the part: the dense net sees no face -> no pose
    assert len(base.estimate(case.observation, case.catalog, detections=far)) == 0
    with pytest.raises(TypeError, match="does not follow base.Refiner"):
        Pipeline(base.coarse, refiners=(object(),))


def test_register_preset_extends_the_registry():
    def factory(catalog, weights=None, **over):
        return make_pipeline("rgb-dense", catalog, weights=weights, **over)

    register_preset("test-dense-copy", factory, "a copy for this test", known_answer="rgb-dense")
    try:
        assert "test-dense-copy" in list_presets()
        with pytest.raises(ValueError, match="already registered"):
            register_preset("test-dense-copy", factory, "again")
        case = _case("test-dense-copy")
        check_known_answer(make_pipeline("test-dense-copy", case.catalog, **case.overrides).estimate(
            case.observation, case.catalog), case)
    finally:
        from partpose.estimators.presets import registry

        registry._PRESETS.pop("test-dense-copy")


def test_rgb_presets_refine_with_the_edge_term_and_rgbd_without():
    """The RGB-only refined presets use ``refine.EDGE_OPTION`` (measured better from far starts, docs/refine.md);
    the RGB-D preset keeps the region + depth defaults that its real-frame results were measured with."""
    from pathlib import Path

    from partpose.data.catalog import Catalog
    from partpose.estimators.refine.region import EDGE_OPTION, RefineConfig, RegionRefiner

    cat = Catalog.from_dir(Path(__file__).resolve().parents[2] / "examples" / "lmo_mini" / "models")
    for name, weight in (("rgb-dense+refine", 1.0), ("rgb-keypoint+refine", 1.0), ("rgbd-registration+refine", 0.0)):
        refiners = [r for r in make_pipeline(name, cat).refiners if isinstance(r, RegionRefiner)]
        assert len(refiners) == 1, name
        assert refiners[0].config.edge_weight == weight, name
    assert RefineConfig(**EDGE_OPTION).edges.min_contrast == 0.4
    custom = RefineConfig(iterations=(1, 1, 1, 1))  # an explicit refine config wins over the preset's default
    r = [r for r in make_pipeline("rgb-dense+refine", cat, refine=custom).refiners if isinstance(r, RegionRefiner)]
    assert r[0].config is custom
