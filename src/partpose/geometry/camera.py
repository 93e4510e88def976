"""Pinhole cameras (OpenCV convention: x right, y down, z forward), projection, back-projection.

Pixel coordinates: (u, v) with the centre of the top-left pixel at (0, 0), as in OpenCV and BOP.
Depth and points in mm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Camera:
    """Intrinsics ``K`` (3, 3), image ``width``/``height`` (px), OpenCV ``dist`` (k1,k2,p1,p2[,k3...]) or empty."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape == (9,):
            K = K.reshape(3, 3)
        if K.shape != (3, 3):
            raise InputError(f"camera K must be 3x3 or 9 numbers, got shape {K.shape}")
        if not np.all(np.isfinite(K)):
            raise InputError(f"camera K contains NaN or inf: {K.reshape(-1).tolist()}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"camera focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if not np.allclose(K[2], [0, 0, 1]):
            raise InputError(f"camera K last row must be [0 0 1], got {K[2].tolist()}")
        w, h = int(self.width), int(self.height)
        if w <= 0 or h <= 0:
            raise InputError(f"camera width/height must be positive, got {w}x{h}")
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(dist)):
            raise InputError("camera distortion contains NaN or inf")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        object.__setattr__(self, "dist", dist)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return self.dist.size > 0 and bool(np.any(self.dist != 0))

    @classmethod
    def from_json(cls, path) -> Camera:
        """Read a camera file: ``{"cam_K": 9 numbers, "width", "height", "dist"?}`` or BOP's
        ``camera.json`` (``fx, fy, cx, cy, width, height``)."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: camera file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"{path}: not valid JSON ({e})") from None
        try:
            return cls.from_dict(d)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        if not isinstance(d, dict):
            raise InputError("camera must be a JSON object")
        try:
            if "cam_K" in d:
                K = np.asarray(d["cam_K"], dtype=np.float64)
            elif "K" in d:
                K = np.asarray(d["K"], dtype=np.float64)
            else:
                K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], dtype=np.float64)
            return cls(K, int(d["width"]), int(d["height"]), np.asarray(d.get("dist", []) or [], dtype=np.float64))
        except KeyError as e:
            raise InputError(f"camera is missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise InputError(f"camera has a bad value ({e})") from None

    def to_dict(self) -> dict:
        return {
            "cam_K": [float(x) for x in self.K.reshape(-1)],
            "width": self.width,
            "height": self.height,
            "dist": [float(x) for x in self.dist],
        }

    def scaled(self, sx: float, sy: float | None = None) -> Camera:
        """Camera for the image resized by (sx, sy) (pixel-centre convention kept)."""
        sy = sx if sy is None else sy
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        return Camera(S @ self.K, round(self.width * sx), round(self.height * sy), self.dist)

    def cropped(self, x0: float, y0: float, w: int, h: int) -> Camera:
        K = self.K.copy()
        K[0, 2] -= x0
        K[1, 2] -= y0
        return Camera(K, w, h, self.dist)


def project(points_cam, K) -> np.ndarray:
    """Pinhole projection without distortion. ``points_cam``: (..., 3) mm, camera frame -> (..., 2) px."""
    p = np.asarray(points_cam, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = p[..., 2:3]
    uv = p[..., :2] / z
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]]) + uv[..., ::-1] * np.array([K[0, 1], 0.0])


def project_points(points_obj, cam_from_obj: Pose, camera: Camera) -> np.ndarray:
    """Object-frame points (N, 3) -> pixels (N, 2), with OpenCV distortion when the camera has any."""
    pts = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    if camera.has_distortion:
        import cv2

        rvec, _ = cv2.Rodrigues(cam_from_obj.R)
        uv, _ = cv2.projectPoints(pts, rvec, cam_from_obj.t, camera.K, camera.dist)
        return uv.reshape(-1, 2)
    return project(cam_from_obj.apply(pts), camera.K)


def undistort_points(uv, camera: Camera) -> np.ndarray:
    """Distorted pixels (N, 2) -> ideal pinhole pixels (N, 2) of the same K."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if not camera.has_distortion:
        return uv.reshape(-1, 2)
    import cv2

    return cv2.undistortPoints(uv, camera.K, camera.dist, P=camera.K).reshape(-1, 2)


def backproject_depth(depth_mm, K, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Depth image (H, W) in mm -> points (N, 3) in the camera frame (mm) and their pixel indices (N, 2) as (v, u).

    Pixels with depth <= 0 (or outside ``mask``) are dropped.
    """
    depth = np.asarray(depth_mm, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    valid = depth > 0
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(valid)
    z = depth[v, u]
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), np.stack([v, u], axis=1)


def depth_to_distance(depth_mm, K) -> np.ndarray:
    """Convert depth (z) to the distance from the optical centre, as bop_toolkit ``depth_im_to_dist_im_fast``."""
    depth = np.asarray(depth_mm, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(x * x + y * y + 1.0)
