import numpy as np
import pytest

from partpose.errors import InputError
from partpose.geometry.camera import Camera, backproject_depth, project, project_points, undistort_points
from partpose.geometry.pose import Pose

K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1]])


def test_project_known_answer():
    uv = project(np.array([[0.0, 0.0, 1000.0], [100.0, -50.0, 1000.0]]), K)
    np.testing.assert_allclose(uv[0], [325.2611, 242.04899])
    np.testing.assert_allclose(uv[1], [325.2611 + 57.24114, 242.04899 - 28.6785215])


def test_backproject_roundtrip():
    depth = np.zeros((480, 640), np.float32)
    depth[100:110, 200:220] = 800.0
    pts, vu = backproject_depth(depth, K)
    uv = project(pts, K)
    np.testing.assert_allclose(uv, vu[:, ::-1], atol=1e-6)
    assert np.allclose(pts[:, 2], 800.0)


def test_distortion_via_opencv_roundtrip():
    cam = Camera(K, 640, 480, [0.1, -0.05, 0.001, 0.0005, 0.0])
    pts = np.random.default_rng(0).uniform([-450, -350, 900], [450, 350, 1100], size=(50, 3))
    uv = project_points(pts, Pose.identity(), cam)
    ideal = project(pts, K)
    assert np.abs(uv - ideal).max() > 1.0  # distortion does something
    np.testing.assert_allclose(undistort_points(uv, cam), ideal, atol=1e-3)


def test_camera_validation():
    with pytest.raises(InputError, match="NaN"):
        Camera(np.full(9, np.nan), 640, 480)
    with pytest.raises(InputError, match="positive"):
        Camera(np.diag([-1.0, 1, 1]), 640, 480)
    with pytest.raises(InputError, match="missing field"):
        Camera.from_dict({"cam_K": K.reshape(-1).tolist(), "width": 640})
    c = Camera.from_dict({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480})
    assert Camera.from_dict(c.to_dict()).K.tolist() == c.K.tolist()


def test_scaled_camera_projects_consistently():
    cam = Camera(K, 640, 480)
    half = cam.scaled(0.5)
    p = np.array([[30.0, 20.0, 700.0]])
    uv_full = project(p, cam.K)[0]
    uv_half = project(p, half.K)[0]
    # pixel-centre convention: u_half = (u_full + 0.5) * 0.5 - 0.5
    np.testing.assert_allclose(uv_half, (uv_full + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert (half.width, half.height) == (320, 240)
