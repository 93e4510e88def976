import json

import numpy as np
import pytest

from partpose.errors import InputError
from partpose.estimators.base import Observation
from partpose.estimators.common.depth import (
    SgbmMatcher,
    check_depth,
    check_mask,
    depth_to_cloud,
    disparity_to_depth,
    stereo_depth,
)
from partpose.geometry.camera import Camera

K = np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]])
CAM = Camera(K, 64, 48)


def test_bad_depth_is_a_clear_error():
    with pytest.raises(InputError, match="empty"):
        check_depth(np.zeros((0, 0)))
    with pytest.raises(InputError, match="all zero"):
        check_depth(np.zeros((48, 64)), CAM)
    with pytest.raises(InputError, match="NaN"):
        check_depth(np.full((48, 64), np.nan), CAM)
    with pytest.raises(InputError, match="camera is 64x48"):
        check_depth(np.ones((40, 64)), CAM)
    with pytest.raises(InputError, match="single-channel"):
        check_depth(np.ones((48, 64, 3)), CAM)


def test_mask_checks():
    d = np.zeros((48, 64), np.float32)
    d[:, :32] = 800
    with pytest.raises(InputError, match="empty"):
        check_mask(np.zeros_like(d), d)
    m = np.zeros_like(d, dtype=bool)
    m[:, 40:] = True
    with pytest.raises(InputError, match="no depth under the mask"):
        check_mask(m, d)
    with pytest.raises(InputError, match="mask is"):
        check_mask(np.ones((10, 10)), d)
    with pytest.raises(InputError, match="image is 10x10 but the camera is 64x48"):
        Observation(np.zeros((10, 10, 3), np.uint8), CAM, d)


def test_cloud_of_a_plane_has_camera_facing_normals():
    d = np.full((48, 64), 1000.0, np.float32)
    pcd = depth_to_cloud(d, CAM)
    pts, n = np.asarray(pcd.points), np.asarray(pcd.normals)
    assert len(pts) == 48 * 64 and np.allclose(pts[:, 2], 1000)
    assert np.all(n[:, 2] < -0.99)


def test_depth_observation_from_files(tmp_path):
    from partpose.data.io import write_depth_atomic

    d = np.full((48, 64), 750.0)
    d[0, 0] = 123.4
    write_depth_atomic(tmp_path / "d.png", d, depth_scale=0.1)
    (tmp_path / "cam.json").write_text(json.dumps({**CAM.to_dict(), "depth_scale": 0.1}))
    f = Observation.from_files(tmp_path / "cam.json", depth_path=tmp_path / "d.png")
    assert f.image is None and f.depth.dtype == np.float32 and np.allclose(f.depth[1:], 750.0)
    assert f.depth[0, 0] == pytest.approx(123.4, abs=0.05)  # stored in 0.1 mm units
    g = Observation.from_files(tmp_path / "cam.json", depth_path=tmp_path / "d.png", depth_scale=0.2)
    assert np.allclose(g.depth[1:], 1500.0)  # the argument wins over the JSON's depth_scale
    write_depth_atomic(tmp_path / "z.png", np.zeros((48, 64)))
    with pytest.raises(InputError, match="all zero"):
        Observation.from_files(tmp_path / "cam.json", depth_path=tmp_path / "z.png")


def test_stereo_sgbm_recovers_a_fronto_parallel_plane():
    rng = np.random.default_rng(0)
    h, w, disp = 120, 320, 16
    tex = (rng.random((h, w + disp)) * 255).astype(np.uint8)
    import cv2

    tex = cv2.GaussianBlur(tex, (3, 3), 0)
    left, right = tex[:, :w], tex[:, disp:]  # a point at x_l in the left image is at x_l - disp in the right
    cam = Camera(np.array([[400.0, 0, 159.5], [0, 400.0, 59.5], [0, 0, 1]]), w, h)
    depth = stereo_depth(left, right, cam, baseline_mm=50.0, matcher=SgbmMatcher())
    z = depth[20:-20, 150:-20]  # SGBM leaves the first min+num disparities columns invalid
    good = z > 0
    assert good.mean() > 0.8
    assert abs(np.median(z[good]) - 400.0 * 50.0 / disp) < 20.0
    assert disparity_to_depth(np.array([0.0, 10.0]), 400.0, 50.0).tolist() == [0.0, 2000.0]
    with pytest.raises(InputError, match="baseline"):
        stereo_depth(left, right, cam, baseline_mm=0.0)
    with pytest.raises(InputError, match="same size"):
        stereo_depth(left, right[:, :-1], cam, baseline_mm=50.0)
