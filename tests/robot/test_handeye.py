import json

import numpy as np
import pytest

from partpose.data.io import write_image_atomic
from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.robot.board import Detection, board_pose, detect_charuco
from partpose.robot.handeye import View, calibrate_from_files, pose_error, solve
from partpose.robot.repeatability import field_of_view_mm, repeatability
from partpose.robot.synthetic import default_camera, make_set, write_set


def _views(s, noise_px=0.2, seed=0):
    rng = np.random.default_rng(seed)
    views = []
    for n, im, b in zip(s.names, s.images, s.base_from_gripper):
        d = detect_charuco(im, s.board, s.camera)
        assert len(d) == len(s.board.corners_mm)  # the whole board is seen in every synthetic view
        d = Detection(d.ids, d.uv + rng.normal(0, noise_px, d.uv.shape), d.xyz)
        P, rms = board_pose(d, s.camera)
        views.append(View(n, b, d, P, rms))
    return views


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_handeye_accuracy_15_views_02px(setup):
    s = make_set(setup, 15, seed=3 if setup == "eye-in-hand" else 4, supersample=2)
    res = solve(setup, _views(s, 0.2, seed=5), s.camera)
    mm, deg = pose_error(res.X, s.X)
    assert mm <= 0.5 and deg <= 0.05, (mm, deg)
    mmy, degy = pose_error(res.Y, s.Y)
    assert mmy <= 0.5 and degy <= 0.05
    assert 0.2 < res.reproj_rms_px < 0.4  # ~ sqrt(2) * 0.2 px
    assert len(res.initial) == 7  # 5 calibrateHandEye methods + 2 calibrateRobotWorldHandEye methods
    assert not any(p["outlier"] for p in res.per_image)


def test_outlier_view_is_flagged():
    s = make_set("eye-to-hand", 8, seed=7, camera=default_camera(640, 512, 900.0), supersample=2)
    views = _views(s, 0.2)
    bad = views[3]
    views[3] = View(bad.name, bad.base_from_gripper @ Pose(axis_angle_to_rotmat(np.array([0.0, 0.03, 0.0])),
                                                           [4.0, 0, 0]), bad.det, bad.cam_from_board, bad.pnp_rms_px)
    res = solve("eye-to-hand", views, s.camera)
    assert [p["image"] for p in res.per_image if p["outlier"]] == [bad.name]
    assert pose_error(res.X, s.X)[0] < 1.0


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    s = make_set("eye-in-hand", 5, seed=1, camera=default_camera(640, 512, 900.0), supersample=2)
    return write_set(s, tmp_path_factory.mktemp("he"))


def test_files_and_cli(small_set, tmp_path):
    from partpose.cli.main import main

    d = small_set
    out = tmp_path / "he.json"
    rc = main(["calibrate", "handeye", "--images", str(d / "images"), "--robot-poses", str(d / "poses.json"),
               "--board", str(d / "board.json"), "--camera", str(d / "camera.json"), "--out", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    truth = json.loads((d / "truth.json").read_text())
    mm, deg = pose_error(Pose.from_matrix(r["gripper_from_cam"]), Pose.from_matrix(truth["gripper_from_cam"]))
    assert mm < 0.5 and deg < 0.05
    assert len(r["per_image"]) == 5 and {"residual_mm", "residual_deg", "outliers"} <= set(r)
    # without --camera: intrinsics from the same images
    res = calibrate_from_files(d / "images", d / "poses.json", d / "board.json", None)
    K = np.array(json.loads((d / "camera.json").read_text())["cam_K"]).reshape(3, 3)
    assert abs(res.camera.fx / K[0, 0] - 1) < 0.01
    assert pose_error(res.X, Pose.from_matrix(truth["gripper_from_cam"]))[0] < 3.0


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_bad_inputs_name_the_file(small_set, tmp_path):
    d = _copy(small_set, tmp_path / "set")
    poses = json.loads((d / "poses.json").read_text())
    args = (d / "images", d / "poses.json", d / "board.json", d / "camera.json")
    # pose file that does not match the images
    p2 = d / "poses_bad.json"
    p2.write_text(json.dumps(poses[:4] + [{"image": "999.png", "base_from_gripper": poses[4]["base_from_gripper"]}]))
    with pytest.raises(InputError, match=r"poses_bad\.json.*999\.png"):
        calibrate_from_files(args[0], p2, *args[2:])
    p2.write_text(json.dumps(poses[:4]))  # an image without pose
    with pytest.raises(InputError, match=r"images: 1 image\(s\) have no robot pose.*004\.png"):
        calibrate_from_files(args[0], p2, *args[2:])
    p2.write_text(json.dumps([{"image": "000.png", "base_from_gripper": [1, 2, 3]}]))
    with pytest.raises(InputError, match=r"poses_bad\.json.*entry 0"):
        calibrate_from_files(args[0], p2, *args[2:])
    # board not found in one image
    write_image_atomic(d / "images" / "002.png", np.full((512, 640), 128, np.uint8))
    with pytest.raises(InputError, match=r"002\.png: board not found"):
        calibrate_from_files(*args)
    # fewer than 3 usable views (skipping the images without board)
    write_image_atomic(d / "images" / "003.png", np.full((512, 640), 128, np.uint8))
    write_image_atomic(d / "images" / "004.png", np.full((512, 640), 128, np.uint8))
    with pytest.raises(InputError, match=r"only 2 usable view"):
        calibrate_from_files(*args, skip_missing=True)
    # fewer than 3 views listed
    for n in ("002.png", "003.png", "004.png"):
        (d / "images" / n).unlink()
    p2.write_text(json.dumps(poses[:2]))
    with pytest.raises(InputError, match=r"poses_bad\.json.*at least 3 views"):
        calibrate_from_files(args[0], p2, *args[2:])
    # bad board file
    (d / "board_bad.json").write_text(json.dumps({"type": "charuco", "squares_x": 9, "squares_y": 7,
                                                  "square_mm": 20, "marker_mm": 25}))
    with pytest.raises(InputError, match=r"board_bad\.json.*marker_mm"):
        calibrate_from_files(args[0], d / "poses.json", d / "board_bad.json", args[3])


def test_cli_error_is_one_line(small_set, tmp_path, capsys):
    from partpose.cli.main import main

    rc = main(["calibrate", "handeye", "--images", str(tmp_path / "nope"), "--robot-poses",
               str(small_set / "poses.json"), "--board", str(small_set / "board.json"), "--out", str(tmp_path / "o.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "nope" in err and len(err.splitlines()) == 1


def test_repeatability_known_spread():
    cam = default_camera()
    fov = field_of_view_mm(cam, 377.72)
    assert fov[0] == pytest.approx(1280 * 377.72 / 1800)
    base = Pose(np.eye(3), [500.0, 0.0, 10.0])
    dx = np.array([-2.0, 0.0, 2.0, 1.0])
    poses = [base @ Pose(axis_angle_to_rotmat(np.array([0, 0, np.radians(0.5 * x)])), [x, -x / 2, 0.25 * x]) for x in dx]
    r = repeatability(poses, fov, 377.72)
    np.testing.assert_allclose(r["max_dev_mm"], [2.25, 1.125, 0.5625])
    np.testing.assert_allclose(r["max_dev_deg"], [0, 0, 1.125], atol=1e-4)
    np.testing.assert_allclose(r["percent_fov"], [100 * 2.25 / fov[0], 100 * 1.125 / fov[1], 100 * 0.5625 / 377.72])
    with pytest.raises(InputError):
        repeatability(poses[:1], fov, 377.72)
