"""The table plane of a scene from its depth image: RANSAC on the back-projected points, refined by a
least-squares plane (SVD) on the inliers.

Frames: ``table`` has z = 0 on the fitted plane, +z towards the camera (up), x = the camera's x projected onto
the plane, origin under the median of the points 10-300 mm above the plane (the parts), so a cell built on it
is centred on what the camera sees. Units: mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera, backproject_depth
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class TableFit:
    """``cam_from_table`` (mm); ``inlier_fraction`` of the sampled depth points within ``inlier_mm`` of the plane;
    ``rms_mm`` of those inliers; ``n_points`` sampled."""

    cam_from_table: Pose
    inlier_fraction: float
    rms_mm: float
    n_points: int
    inlier_mm: float

    def to_dict(self) -> dict:
        return {"cam_from_table": self.cam_from_table.to_list16(), "inlier_fraction": round(self.inlier_fraction, 4),
                "rms_mm": round(self.rms_mm, 3), "n_points": self.n_points, "inlier_mm": self.inlier_mm}


def fit_table(depth_mm: np.ndarray, camera: Camera, inlier_mm: float = 6.0, iterations: int = 400, stride: int = 4,
              seed: int = 0) -> TableFit:
    """Fit the dominant plane of ``depth_mm`` ((H, W) mm, 0 = none) seen by ``camera`` (see the module doc)."""
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.shape != (camera.height, camera.width):
        raise InputError(f"depth is {d.shape[1]}x{d.shape[0]} but the camera is {camera.width}x{camera.height}")
    s = int(stride)
    K = camera.K.copy()
    K[:2] /= s  # intrinsics of d[::s, ::s]: pixel (i, j) is pixel (i s, j s) of the full image
    pts, _ = backproject_depth(d[::s, ::s], K)
    if len(pts) < 100:
        raise InputError(f"depth image has only {len(pts)} valid points (stride {s}): no table to fit")
    rng = np.random.default_rng(seed)
    best, best_n = None, -1
    for _ in range(int(iterations)):
        p3 = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(p3[1] - p3[0], p3[2] - p3[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        k = int(np.count_nonzero(np.abs((pts - p3[0]) @ n) < inlier_mm))
        if k > best_n:
            best, best_n = (p3[0], n), k
    inl = pts[np.abs((pts - best[0]) @ best[1]) < inlier_mm]
    for _ in range(2):  # least-squares plane on the inliers, inliers re-selected once
        c = inl.mean(axis=0)
        n = np.linalg.svd(inl - c, full_matrices=False)[2][2]
        inl = pts[np.abs((pts - c) @ n) < inlier_mm]
    c = inl.mean(axis=0)
    n = np.linalg.svd(inl - c, full_matrices=False)[2][2]
    if n @ c > 0:  # normal towards the camera (the camera centre is at the origin)
        n = -n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    R_cam_from_table = np.column_stack([x, y, n])
    h = (pts - c) @ n
    above = pts[(h > 10.0) & (h < 300.0)]
    foot = c
    if len(above):
        m = np.median(above, axis=0)
        foot = m - ((m - c) @ n) * n
    res = (inl - c) @ n
    return TableFit(Pose(R_cam_from_table, foot), len(inl) / len(pts), float(np.sqrt(np.mean(res ** 2))),
                    int(len(pts)), float(inlier_mm))


def height_above(table: Pose, points_cam: np.ndarray) -> np.ndarray:
    """Signed heights (mm) of camera-frame points above the table plane (``table`` = cam_from_table)."""
    return table.inverse().apply(np.asarray(points_cam, dtype=np.float64))[:, 2]
