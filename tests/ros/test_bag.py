"""``partpose predict --bag``: a bag written with plain rosbags from the bundled frames goes through the pipeline;
the output bag reads back with rosbags and holds the CLI's poses."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "examples" / "lmo_mini"
SCENE = MINI / "test" / "000002"
TOPICS = ("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw", "/camera/color/camera_info")


def write_bag(path: Path, im_ids, depth_encoding="16UC1", color_encoding="rgb8", frame_id="cam_optical") -> list[int]:
    """A rosbag2 (mcap) of the bundled frames written with rosbags' own types (no partpose code). Returns the stamps."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    cam = json.loads((MINI / "camera.json").read_text())
    K = np.array([cam["fx"], 0, cam["cx"], 0, cam["fy"], cam["cy"], 0, 0, 1.0])
    stamps = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cc, cd, ci = (w.add_connection(t, k, typestore=ts) for t, k in zip(TOPICS, (
            "sensor_msgs/msg/Image", "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo")))
        for n, im_id in enumerate(im_ids):
            stamp = 1_700_000_000_000_000_000 + n * 100_000_000
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                                                                  nanosec=stamp % 10**9),
                                           frame_id=frame_id)
            bgr = cv2.imread(str(SCENE / "rgb" / f"{im_id:06d}.png"), cv2.IMREAD_COLOR)
            col = bgr if color_encoding == "bgr8" else np.ascontiguousarray(bgr[..., ::-1])
            dep = cv2.imread(str(SCENE / "depth" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
            if depth_encoding == "32FC1":
                dep = np.where(dep > 0, dep.astype(np.float32) / 1000.0, np.nan).astype(np.float32)
            h, wd = col.shape[:2]
            img = T["sensor_msgs/msg/Image"]
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            info = T["sensor_msgs/msg/CameraInfo"](header=hdr, height=h, width=wd, distortion_model="plumb_bob",
                                                   d=np.zeros(5), k=K, r=np.eye(3).reshape(-1),
                                                   p=np.array([K[0], 0, K[2], 0, 0, K[4], K[5], 0, 0, 0, 1, 0]),
                                                   binning_x=0, binning_y=0, roi=roi)
            for conn, msg in ((ci, info),
                              (cd, img(header=hdr, height=h, width=wd, encoding=depth_encoding, is_bigendian=0,
                                       step=dep.nbytes // h, data=np.frombuffer(dep.tobytes(), np.uint8))),
                              (cc, img(header=hdr, height=h, width=wd, encoding=color_encoding, is_bigendian=0,
                                       step=col.nbytes // h, data=np.frombuffer(col.tobytes(), np.uint8)))):
                w.write(conn, stamp + 1000, bytes(ts.serialize_cdr(msg, conn.msgtype)))
            stamps.append(stamp)
    return stamps


@pytest.mark.parametrize("depth_encoding,color_encoding", [("16UC1", "rgb8"), ("32FC1", "bgr8")])
def test_bag_frames_decode_to_the_files_pixels(tmp_path, depth_encoding, color_encoding):
    """Two frames (the bundled RGB-D frame twice, 100 ms apart) read back from a bag pair up by stamp and decode to exactly the PNGs' pixels (mm)."""
    from partpose.data.io import read_image
    from partpose.estimators.common.depth import read_depth_image
    from partpose.geometry.camera import Camera
    from partpose.ros.bag import read_frames
    from partpose.ros.messages import observation

    stamps = write_bag(tmp_path / "in", [3, 3], depth_encoding, color_encoding)  # 38 has no depth
    frames, times, has_depth = read_frames(tmp_path / "in", *TOPICS)
    assert has_depth and [f.stamp_ns for f in frames] == stamps and times == [s + 1000 for s in stamps]
    cam = Camera.from_json(MINI / "camera.json")
    for f, im_id in zip(frames, [3, 3]):
        obs = observation(f.color, f.depth, f.info)
        assert f.frame_id == "cam_optical" and np.array_equal(obs.camera.K, cam.K)
        assert np.array_equal(obs.image, read_image(SCENE / "rgb" / f"{im_id:06d}.png", "color"))
        ref = read_depth_image(SCENE / "depth" / f"{im_id:06d}.png", 1.0, cam)
        assert np.allclose(obs.depth, ref, atol=1e-3 if depth_encoding == "32FC1" else 0, rtol=0)


def test_bag_round_trip_equals_the_cli_poses(tmp_path):
    """predict --bag on the README frame: the output bag's PoseArray (metres, quaternions) and side channel equal
    ``predict --image``'s poses.json to 1e-6 (mm), markers and stamps as the node's; grasps with --cell."""
    from rosbags.highlevel import AnyReader

    from partpose.cli.main import main
    from partpose.ros.messages import pose_from_msg, typestore

    stamps = write_bag(tmp_path / "in", [3])
    out = tmp_path / "out.mcap"
    args = ["--method", "rgbd-registration+refine", "--camera", str(MINI / "camera.json")]
    assert main(["predict", "--bag", str(tmp_path / "in"), "--out", str(out), "--cell", str(MINI / "cell.json"),
                 "--method", "rgbd-registration+refine"]) == 0
    assert main(["predict", "--image", str(SCENE / "rgb" / "000003.png"), "--depth",
                 str(SCENE / "depth" / "000003.png"), *args, "--cell", str(MINI / "cell.json"),
                 "--out", str(tmp_path / "cli")]) == 0
    doc = json.loads((tmp_path / "cli" / "poses.json").read_text())
    gdoc = json.loads((tmp_path / "cli" / "grasps.json").read_text())
    assert out.is_file() and not (tmp_path / ".out.mcap.partial").exists()
    got = {}
    with AnyReader([out], default_typestore=typestore()) as r:
        for conn, t_ns, raw in r.messages():
            got[conn.topic] = (t_ns, r.deserialize(raw, conn.msgtype))
    assert set(got) == {"/partpose/poses", "/partpose/markers", "/partpose/detections", "/partpose/grasps",
                        "/partpose/grasp_markers"}
    t_ns, pa = got["/partpose/poses"]
    assert t_ns == stamps[0] + 1000 and pa.header.frame_id == "cam_optical"
    assert pa.header.stamp.sec * 10**9 + pa.header.stamp.nanosec == stamps[0]
    assert len(pa.poses) == len(doc["poses"]) >= 5
    for p, ref in zip(pa.poses, doc["poses"]):
        assert np.allclose(pose_from_msg(p).matrix.reshape(-1), ref["cam_from_obj"], atol=1e-6, rtol=0)
    det = json.loads(got["/partpose/detections"][1].data)
    conf = [p for p in det["poses"] if p["confident"]]
    assert [p["obj_id"] for p in conf] == [p["obj_id"] for p in doc["poses"]]
    assert all(np.allclose(a["cam_from_obj_mm"], b["cam_from_obj"], atol=1e-6, rtol=0)
               for a, b in zip(conf, doc["poses"]))
    mk = got["/partpose/markers"][1].markers
    assert mk[0].action == 3 and sum(m.type == 10 for m in mk) == len(doc["poses"])
    # the README main job with --cell: >= 4 collision-free grasps, all for confident parts, the bag's the same
    confident_ids = {p["obj_id"] for p in doc["poses"]}
    assert len(gdoc["grasps"]) >= 4 and {g["obj_id"] for g in gdoc["grasps"]} <= confident_ids
    assert all(g["clearance_mm"] >= 2 and not g["rejected"] for g in gdoc["grasps"])
    assert all(doc["poses"][g["instance"]]["obj_id"] == g["obj_id"] for g in gdoc["grasps"])
    gp = got["/partpose/grasps"][1]
    assert gp.header.frame_id == "base_link" and len(gp.poses) == len(det["grasps"]) == len(gdoc["grasps"])
    for p, g in zip(gp.poses, gdoc["grasps"]):
        assert np.allclose(pose_from_msg(p).matrix.reshape(-1), g["base_from_gripper"], atol=1e-6, rtol=0)


def test_bag_errors_are_one_line(tmp_path, capsys):
    from partpose.cli.main import main

    (tmp_path / "junk.mcap").write_bytes(b"not a bag")
    assert main(["predict", "--bag", str(tmp_path / "junk.mcap"), "--out", str(tmp_path / "o.mcap")]) == 2
    assert "cannot read it as a ROS 2 bag" in capsys.readouterr().err
    write_bag(tmp_path / "in", [3])
    assert main(["predict", "--bag", str(tmp_path / "in"), "--out", str(tmp_path / "o.mcap"), "--bag-topics",
                 "/rgb", "", "/camera/color/camera_info"]) == 2
    err = capsys.readouterr().err
    assert "no colour topic '/rgb'" in err and "/camera/color/image_raw" in err
    assert main(["predict", "--bag", str(tmp_path / "in"), "--image", str(SCENE / "rgb" / "000003.png"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "exactly one of --dataset DIR, --image IMG or --bag BAG" in capsys.readouterr().err
    assert not (tmp_path / "o.mcap").exists()


def test_rviz_config_shows_the_partpose_topics():
    from ruamel.yaml import YAML

    cfg = YAML(typ="safe").load((REPO / "examples" / "partpose.rviz").read_text())
    by_topic = {d["Topic"]["Value"]: d["Class"] for d in cfg["Visualization Manager"]["Displays"] if "Topic" in d}
    assert by_topic["/partpose/markers"] == by_topic["/partpose/grasp_markers"] == "rviz_default_plugins/MarkerArray"
    assert by_topic["/partpose/poses"] == by_topic["/partpose/grasps"] == "rviz_default_plugins/PoseArray"
    assert by_topic["/camera/color/image_raw"] == "rviz_default_plugins/Image"
    assert cfg["Visualization Manager"]["Global Options"]["Fixed Frame"] == "camera_color_optical_frame"
