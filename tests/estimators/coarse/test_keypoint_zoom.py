"""Zoom-in keypoint voting (estimators/coarse/keypoint_zoom.py, presets rgb-keypoint-zoom[+refine]): the crop geometry and
its pixel-centre convention against OpenCV's resampling, the estimator on the crops it plans, the missing weights."""

import numpy as np
import pytest
from pipeline_cases import CAMERA, GT, OBJ, _rgb_catalog
from zoom_fakes import FakeZoomKeypointNet, coordinate_image

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation
from partpose.estimators.coarse.keypoint_zoom import (
    ZoomKeypointEstimator,
    cells_to_crop,
    grid_from_full,
    points_to_full,
    zoom_affine,
    zoom_box,
)
from partpose.geometry.camera import project_points


def _boxes(n=20, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x0, y0 = rng.uniform(0, 500), rng.uniform(0, 380)
        w, h = rng.uniform(20, 140, 2)
        yield zoom_box((x0, y0, x0 + w, y0 + h), rng.uniform(1.0, 1.5), 32.0), float(rng.uniform(-20, 20))


def test_zoom_affine_is_the_dense_crop_affine_without_rotation():
    from partpose.models.dense import crop_affine

    for box, _ in _boxes(5):
        assert np.allclose(zoom_affine(box, (128, 128)), crop_affine(box, 128), atol=1e-12)
    A = zoom_affine((100.0, 50.0, 64.0), (192, 160), 0.0)  # non-square: the side maps onto the shorter edge
    assert np.allclose(A[:, :2], np.eye(2) * 160 / 64) and np.allclose(A @ [100, 50, 1], [95.5, 79.5])


def test_crop_to_output_grid_to_full_image_round_trip_below_0_01_px():
    """Issue 14's test: full-res point -> crop -> output grid -> crop -> full-res, and every output cell -> full-res
    -> its own grid index, to < 0.01 px (rotated crops included)."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for box, ang in _boxes():
        A = zoom_affine(box, (192, 192), ang)
        G = grid_from_full(A, 4)
        p = rng.uniform([0, 0], [640, 480], (50, 2))
        g = p @ G[:, :2].T + G[:, 2]
        u, v = cells_to_crop(g[:, 0], g[:, 1], 4)
        back = points_to_full(A, np.stack([u, v], 1))
        worst = max(worst, float(np.abs(back - p).max()))
        iy, ix = np.mgrid[0:48, 0:48]
        cu, cv = cells_to_crop(ix.ravel(), iy.ravel(), 4)
        full = points_to_full(A, np.stack([cu, cv], 1))
        gi = full @ G[:, :2].T + G[:, 2]
        worst = max(worst, float(np.abs(gi - np.stack([ix.ravel(), iy.ravel()], 1)).max()))
    assert worst < 0.01


def test_output_cell_centres_are_where_opencv_resamples():
    """The crop is cut by cv2.warpAffine (INTER_LINEAR) of a linear ramp image (value = full-res x, resp. y): the
    mean of a stride x stride block of the crop is the ramp at the block's centre, which must be the full-res
    position that ``cells_to_crop`` + ``points_to_full`` give that output cell, to < 0.01 px (measured: 1e-4 px max;
    a half-pixel convention slip is 0.1-0.5 px)."""
    import cv2

    ys, xs = np.mgrid[0:480, 0:640].astype(np.float32)
    errs = []
    for box, ang in _boxes(8, seed=2):
        A = zoom_affine(box, (192, 192), ang)
        warped = [cv2.warpAffine(im, A, (192, 192), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                  for im in (xs, ys)]
        cell = np.stack([w.reshape(48, 4, 48, 4).mean((1, 3)) for w in warped], -1)  # (48, 48, 2) full-res px
        iy, ix = np.mgrid[0:48, 0:48]
        cu, cv = cells_to_crop(ix, iy, 4)
        want = points_to_full(A, np.stack([cu.ravel(), cv.ravel()], 1)).reshape(48, 48, 2)
        inside = (want[..., 0] > 2) & (want[..., 0] < 637) & (want[..., 1] > 2) & (want[..., 1] < 477)
        assert inside.sum() > 500
        errs.append(np.abs(cell - want)[inside])
    e = np.concatenate(errs)
    assert e.max() < 0.01


def test_estimator_cuts_the_crops_it_plans():
    """On a coordinate image, the fake network reads each crop's origin from its pixels: the estimator's voted
    keypoints (full-res) land on the GT projections, so the crop it cut is the one its geometry maps back from."""
    from pipeline_cases import FakeKeypointNet

    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
    from partpose.eval.pose_error import add

    cat = _rgb_catalog()
    kp = np.asarray(cat[OBJ].keypoints, np.float64)
    det = KeypointPoseEstimator(FakeKeypointNet(OBJ, kp, GT, CAMERA), {OBJ: kp})
    est = ZoomKeypointEstimator(FakeZoomKeypointNet(OBJ, kp, GT, CAMERA), {OBJ: kp}, det)
    obs = Observation(coordinate_image(CAMERA), CAMERA)
    res = est.estimate(obs, cat)
    assert len(res) == 1 and res.extras[0]["source"] == "keypoint-zoom"
    uv = project_points(kp, GT, CAMERA)
    assert np.abs(res.extras[0]["keypoints_2d"] - uv).max() < 0.1
    p = res.poses[0]
    assert add(p.R, p.t, GT.R, GT.t, np.asarray(cat[OBJ].vertices, np.float64)) < 1.0
    assert res.extras[0]["cell_px"] == pytest.approx(res.extras[0]["box"][2] * 4 / 96)
    # a box shifted by 10 px gives another crop, read back to the same keypoints (the geometry follows the box)
    d = det.detect(obs, cat)[0]
    x, y, w, h = d.box_xywh
    res2 = est.estimate(obs, cat, [Detection2D(OBJ, (x + 10, y - 7, w * 1.2, h), 0.9)])
    assert np.abs(res2.extras[0]["keypoints_2d"] - uv).max() < 0.1 and res2.scores[0] <= 0.9
    assert est.estimate(obs, cat, [Detection2D(OBJ + 1, (x, y, w, h), 0.9)]).poses == []  # unknown part: skipped


def test_preset_without_weights_names_the_missing_file(tmp_path):
    from partpose.estimators.presets import make_pipeline

    cat = _rgb_catalog()
    for name in ("rgb-keypoint-zoom", "rgb-keypoint-zoom+refine"):
        with pytest.raises(InputError, match=r"no zoom-in keypoint weights are shipped yet \(missing .*"
                                             r"keypointnet_zoom_lmo\.pt\).*--weights"):
            make_pipeline(name, cat)
    with pytest.raises(InputError, match="weights file .*nope.pt not found"):
        make_pipeline("rgb-keypoint-zoom", cat, weights=tmp_path / "nope.pt")
    with pytest.raises(InputError, match="rgb-keypoint-zoom: boxes must be 'keypoint-net' or 'detector'"):
        make_pipeline("rgb-keypoint-zoom", cat, weights=tmp_path / "nope.pt", boxes="blobs")


def test_whole_image_weights_are_refused_on_first_use(tmp_path):
    """Weights of the whole-image network (zoom False) would run on crops without complaint: refused by name."""
    import torch

    from partpose.estimators.presets import make_pipeline
    from partpose.models import KeypointNet, save_weights
    from partpose.models.pvnet import PRESETS

    cat = _rgb_catalog()
    kp = {OBJ: np.asarray(cat[OBJ].keypoints, np.float64)}
    torch.manual_seed(0)
    w = tmp_path / "whole.pt"
    save_weights(w, KeypointNet(PRESETS["lite0"].replace(pretrained=False), [OBJ]), kp)
    pipe = make_pipeline("rgb-keypoint-zoom", cat, weights=w, detector=KeypointDetectorLike())
    with pytest.raises(InputError, match="whole-image keypoint network.*lite0_zoom"):
        pipe.estimate(Observation(np.zeros((480, 640, 3), np.uint8), CAMERA), cat)


class KeypointDetectorLike:
    """A detector that returns one fixed box (the stage must be built to refuse the weights)."""

    def detect(self, observation, catalog=None):
        return [Detection2D(OBJ, (300, 200, 60, 60), 0.8)]


def test_predict_cli_without_weights_is_a_one_line_error(tmp_path, capsys):
    from partpose.cli.main import main
    from partpose.data.io import write_image_atomic

    img = tmp_path / "im.png"
    write_image_atomic(img, np.zeros((48, 64, 3), np.uint8))
    cam = tmp_path / "cam.json"
    cam.write_text('{"fx": 500, "fy": 500, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}')
    rc = main(["predict", "--method", "rgb-keypoint-zoom", "--image", str(img), "--camera", str(cam), "--out",
               str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "no zoom-in keypoint weights are shipped yet" in err and "Traceback" not in err


def test_zoom_weights_are_refused_by_the_whole_image_estimator(tmp_path):
    import torch

    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
    from partpose.models import KeypointNet, save_weights
    from partpose.models.pvnet import PRESETS

    torch.manual_seed(0)
    w = tmp_path / "zoom.pt"
    save_weights(w, KeypointNet(PRESETS["lite0_zoom"].replace(pretrained=False), [OBJ]),
                 {OBJ: np.asarray(_rgb_catalog()[OBJ].keypoints, np.float64)})
    with pytest.raises(InputError, match="zoom-in keypoint network.*rgb-keypoint-zoom"):
        KeypointPoseEstimator.from_weights(w)
    est = ZoomKeypointEstimator.from_weights(w)  # and the zoom estimator takes them
    assert est.model.config.zoom and est.model.config.crop_size == (192, 192) and list(est.keypoints) == [OBJ]
