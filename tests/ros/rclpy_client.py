"""A plain rclpy program (no partpose import): it plays a RealSense camera for ``partpose ros2`` and records
what comes back. Used by the tests and the latency benchmark as the "second process".

It waits until the node's subscriptions and publishers are matched, optionally publishes ``--bad`` malformed
messages (wrong encodings, sizes, empty data, NaN intrinsics) one at a time, each confirmed by the node's
``/partpose/status`` counter before the next (a burst would overflow the reliable readers' history on a busy
machine and DDS would drop some), then publishes the RGB-D frame ``--frames`` times
(new stamp each, camera_info + aligned depth + colour on the driver's default topics) and waits for the
``/partpose/markers``, ``/partpose/poses`` and ``/partpose/detections`` answers of each stamp. ``--trigger``
then calls ``/partpose/estimate_once``. Everything received is written to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

FRAME_ID = "camera_color_optical_frame"


def image(stamp, arr: np.ndarray, encoding: str, step: int | None = None, data: bytes | None = None) -> Image:
    msg = Image()
    msg.header.stamp, msg.header.frame_id = stamp, FRAME_ID
    msg.height, msg.width = int(arr.shape[0]), int(arr.shape[1])
    msg.encoding, msg.is_bigendian = encoding, 0
    msg.step = int(arr.nbytes // arr.shape[0]) if step is None else step
    msg.data = arr.tobytes() if data is None else data
    return msg


def info(stamp, K: np.ndarray, w: int, h: int) -> CameraInfo:
    msg = CameraInfo()
    msg.header.stamp, msg.header.frame_id = stamp, FRAME_ID
    msg.width, msg.height, msg.distortion_model = w, h, "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [float(v) for v in K.reshape(-1)]
    msg.r = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    msg.p = [float(K[0, 0]), 0, float(K[0, 2]), 0, 0, float(K[1, 1]), float(K[1, 2]), 0, 0, 0, 1.0, 0]
    return msg


def marker_dict(mk) -> dict:
    p, q = mk.pose.position, mk.pose.orientation
    return {"ns": mk.ns, "id": mk.id, "type": mk.type, "action": mk.action, "frame_id": mk.header.frame_id,
            "stamp": [mk.header.stamp.sec, mk.header.stamp.nanosec], "position": [p.x, p.y, p.z],
            "orientation": [q.x, q.y, q.z, q.w], "scale": [mk.scale.x, mk.scale.y, mk.scale.z],
            "mesh_resource": mk.mesh_resource, "text": mk.text}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rgb", required=True)
    ap.add_argument("--depth", required=True)
    ap.add_argument("--camera", required=True, help="BOP camera.json (fx, fy, cx, cy, width, height, depth_scale)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=1)
    ap.add_argument("--bad", type=int, default=0)
    ap.add_argument("--trigger", action="store_true")
    ap.add_argument("--depth-encoding", default="16UC1", choices=["16UC1", "32FC1"])
    ap.add_argument("--color-encoding", default="rgb8", choices=["rgb8", "bgr8"])
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds to wait for each answer")
    ap.add_argument("--retry", type=float, default=0.5, help="with sensor_data QoS, re-send a frame not answered "
                    "after this many s (the node ignores a stamp it already took; best-effort links lose large "
                    "images). Reliable QoS never re-sends: DDS repairs a lost fragment itself, up to 3 s later, and "
                    "a re-sent copy delivered after a newer frame would be estimated again")
    ap.add_argument("--qos", default="sensor_data", choices=["sensor_data", "reliable"])
    ap.add_argument("--no-depth-node", action="store_true", help="the node takes no depth: do not wait for it")
    ap.add_argument("--confirm-timeout", type=float, default=10.0, help="seconds to wait for the node to count "
                    "each malformed message")
    a = ap.parse_args()

    bgr = cv2.imread(a.rgb, cv2.IMREAD_COLOR)
    color = bgr if a.color_encoding == "bgr8" else np.ascontiguousarray(bgr[..., ::-1])
    cam = json.load(open(a.camera))
    depth_mm = cv2.imread(a.depth, cv2.IMREAD_UNCHANGED).astype(np.float64) * float(cam.get("depth_scale", 1.0))
    depth = depth_mm.astype(np.uint16) if a.depth_encoding == "16UC1" else (depth_mm / 1000.0).astype(np.float32)
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]])
    w, h = int(cam["width"]), int(cam["height"])

    rclpy.init()
    node = rclpy.create_node("plain_rclpy_camera")
    qos = qos_profile_sensor_data if a.qos == "sensor_data" else QoSProfile(depth=10)
    pub_c = node.create_publisher(Image, "/camera/color/image_raw", qos)
    pub_d = node.create_publisher(Image, "/camera/aligned_depth_to_color/image_raw", qos)
    pub_i = node.create_publisher(CameraInfo, "/camera/color/camera_info", qos)
    got: dict = {"markers": {}, "poses": {}, "detections": {}, "t_markers": {}, "status": None}

    def on_status(msg):
        got["status"] = json.loads(msg.data)

    def keep(kind):
        def cb(msg):
            if kind == "markers" and not msg.markers:
                return
            st = msg.markers[0].header.stamp if kind == "markers" else (msg.header.stamp if kind == "poses" else None)
            if kind == "detections":
                d = json.loads(msg.data)
                key = f"{d['stamp']['sec']}.{d['stamp']['nanosec']:09d}"
                got[kind][key] = d
                return
            key = f"{st.sec}.{st.nanosec:09d}"
            if kind == "markers":
                got["t_markers"][key] = time.time()
                got[kind][key] = [marker_dict(mk) for mk in msg.markers]
            else:
                p = [{"position": [q.position.x, q.position.y, q.position.z],
                      "orientation": [q.orientation.x, q.orientation.y, q.orientation.z, q.orientation.w]}
                     for q in msg.poses]
                got[kind][key] = {"frame_id": msg.header.frame_id, "poses": p}
        return cb

    node._partpose_subs = [node.create_subscription(MarkerArray, "/partpose/markers", keep("markers"), 10),
            node.create_subscription(PoseArray, "/partpose/poses", keep("poses"), 10),
            node.create_subscription(String, "/partpose/detections", keep("detections"), 10),
            node.create_subscription(String, "/partpose/status", on_status, QoSProfile(
                depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))]
    waited = (pub_c, pub_i) if a.no_depth_node else (pub_c, pub_d, pub_i)
    t0 = time.time()
    while time.time() - t0 < a.timeout:  # discovery: every topic matched both ways
        rclpy.spin_once(node, timeout_sec=0.1)
        if min(p.get_subscription_count() for p in waited) > 0 and min(
                node.count_publishers(t) for t in ("/partpose/markers", "/partpose/poses", "/partpose/detections",
                                                   "/partpose/status")) > 0:
            break
    else:
        print("no partpose node found", file=sys.stderr)
        return 3
    time.sleep(1.0)
    result = {"discovery_s": time.time() - t0, "frames": [], "bad_sent": 0, "bad_confirmed": 0, "confirm_s": []}

    def stamp_now():
        return node.get_clock().now().to_msg()

    def spin(dt):
        end = time.time() + dt
        while time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.01)

    def send_frame() -> dict:
        st = stamp_now()
        key = f"{st.sec}.{st.nanosec:09d}"
        frame = {"stamp": key, "t_publish": [], "answered": False}
        t_start = time.time()
        retry = a.retry if a.qos == "sensor_data" else float("inf")
        while time.time() - t_start < a.timeout:
            if not frame["t_publish"] or time.time() - frame["t_publish"][-1] > retry:
                frame["t_publish"].append(time.time())
                pub_i.publish(info(st, K, w, h))
                pub_d.publish(image(st, depth, a.depth_encoding))
                pub_c.publish(image(st, color, a.color_encoding))
            spin(0.05)
            if key in got["markers"] and key in got["poses"] and key in got["detections"]:
                frame.update(answered=True, t_markers=got["t_markers"][key], markers=got["markers"][key],
                             poses=got["poses"][key], detections=got["detections"][key])
                break
        return frame

    def bad_count() -> int:
        return -1 if got["status"] is None else int(got["status"]["stats"]["bad_messages"])

    if a.bad:  # a first good frame proves both sides have matched, so that no malformed message is lost
        result["handshake"] = send_frame()
        t = time.time()
        while bad_count() < 0 and time.time() - t < a.confirm_timeout:
            spin(0.05)
        result["bad_before"] = bad_count()
    t_bad = 0.0
    for k in range(a.bad):  # malformed messages, each completing a frame that the node must refuse
        spin(max(0.0, t_bad + 0.1 - time.time()))  # stamps 0.1 s apart: beyond the node's pairing slop (20 ms), so
        t_bad = time.time()  # a good half of one bad message never pairs with the good half of the next
        st = stamp_now()
        kind = k % 10
        good_c, good_d, good_i = image(st, color, a.color_encoding), image(st, depth, a.depth_encoding), info(st, K, w, h)
        c, d, i = good_c, good_d, good_i
        if kind == 0:
            c = image(st, color, "yuv422")
        elif kind == 1:
            c = image(st, color, a.color_encoding, data=color.tobytes()[:-7])
        elif kind == 2:
            c = image(st, color[:240], a.color_encoding)  # half height: size differs from camera_info
        elif kind == 3:
            c = image(st, color, a.color_encoding, data=b"")
        elif kind == 4:
            d = image(st, depth, "rgb8")
        elif kind == 5:
            d = image(st, depth[:, :320], a.depth_encoding)
        elif kind == 6:
            d = image(st, depth, a.depth_encoding, data=b"")
        elif kind == 7:
            i = info(st, K * np.nan, w, h)
        elif kind == 8:
            i = info(st, K, 0, 0)
        else:
            d = image(st, np.zeros_like(depth), a.depth_encoding)  # no valid depth at all
        pub_i.publish(i)
        if kind not in (7, 8):  # a bad camera_info alone: the node keeps the last good one for later frames
            pub_d.publish(d)
            pub_c.publish(c)
        result["bad_sent"] += 1
        t = time.time()  # one at a time: the node's counter confirms this one before the next goes out
        while bad_count() < result["bad_before"] + result["bad_sent"] and time.time() - t < a.confirm_timeout:
            spin(0.01)
        result["confirm_s"].append(round(time.time() - t, 3))
        result["bad_confirmed"] = bad_count() - result["bad_before"]

    spin(max(0.0, t_bad + 0.1 - time.time()))  # the first good frame, too, must not pair with the last bad one
    for _ in range(a.frames):
        frame = send_frame()
        result["frames"].append(frame)
        if not frame["answered"]:
            break

    if a.trigger:
        cli = node.create_client(Trigger, "/partpose/estimate_once")
        if cli.wait_for_service(timeout_sec=10.0):
            t = time.time()
            fut = cli.call_async(Trigger.Request())
            rclpy.spin_until_future_complete(node, fut, timeout_sec=a.timeout)
            r = fut.result()
            result["trigger"] = None if r is None else {"success": r.success, "message": r.message,
                                                         "s": time.time() - t}
    json.dump(result, open(a.out, "w"), indent=1)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if all(f["answered"] for f in result["frames"]) else 1


if __name__ == "__main__":
    sys.exit(main())
