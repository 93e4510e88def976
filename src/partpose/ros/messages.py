"""ROS 2 messages <-> numpy, without rclpy: messages are ``rosbags`` dataclasses of the Jazzy type store,
(de)serialised as the same CDR as rclpy (values and layout; padding bytes may differ), so the same code serves the node (raw publish/subscribe) and bags.

Inputs (REP 118, RealSense driver defaults): ``sensor_msgs/Image`` colour ``rgb8``/``bgr8`` (also ``rgba8``,
``bgra8``, ``mono8``), depth ``16UC1`` (mm) or ``32FC1`` (m; NaN/inf = no measurement), ``sensor_msgs/CameraInfo``
(``k``, size, ``plumb_bob``/``rational_polynomial`` ``d``). Outputs use metres and quaternions (REP 103).
A malformed message raises ``BadMessage`` whose ``kind`` names the reason (for log-once bookkeeping).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
STRING = "std_msgs/msg/String"
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True), "mono8": (1, False)}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")


class BadMessage(InputError):
    """A message that cannot be used; ``kind`` is a short stable reason key (e.g. ``"color encoding"``)."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _default(ts, desc):
    kind, arg = desc
    name = getattr(kind, "name", str(kind))
    if name == "BASE":
        t = arg[0]
        return "" if t == "string" else (False if t == "bool" else (0.0 if t.startswith("float") else 0))
    if name == "NAME":
        return make(arg)
    if name == "ARRAY":
        sub, n = arg
        if sub[0].name == "BASE" and sub[1][0] != "string":
            return np.zeros(n, dtype=np.float64 if sub[1][0].startswith("float") else np.int64)
        return [_default(ts, sub) for _ in range(n)]
    sub = arg[0]  # SEQUENCE
    if sub[0].name == "BASE" and sub[1][0] in ("uint8", "int8"):
        return np.zeros(0, dtype=np.uint8 if sub[1][0] == "uint8" else np.int8)
    if sub[0].name == "BASE" and sub[1][0] == "float64":
        return np.zeros(0, dtype=np.float64)
    return []


def make(typename: str, **fields):
    """A ``typename`` message with ``fields`` set and every other field at its ROS default (0, "", empty)."""
    ts = typestore()
    cls = ts.types[typename]
    defs = dict(ts.fielddefs[typename][1])
    names = list(defs)
    unknown = set(fields) - set(names)
    if unknown:
        raise TypeError(f"{typename} has no field(s) {sorted(unknown)}")
    return cls(**{n: fields[n] if n in fields else _default(ts, defs[n]) for n in names})


