"""The pose service without HTTP: validate and decode one request, run the estimator, add base-frame poses and
grasps when a robot cell is configured. Everything here runs in a worker thread; bad input raises
``RequestError`` (an ``InputError`` with an HTTP status) with a one-line message.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Observation, PoseEstimates, PoseEstimator
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.serve.estimator import Detection, confidence_threshold, estimator_name

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"
IMAGE_TYPES = ("image/png", "image/jpeg", "image/jpg")


class RequestError(InputError):
    """Bad request input; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Limits:
    max_body_bytes: int = 32 * 1024 * 1024
    max_image_pixels: int = 4096 * 4096
    min_image_side: int = 8
    max_detections: int = 64


@dataclass
class EstimateResult:
    """One answer. ``min_score``: the confidence threshold used; ``no_grasp`` (with a cell): pose index -> why that
    pose got no grasp (not confident, not in the cell, every grasp rejected, ...)."""

    detections: list[Detection]
    base_from_cam: Pose | None
    grasps: list[dict] | None
    timing_ms: dict[str, float]
    rgb: np.ndarray
    depth: np.ndarray | None
    camera: Camera
    min_score: float = 0.0
    no_grasp: dict[int, str] | None = None

    def to_json(self) -> dict:
        poses = []
        for i, d in enumerate(self.detections):
            p = {"obj_id": d.obj_id, "score": d.score, "confident": bool(d.confident),
                 "cam_from_obj": d.cam_from_obj.to_list16()}
            if self.base_from_cam is not None:
                p["base_from_obj"] = (self.base_from_cam @ d.cam_from_obj).to_list16()
            if self.no_grasp is not None and i in self.no_grasp:
                p["no_grasp"] = self.no_grasp[i]
            poses.append(p)
        out = {"poses": poses, "min_score": float(self.min_score), "timing_ms": self.timing_ms}
        if self.grasps is not None:
            out["grasps"] = self.grasps
        return out


# ------------------------------------------------------------------------------------------------ parsing
def parse_camera(text: str | bytes | None) -> Camera:
    if text is None or (isinstance(text, (str, bytes)) and not text.strip()):
        raise RequestError("camera: missing; send the intrinsics as JSON {cam_K|fx,fy,cx,cy, width, height}", 422)
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError:
            raise RequestError("camera: not UTF-8 text", 422) from None
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise RequestError(f"camera: not valid JSON ({e})", 422) from None
    if not isinstance(d, dict):
        raise RequestError("camera: must be a JSON object", 422)
    try:
        cam = Camera.from_dict(d)
    except InputError as e:
        raise RequestError(f"camera: {e}", 422) from None
    except (OverflowError, ValueError, TypeError) as e:
        raise RequestError(f"camera: bad value ({e})", 422) from None
    return cam


def parse_pose16(text: str, name: str) -> Pose:
    try:
        v = json.loads(text)
        return Pose.from_matrix(np.asarray(v, dtype=np.float64)).orthonormalized()
    except (json.JSONDecodeError, RecursionError, TypeError, ValueError, InputError) as e:
        raise RequestError(f"{name}: expected a JSON list of 16 numbers row-major, mm ({e})", 422) from None


def depth_scale_of(camera_text: str | bytes | None, override: float | None) -> float:
    scale = override
    if scale is None:
        try:
            scale = float(json.loads(camera_text).get("depth_scale", 1.0))
        except Exception:
            scale = 1.0
    if not math.isfinite(scale) or scale <= 0:
        raise RequestError(f"depth_scale must be a positive number, got {scale}", 422)
    return scale


def image_header(data: bytes, name: str, limits: Limits) -> tuple[str, int, int]:
    """Format and size from the file header only (no decode), so that decompression bombs are refused cheaply."""
    if not data:
        raise RequestError(f"{name}: empty upload", 400)
    if data.startswith(PNG_MAGIC):
        fmt = "png"
    elif data.startswith(JPEG_MAGIC):
        fmt = "jpeg"
    else:
        raise RequestError(f"{name}: not a PNG or JPEG file (bad signature)", 415)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise RequestError(f"{name}: corrupt {fmt.upper()} header ({e})", 400) from None
    except Image.DecompressionBombError as e:
        raise RequestError(f"{name}: image too large ({e})", 413) from None
    if w * h > limits.max_image_pixels:
        raise RequestError(f"{name}: image is {w}x{h} = {w * h} px; the limit is {limits.max_image_pixels} px", 413)
    if min(w, h) < limits.min_image_side:
        raise RequestError(f"{name}: image is {w}x{h}; each side must be >= {limits.min_image_side} px", 422)
    return fmt, w, h


