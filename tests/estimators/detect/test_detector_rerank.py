"""The detector stage's colour re-ranking: chromaticity histograms (closed form), the agreement of a box with a
CAD model's colours, and the shipped detector's boxes re-scored as peak x agreement on the bundled real frame."""

from pathlib import Path

import numpy as np
import pytest

from partpose.estimators.detect.detector import chromaticity_histogram, colour_agreement

LMO_MINI = Path(__file__).resolve().parents[3] / "examples" / "lmo_mini"


def test_chromaticity_histogram_is_brightness_free_and_skips_dark_pixels():
    red = np.array([[200, 50, 50]] * 10)
    h = chromaticity_histogram(red, bins=4)
    assert h.shape == (4, 4) and h.sum() == pytest.approx(1.0)
    # r = 200/300 -> bin 2, g = 50/300 -> bin 0: 10 counts + 0.5 prior of 16 x 0.5 + 10
    assert h[2, 0] == pytest.approx(10.5 / 18.0)
    np.testing.assert_allclose(chromaticity_histogram(red // 2 + 1, bins=4), h)  # half as bright, same chromaticity
    dark = np.vstack([red, [[10, 40, 5]] * 50])  # sum 55 < 60: left out
    np.testing.assert_allclose(chromaticity_histogram(dark, bins=4), h)


def test_colour_agreement_prefers_the_box_on_the_parts_colour():
    img = np.full((100, 200, 3), 128, np.uint8)
    img[20:80, 10:90] = (210, 40, 40)  # a red part
    img[20:80, 110:190] = (40, 200, 60)  # a green one
    red_model = chromaticity_histogram(np.array([[205, 45, 40], [215, 38, 42]] * 1000))  # the part's chromaticity bin
    on_red = colour_agreement(img, (10, 20, 90, 80), red_model)
    on_green = colour_agreement(img, (110, 20, 190, 80), red_model)
    assert on_red > 0.95 and on_green < 0.2
    assert colour_agreement(img, (300, 300, 310, 310), red_model) == 0.0  # box outside the image


def test_shipped_detector_scores_are_peak_times_colour_agreement_on_the_real_frame():
    from partpose.data.catalog import Catalog
    from partpose.data.io import read_image
    from partpose.estimators.base import Observation
    from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage
    from partpose.geometry.camera import Camera

    cat = Catalog.from_dir(LMO_MINI / "models")
    img = read_image(LMO_MINI / "test" / "000002" / "rgb" / "000003.png", "color")
    obs = Observation(img, Camera.from_json(LMO_MINI / "camera.json"))
    plain = KeypointDetectorStage(DetectorStageConfig(colour_rerank=0.0, top_k=10)).detect(obs, cat)
    stage = KeypointDetectorStage(DetectorStageConfig(colour_rerank=1.0, top_k=1, rerank_candidates=10))
    got = stage.detect(obs, cat)
    assert len(got) >= 4 and len({d.obj_id for d in got}) == len(got)  # one box per part
    for d in got:
        assert d.score == pytest.approx(d.extras["peak_score"] * d.extras["colour"], rel=1e-9)
        hist = stage._model_hist(d.obj_id, cat)
        assert d.extras["colour"] == pytest.approx(colour_agreement(img, d.box_xyxy, hist))
        # the kept box is the best product among the part's 10 best peaks
        cands = [p for p in plain if p.obj_id == d.obj_id]
        assert cands
        best = max(p.score * colour_agreement(img, p.box_xyxy, hist) for p in cands)
        assert d.score == pytest.approx(best, rel=1e-6)
