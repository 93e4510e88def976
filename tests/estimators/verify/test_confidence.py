"""The calibrated confidence in closed form: the RGB-D model, the image check inside it (the RGB-D pipeline's own
``rgbd_image_models`` when the calibration has them, else the RGB-only model), and the threshold mapping."""

import numpy as np
import pytest

from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig

RGB = ["contour", "separation", "edge", "colour"]
RGBD = RGB + ["depth_fit", "depth_close", "depth_violation"]
TERMS = {"contour": 1.0, "separation": 0.85, "edge": 0.10, "colour": 0.12, "depth_fit": 0.86, "depth_close": 0.35,
         "depth_violation": 0.14}  # the real LM-O frame's wrong ape: the image's colour and edges disagree


def sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


def logit(p):
    return np.log(p / (1 - p))


def calibration(image_models: bool) -> dict:
    cal = {"threshold": 0.5, "kind_thresholds": {"rgbd": 0.05, "rgb_in_rgbd": 0.47, "rgbd_image": 0.6},
           "models": {"+".join(RGBD): {"terms": RGBD, "w": [5.0, 7.0, 0.0, 2.0, 4.0, 3.5, -7.0], "b": -7.0},
                      "+".join(RGB): {"terms": RGB, "w": [-0.9, 9.0, -0.7, 2.5], "b": -5.9}}}
    if image_models:  # colour and edges weigh here
        cal["rgbd_image_models"] = {"+".join(RGB): {"terms": RGB, "w": [1.0, 2.0, 4.0, 6.0], "b": -5.0}}
    return cal


def expected(cal: dict, image_key: str, image_models: dict) -> float:
    def mapped(z, kind):
        return sigmoid(z - logit(cal["kind_thresholds"][kind]) + logit(0.5))

    m = cal["models"]["+".join(RGBD)]
    p_rgbd = mapped(np.dot(m["w"], [TERMS[k] for k in RGBD]) + m["b"], "rgbd")
    mi = image_models["+".join(RGB)]
    p_img = mapped(np.dot(mi["w"], [TERMS[k] for k in RGB]) + mi["b"], image_key)
    return float(min(p_rgbd, p_img))


@pytest.mark.parametrize("image_models", [False, True])
def test_rgbd_confidence_is_the_smaller_of_the_rgbd_model_and_the_image_check(image_models):
    cal = calibration(image_models)
    ver = PoseVerifier(VerifyConfig(), calibration=cal)
    got = ver.confidence(TERMS)
    if image_models:
        want = expected(cal, "rgbd_image", cal["rgbd_image_models"])
        assert got == pytest.approx(want, rel=1e-9) and got < 0.5  # refused: colour and edge disagree
    else:
        want = expected(cal, "rgb_in_rgbd", cal["models"])
        assert got == pytest.approx(want, rel=1e-9) and got > 0.5  # the RGB-only model lets it through


def test_image_models_do_not_change_rgb_only_confidence():
    rgb_terms = {k: TERMS[k] for k in RGB}
    a = PoseVerifier(VerifyConfig(), calibration=calibration(False)).confidence(rgb_terms)
    b = PoseVerifier(VerifyConfig(), calibration=calibration(True)).confidence(rgb_terms)
    assert a == b and 0 < a < 1
