"""ROS 2 message conversion (rosbags types, no rclpy needed) and approximate-time pairing."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")

from partpose.estimators.base import PoseEstimates  # noqa: E402
from partpose.geometry.camera import Camera  # noqa: E402
from partpose.geometry.pose import Pose  # noqa: E402
from partpose.geometry.rotations import axis_angle_to_rotmat  # noqa: E402
from partpose.ros import messages as m  # noqa: E402
from partpose.ros.sync import FrameSync  # noqa: E402

CAM = Camera(np.array([[500.0, 0, 15.5], [0, 500.0, 11.5], [0, 0, 1]]), 32, 24)


def _img(stamp=0, **kw):
    return m.make(m.IMAGE, header=m.header(stamp, "cam"), **kw)


def test_colour_encodings_step_padding_and_size_checks():
    rgb = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    pad = np.zeros((24, 32 * 3 + 4), np.uint8)  # rows padded to a 100-byte step
    pad[:, :96] = rgb[..., ::-1].reshape(24, 96)
    msg = _img(height=24, width=32, encoding="bgr8", step=100, data=pad.reshape(-1))
    assert np.array_equal(m.rgb_from_image(msg), rgb)
    assert np.array_equal(m.rgb_from_image(m.image_msg(0, "c", rgb, "rgb8")), rgb)
    with pytest.raises(m.BadMessage, match="data is 2399 bytes"):
        m.rgb_from_image(_img(height=24, width=32, encoding="bgr8", step=100, data=pad.reshape(-1)[:-1]))
    with pytest.raises(m.BadMessage, match="encoding 'yuv422'"):
        m.rgb_from_image(_img(height=24, width=32, encoding="yuv422", step=64, data=np.zeros(64 * 24, np.uint8)))
    with pytest.raises(m.BadMessage, match="step 90 < width"):
        m.rgb_from_image(_img(height=24, width=32, encoding="rgb8", step=90, data=np.zeros(90 * 24, np.uint8)))


def test_depth_16uc1_big_endian_and_32fc1_metres_with_nan():
    d = np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) + 500
    be = _img(height=24, width=32, encoding="16UC1", is_bigendian=1, step=64,
              data=np.frombuffer(d.astype(">u2").tobytes(), np.uint8))
    assert np.array_equal(m.depth_mm_from_image(be), d.astype(np.float32))
    f = (d / 1000.0).astype(np.float32)
    f[0, :5] = [np.nan, np.inf, -np.inf, 0.0, -1.0]
    out = m.depth_mm_from_image(m.image_msg(0, "c", f, "32FC1"))
    assert np.all(out[0, :5] == 0) and np.allclose(out[1:], d[1:], atol=1e-3)
    with pytest.raises(m.BadMessage, match="no valid measurement"):
        m.depth_mm_from_image(m.image_msg(0, "c", np.zeros((24, 32), np.uint16), "16UC1"))


def test_camera_info_round_trip_and_observation_size_check():
    info = m.camera_info_msg(5, "cam", CAM)
    assert np.array_equal(m.camera_from_info(info).K, CAM.K)
    bad = m.camera_info_msg(5, "cam", CAM)
    bad.k[0] = np.nan
    with pytest.raises(m.BadMessage, match="not 9 finite"):
        m.camera_from_info(bad)
    rgb = np.zeros((24, 32, 3), np.uint8)
    obs = m.observation(m.image_msg(0, "c", rgb, "rgb8"), m.image_msg(0, "c", np.full((24, 32), 900, np.uint16),
                                                                        "16UC1"), info)
    assert obs.depth.dtype == np.float32 and obs.depth[0, 0] == 900
    with pytest.raises(m.BadMessage, match="depth image is 16x24 but camera_info says 32x24"):
        m.observation(m.image_msg(0, "c", rgb, "rgb8"), m.image_msg(0, "c", np.ones((24, 16), np.uint16), "16UC1"),
                      info)


def test_outputs_decode_in_rclpy_to_the_same_values_in_metres():
    """Our CDR decodes in rclpy to the same poses (metres, unit quaternions); rclpy's re-encoding has the same
    length and decodes back to the same values (only alignment padding bytes may differ: rosbags leaves them
    unset)."""
    pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseArray
    from rclpy.serialization import deserialize_message, serialize_message

    from partpose.ros.outputs import frame_messages

    est = PoseEstimates()
    R = axis_angle_to_rotmat(np.array([0.3, -0.2, 1.1]))
    est.append(5, Pose(R, [12.0, -30.0, 950.0]), 0.9)
    est.append(1, Pose(np.eye(3), [0.0, 0.0, 800.0]), 0.3)
    out = frame_messages(est, stamp_ns=1_700_000_000_123_456_789, frame_id="cam", threshold=0.5)
    raw = m.serialize(out["poses"])
    pa = deserialize_message(raw, PoseArray)
    again = serialize_message(pa)
    assert len(again) == len(raw) and pa.header.frame_id == "cam"
    back = m.deserialize(again, m.POSE_ARRAY)
    assert back.poses[0].orientation.w == out["poses"].poses[0].orientation.w and back.header.stamp.nanosec == 123_456_789
    assert (pa.header.stamp.sec, pa.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert len(pa.poses) == 1 and (pa.poses[0].position.x, pa.poses[0].position.z) == (0.012, 0.95)
    assert np.allclose(m.pose_from_msg(pa.poses[0]).R, R, atol=1e-12)
    mk = out["markers"].markers
    assert [k.action for k in mk][:1] == [3] and [(k.ns, k.id, k.type) for k in mk[1:]] == [
        ("obj_000005", 0, 10), ("obj_000005", 1000, 9)]


def _msg(stamp_ms, kind="img"):
    t = int(stamp_ms * 1e6)
    return m.make(m.CAMERA_INFO if kind == "info" else m.IMAGE, header=m.header(t, "cam"))


def test_sync_pairs_by_stamp_within_the_slop_newest_first_and_never_waits_for_old_frames():
    s = FrameSync(slop_s=0.01, use_depth=True)
    assert s.add_color(_msg(0)) is None and s.add_depth(_msg(3)) is None  # no camera_info yet
    f = s.add_info(_msg(100, "info"))  # info outside the slop: the latest one is used
    assert f is not None and f.stamp_ns == 0 and f.depth.header.stamp.nanosec == 3_000_000
    assert s.add_color(_msg(200)) is None and s.add_depth(_msg(215)) is None  # 15 ms apart: no pair
    assert s.add_color(_msg(300)) is None
    g = s.add_depth(_msg(305))
    assert g.stamp_ns == 300 * 10**6
    assert s.add_depth(_msg(201)) is None  # the older colour (200 ms) was dropped when 300 ms paired
    rgb_only = FrameSync(use_depth=False)
    rgb_only.add_info(_msg(0, "info"))
    assert rgb_only.add_color(_msg(50)).depth is None


def test_ros_args_go_only_to_partpose_ros2(capsys):
    from partpose.cli.main import main

    assert main(["info", "examples/lmo_mini/models", "--ros-args", "-p", "x:=1"]) == 2
    assert "only partpose ros2 takes ROS arguments" in capsys.readouterr().err
