"""Hard hand-eye sets: rendered lens distortion, motion blur, fewer views, noisier corners, wrong robot poses."""

import json

import numpy as np
import pytest

from partpose.geometry.camera import Camera, project_points
from partpose.geometry.pose import Pose
from partpose.robot.board import Detection, board_pose, detect_charuco
from partpose.robot.handeye import View, calibrate_from_files, pose_error, solve
from partpose.robot.synthetic import HARD_DIST, Conditions, default_camera, make_set, motion_blur_kernel, write_set

SMALL = default_camera(640, 512, 900.0)


def _views(s, camera, noise_px, seed=0):
    rng = np.random.default_rng(seed)
    views = []
    for n, im, b in zip(s.names, s.images, s.base_from_gripper):
        d = detect_charuco(im, s.board, camera)
        d = Detection(d.ids, d.uv + rng.normal(0, noise_px, d.uv.shape), d.xyz)
        P, rms = board_pose(d, camera)
        views.append(View(n, b, d, P, rms))
    return views


def test_distorted_render_shows_distorted_corners():
    """The detector finds the corners where OpenCV's distortion model puts them (0.07 px RMS, as on undistorted
    renders of this small camera), not where the pinhole model would (several px off towards the corners)."""
    s = make_set("eye-in-hand", 3, seed=2, camera=SMALL, supersample=2, conditions=Conditions(dist=HARD_DIST,
                                                                                          target_spread=0.35))
    np.testing.assert_array_equal(s.camera.dist, HARD_DIST)
    pinhole = Camera(s.camera.K, s.camera.width, s.camera.height)
    worst_pinhole = 0.0
    for im, v in zip(s.images, s.cam_from_board):
        d = detect_charuco(im, s.board, s.camera)
        assert len(d) >= 40
        err = np.linalg.norm(d.uv - project_points(d.xyz, v, s.camera), axis=1)
        assert err.max() < 0.4 and np.sqrt(np.mean(err ** 2)) < 0.1, (err.max(), np.sqrt(np.mean(err ** 2)))
        worst_pinhole = max(worst_pinhole, np.linalg.norm(d.uv - project_points(d.xyz, v, pinhole), axis=1).max())
    assert worst_pinhole > 4.0


def test_motion_blur_kernel_moments():
    """A centred segment: sum 1, zero mean, variance L^2/12 along it (uniform on [-L/2, L/2]), ~0 across."""
    L, a = 5.0, np.radians(30)
    k = motion_blur_kernel(L, a)
    r = k.shape[0] // 2
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    along, across = x * np.cos(a) + y * np.sin(a), -x * np.sin(a) + y * np.cos(a)
    assert k.sum() == pytest.approx(1.0)
    assert abs((k * x).sum()) < 1e-12 and abs((k * y).sum()) < 1e-12
    # bilinear splatting adds the variance of the sub-pixel split (< 1/4 px^2 per axis)
    assert (k * along ** 2).sum() == pytest.approx(L ** 2 / 12, abs=0.3)
    assert (k * across ** 2).sum() < 0.3


def test_hard_set_flags_the_wrong_robot_poses():
    """9 views with lens distortion, motion blur, 0.5 px corner noise and 2 robot poses wrong by 2-6 mm /
    0.5-2 deg: exactly those 2 are flagged and X is recovered; without the rejection it is several times worse."""
    s = make_set("eye-to-hand", 9, seed=11, camera=SMALL, supersample=2, image_noise=2.0,
                 conditions=Conditions.hard(bad_poses=2))
    assert len(s.bad_views) == 2
    for i in s.bad_views:
        mm, deg = pose_error(s.base_from_gripper[i], s.true_base_from_gripper[i])
        assert 2.0 <= mm <= 6.0 and 0.5 <= deg <= 2.0
    views = _views(s, s.camera, 0.5)
    res = solve("eye-to-hand", views, s.camera)
    assert [i for i, p in enumerate(res.per_image) if p["outlier"]] == s.bad_views
    mm, deg = pose_error(res.X, s.X)
    assert mm < 0.6 and deg < 0.1, (mm, deg)
    assert set(res.initial_inliers) == set(res.initial) and len(res.initial) == 7
    # the closed forms on all views (wrong poses included) are far off
    assert min(pose_error(X, s.X)[0] for X, _ in res.initial.values()) > 3 * mm


def test_clean_twin_has_the_same_views():
    """The hard conditions draw from their own random stream: with the default target spread the views and
    robot poses of the hard set are those of its clean twin, except the perturbed readings."""
    a = make_set("eye-in-hand", 5, seed=4, camera=SMALL, supersample=1)
    b = make_set("eye-in-hand", 5, seed=4, camera=SMALL, supersample=1,
                 conditions=Conditions(blur_px=(2.0, 4.0), bad_poses=1))
    for pa, pb in zip(a.cam_from_board, b.cam_from_board):
        assert np.allclose(pa.matrix, pb.matrix)
    for i, (pa, pb) in enumerate(zip(a.base_from_gripper, b.base_from_gripper)):
        assert np.allclose(pa.matrix, pb.matrix) == (i not in b.bad_views)
    assert not np.array_equal(a.images[0], b.images[0])  # blurred


def test_files_and_cli_on_a_hard_set(tmp_path):
    """camera.json carries the lens distortion; truth.json names the wrong robot poses, which the CLI flags."""
    from partpose.cli.main import main

    s = make_set("eye-in-hand", 8, seed=5, camera=SMALL, supersample=2, conditions=Conditions.hard(bad_poses=1))
    d = write_set(s, tmp_path / "he")
    cam = json.loads((d / "camera.json").read_text())
    assert cam["dist"][:4] == list(HARD_DIST)
    truth = json.loads((d / "truth.json").read_text())
    assert truth["bad_robot_poses"] == [s.names[i] for i in s.bad_views]
    out = tmp_path / "he.json"
    rc = main(["calibrate", "handeye", "--images", str(d / "images"), "--robot-poses", str(d / "poses.json"),
               "--board", str(d / "board.json"), "--camera", str(d / "camera.json"), "--out", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["outliers"] == truth["bad_robot_poses"]
    assert pose_error(Pose.from_matrix(r["gripper_from_cam"]), Pose.from_matrix(truth["gripper_from_cam"]))[0] < 0.5
    assert all("loop_px" in p for p in r["per_image"])
    # without a camera file the intrinsics calibrated from the same 8 images find the barrel distortion
    res = calibrate_from_files(d / "images", d / "poses.json", d / "board.json", None)
    assert res.camera.dist[0] < -0.1


def test_example_cli_refuses_too_many_bad_poses(tmp_path, capsys):
    from partpose.cli.main import main

    rc = main(["calibrate", "example", "--out", str(tmp_path / "x"), "--views", "5", "--bad-poses", "3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--bad-poses must be in 0..2" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()
