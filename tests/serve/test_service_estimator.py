"""The service holds a ``base.PoseEstimator``: presets by name, ``auto`` (registration for requests with depth),
user factories; no duck typing (a non-estimator is refused)."""

import json

import numpy as np
import pytest

from partpose.errors import InputError
from partpose.estimators.base import PoseEstimator
from partpose.estimators.pipeline import Pipeline
from partpose.serve.estimator import ByModality, load_estimator


def test_load_presets_auto_and_factories(mini_catalog, tmp_path):
    est = load_estimator("rgb-keypoint", mini_catalog)
    assert isinstance(est, Pipeline) and est.name == "rgb-keypoint"
    auto = load_estimator("auto", mini_catalog)
    assert isinstance(auto, ByModality) and isinstance(auto, PoseEstimator)
    assert (auto.with_depth.name, auto.rgb_only.name) == ("rgbd-registration+refine", "rgb-dense+refine")
    blob = load_estimator("blob_estimator:BlobEstimator", mini_catalog)
    assert type(blob).__name__ == "BlobEstimator"
    with pytest.raises(InputError, match="not a preset"):
        load_estimator("no-such-preset")
    with pytest.raises(InputError, match="'registration' is gone: use 'rgbd-registration'"):
        load_estimator("registration")
    (tmp_path / "bad.py").write_text("class NotAnEstimator:\n    pass\n")
    with pytest.raises(InputError, match="has no estimate"):
        load_estimator(f"{tmp_path / 'bad.py'}:NotAnEstimator")


def test_service_refuses_a_non_estimator(mini_catalog):
    from partpose.serve.service import PoseService

    with pytest.raises(TypeError, match="not a base.PoseEstimator"):
        PoseService(object(), mini_catalog)


@pytest.mark.slow
def test_auto_service_registers_the_bundled_rgbd_frame(mini_catalog, lmo_image_bytes, lmo_depth_bytes, camera_json):
    """A request with depth runs rgbd-registration (the README's main job): at least 6 of the 8 parts of the real
    LM-O frame within ADD(-S) 0.1 d of the ground truth."""
    from serve_helpers import MINI

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.eval.pose_error import add, adi
    from partpose.serve.service import PoseService

    svc = PoseService(load_estimator("auto", mini_catalog), mini_catalog)
    res = svc.run(lmo_image_bytes, camera_json, depth=lmo_depth_bytes)
    body = res.to_json()
    assert len(body["poses"]) == 8 and json.dumps(body)
    cat = Catalog.from_dir(MINI / "models_eval")
    ok = 0
    for g in BopDataset(MINI, "test").gt(2, 3):
        d = max((d for d in res.detections if d.obj_id == g.obj_id), key=lambda d: d.score)
        info = cat.info(g.obj_id)
        err = (adi if info.get("symmetries_discrete") or info.get("symmetries_continuous") else add)(
            d.cam_from_obj.R, d.cam_from_obj.t, g.cam_from_obj.R, g.cam_from_obj.t,
            np.asarray(cat[g.obj_id].vertices, np.float64))
        ok += err < 0.1 * info["diameter"]
    assert ok >= 6


def test_confidence_threshold_is_the_verifier_threshold_of_the_pipeline_that_runs():
    from partpose.estimators.base import Observation
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig
    from partpose.geometry.camera import Camera
    from partpose.serve.estimator import confidence_threshold

    class Nothing:
        def estimate(self, observation, catalog, detections=None):
            from partpose.estimators.base import PoseEstimates

            return PoseEstimates()

    verified = Pipeline(Nothing(), verifier=PoseVerifier(VerifyConfig(threshold=0.7)))
    bare = Pipeline(Nothing())
    assert confidence_threshold(verified) == 0.7 and confidence_threshold(bare) == 0.0
    assert confidence_threshold(Nothing()) == 0.0
    cam = Camera(np.array([[100.0, 0, 15.5], [0, 100.0, 11.5], [0, 0, 1]]), 32, 24)
    rgb = np.zeros((24, 32, 3), np.uint8)
    auto = ByModality(verified, bare)
    assert confidence_threshold(auto, Observation(rgb, cam, np.full((24, 32), 500.0))) == 0.7
    assert confidence_threshold(auto, Observation(rgb, cam)) == 0.0
    assert confidence_threshold(auto) == 0.7  # no observation: the stricter