def decode_rgb(data: bytes, limits: Limits) -> np.ndarray:
    import cv2

    image_header(data, "image", limits)
    im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if im is None:
        raise RequestError("image: corrupt or truncated image data (could not decode)", 400)
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def decode_depth(data: bytes, limits: Limits, scale: float) -> np.ndarray:
    import cv2

    fmt, _, _ = image_header(data, "depth", limits)
    if fmt != "png":
        raise RequestError("depth: must be a 16-bit (or 8-bit) single-channel PNG, got JPEG", 415)
    d = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise RequestError("depth: corrupt or truncated PNG (could not decode)", 400)
    if d.ndim != 2:
        raise RequestError(f"depth: must have one channel, got shape {d.shape}", 422)
    return d.astype(np.float32) * np.float32(scale)


def answer_poses(est: PoseEstimates, max_poses: int, min_score: float = 0.0) -> list[Detection]:
    """The estimates with a finite pose and score, best first, at most ``max_poses``; each ``confident`` when its
    score reaches ``min_score``."""
    if not isinstance(est, PoseEstimates):
        raise TypeError(f"the estimator returned {type(est).__name__}, not base.PoseEstimates")
    ok = [i for i in range(len(est)) if math.isfinite(est.scores[i]) and np.isfinite(est.poses[i].matrix).all()]
    ok.sort(key=lambda i: -est.scores[i])
    return [Detection(est.obj_ids[i], float(est.scores[i]), est.poses[i], bool(est.scores[i] >= min_score))
            for i in ok[:max_poses]]


# ------------------------------------------------------------------------------------------------ service
@dataclass
class PoseService:
    """Holds the estimator (a ``base.PoseEstimator``, loaded once), the catalog and the optional robot cell.
    ``min_score``: poses scoring below it are answered with ``confident: false`` and get no grasp (None: the
    estimator's own threshold, ``serve.estimator.confidence_threshold``)."""

    estimator: PoseEstimator
    catalog: object
    cell: object | None = None
    limits: Limits = field(default_factory=Limits)
    min_score: float | None = None
    warm: bool = False
    _warm_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def name(self) -> str:
        return estimator_name(self.estimator)

    def __post_init__(self):
        if not isinstance(self.estimator, PoseEstimator):
            raise TypeError(f"{type(self.estimator).__name__} is not a base.PoseEstimator (no estimate method)")

    def warmup(self) -> float:
        """The estimator's model-side work (``prepare``: tables, viewpoint models, compiled loops) and one run on a
        blank RGB frame (weights), so that the first request pays no lazy-load cost."""
        with self._warm_lock:
            t0 = time.perf_counter()
            if hasattr(self.estimator, "prepare"):
                self.estimator.prepare(self.catalog)
            cam = Camera(np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]), 640, 480)
            try:
                self.estimator.estimate(Observation(np.full((480, 640, 3), 127, np.uint8), cam), self.catalog)
            except InputError:
                pass  # an estimator may refuse a blank image (or one without depth); its weights are loaded
            self.warm = True
            return (time.perf_counter() - t0) * 1000

    def run(self, image: bytes, camera_text: str | bytes | None, depth: bytes | None = None,
            depth_scale: float | None = None, base_from_gripper: str | None = None) -> EstimateResult:
        t0 = time.perf_counter()
        image_header(image, "image", self.limits)  # cheap checks first: signature, size from the header
        camera = parse_camera(camera_text)
        capture = parse_pose16(base_from_gripper, "base_from_gripper") if base_from_gripper else None
        base_from_cam = None
        if self.cell is not None:
            try:
                base_from_cam = self.cell.base_from_cam(capture)
            except InputError as e:
                raise RequestError(str(e), 422) from None
        rgb = decode_rgb(image, self.limits)
        h, w = rgb.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise RequestError(f"image is {w}x{h} but the camera says {camera.width}x{camera.height}", 422)
        depth_mm = None
        if depth:
            depth_mm = decode_depth(depth, self.limits, depth_scale_of(camera_text, depth_scale))
            if depth_mm.shape != (h, w):
                raise RequestError(f"depth is {depth_mm.shape[1]}x{depth_mm.shape[0]} but the image is {w}x{h}", 422)
        t1 = time.perf_counter()
        try:
            obs = Observation(rgb, camera, depth_mm)
            est = self.estimator.estimate(obs, self.catalog)
        except RequestError:
            raise
        except InputError as e:
            raise RequestError(f"estimator refused the input: {e}", 422) from None
        thr = self.min_score if self.min_score is not None else confidence_threshold(self.estimator, obs)
        dets = answer_poses(est, self.limits.max_detections, thr)
        t2 = time.perf_counter()
        grasps = no_grasp = None
        if self.cell is not None:
            try:
                grasps, no_grasp = self.cell.plan_with_reasons(dets, capture, min_score=thr)
            except InputError as e:
                raise RequestError(f"grasp planning: {e}", 422) from None
        t3 = time.perf_counter()
        timing = {"decode": (t1 - t0) * 1000, "estimate": (t2 - t1) * 1000, "total_service": (t3 - t0) * 1000}
        if self.cell is not None:
            timing["grasp"] = (t3 - t2) * 1000
        return EstimateResult(dets, base_from_cam, grasps, timing, rgb, depth_mm, camera, thr, no_grasp)