def serialize(msg) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def deserialize(raw: bytes, typename: str):
    try:
        return typestore().deserialize_cdr(bytes(raw), typename)
    except Exception as e:  # a truncated or foreign CDR buffer
        raise BadMessage("cdr", f"{typename}: cannot decode the message ({type(e).__name__}: {e})") from None


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def header(stamp_ns_: int, frame_id: str):
    return make("std_msgs/msg/Header", stamp=make("builtin_interfaces/msg/Time", sec=int(stamp_ns_ // 1_000_000_000),
                                                  nanosec=int(stamp_ns_ % 1_000_000_000)), frame_id=str(frame_id))


# ------------------------------------------------------------------------------------------------------- inputs
def _pixels(msg, channels: int, itemsize: int, what: str) -> np.ndarray:
    """The (H, W, channels) pixel buffer of an Image, honouring ``step`` and checking the data size."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0:
        raise BadMessage(f"{what} size", f"{what} image has size {w}x{h}")
    if data.size == 0:
        raise BadMessage(f"{what} empty", f"{what} image has no data ({w}x{h}, encoding {msg.encoding!r})")
    if step < w * channels * itemsize:
        raise BadMessage(f"{what} step", f"{what} image step {step} < width {w} x {channels * itemsize} bytes")
    if data.size != step * h:
        raise BadMessage(f"{what} data size", f"{what} image data is {data.size} bytes, expected step {step} x "
                         f"height {h} = {step * h}")
    rows = data.reshape(h, step)[:, : w * channels * itemsize]
    return np.ascontiguousarray(rows).reshape(h, w, channels * itemsize)


def rgb_from_image(msg) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a colour Image."""
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise BadMessage("color encoding", f"colour image encoding {enc!r} is not supported "
                         f"({', '.join(COLOR_ENCODINGS)})")
    ch, bgr = COLOR_ENCODINGS[enc]
    px = _pixels(msg, ch, 1, "colour")
    if ch == 1:
        return np.repeat(px, 3, axis=2)
    px = px[..., :3]
    return np.ascontiguousarray(px[..., ::-1] if bgr else px)


def depth_mm_from_image(msg) -> np.ndarray:
    """(H, W) float32 depth in mm from a ``16UC1``/``mono16`` (mm) or ``32FC1`` (m) Image; no measurement -> 0."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise BadMessage("depth encoding", f"depth image encoding {enc!r} is not supported (16UC1 mm, 32FC1 m)")
    size = 4 if enc == "32FC1" else 2
    px = _pixels(msg, 1, size, "depth")
    order = ">" if int(msg.is_bigendian) else "<"
    arr = px.reshape(px.shape[0], px.shape[1] * size).view(f"{order}{'f4' if size == 4 else 'u2'}")
    d = arr.astype(np.float32)
    if size == 4:
        d = np.where(np.isfinite(d) & (d > 0), d * 1000.0, 0.0).astype(np.float32)
    if not np.any(d > 0):
        raise BadMessage("depth all zero", "depth image holds no valid measurement")
    return d


def camera_from_info(msg) -> Camera:
    """The Camera of a CameraInfo (``k``, ``width``, ``height``; ``d`` for plumb_bob / rational_polynomial)."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9 or not np.all(np.isfinite(k)):
        raise BadMessage("camera_info K", f"camera_info k is not 9 finite numbers: {k.tolist()}")
    model = str(msg.distortion_model)
    d = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    if model not in ("", "plumb_bob", "rational_polynomial") and np.any(d != 0):
        raise BadMessage("camera_info model", f"camera_info distortion model {model!r} is not supported")
    try:
        return Camera(k.reshape(3, 3), int(msg.width), int(msg.height), d if np.any(d != 0) else np.zeros(0))
    except InputError as e:
        raise BadMessage("camera_info", f"camera_info: {e}") from None


def observation(color_msg, depth_msg, info_msg):
    """An ``Observation`` from a colour Image, an optional aligned depth Image and the CameraInfo; every size
    must match the camera_info's (the depth must be aligned to the colour image)."""
    from partpose.estimators.base import Observation

    camera = camera_from_info(info_msg)
    rgb = rgb_from_image(color_msg)
    if rgb.shape[:2] != (camera.height, camera.width):
        raise BadMessage("color size", f"colour image is {rgb.shape[1]}x{rgb.shape[0]} but camera_info says "
                         f"{camera.width}x{camera.height}")
    depth = None
    if depth_msg is not None:
        depth = depth_mm_from_image(depth_msg)
        if depth.shape != (camera.height, camera.width):
            raise BadMessage("depth size", f"depth image is {depth.shape[1]}x{depth.shape[0]} but camera_info says "
                             f"{camera.width}x{camera.height} (aligned depth expected)")
    try:
        return Observation(rgb, camera, depth)
    except InputError as e:
        raise BadMessage("observation", str(e)) from None


def image_msg(stamp: int, frame_id: str, array: np.ndarray, encoding: str):
    """An Image from (H, W[, C]) ``array`` (uint8 / uint16 / float32, little-endian) -- for bags and tests."""
    a = np.ascontiguousarray(array)
    h, w = a.shape[:2]
    return make(IMAGE, header=header(stamp, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
                step=int(a.nbytes // h), data=np.frombuffer(a.astype(a.dtype.newbyteorder("<")).tobytes(), np.uint8))


def camera_info_msg(stamp: int, frame_id: str, camera: Camera):
    K = camera.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    d = np.asarray(camera.dist, dtype=np.float64)
    return make(CAMERA_INFO, header=header(stamp, frame_id), height=camera.height, width=camera.width,
                distortion_model="plumb_bob", d=d, k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1),
                p=P.reshape(-1))


# ------------------------------------------------------------------------------------------------------ outputs
def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()


def pose_msg(pose_mm: Pose):
    """geometry_msgs/Pose in metres from a Pose in mm."""
    x, y, z = (float(v) / 1000.0 for v in pose_mm.t)
    q = quaternion_xyzw(pose_mm.R)
    return make("geometry_msgs/msg/Pose", position=make("geometry_msgs/msg/Point", x=x, y=y, z=z),
                orientation=make("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                 w=float(q[3])))


def pose_from_msg(p) -> Pose:
    """Pose in mm from a geometry_msgs/Pose in metres (inverse of ``pose_msg``)."""
    from scipy.spatial.transform import Rotation

    q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    t = np.array([p.position.x, p.position.y, p.position.z], dtype=np.float64) * 1000.0
    return Pose(Rotation.from_quat(q).as_matrix(), t)


def pose_array(hdr, poses_mm: list[Pose]):
    return make(POSE_ARRAY, header=hdr, poses=[pose_msg(p) for p in poses_mm])


def string_msg(text: str):
    return make(STRING, data=str(text))
