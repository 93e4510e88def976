"""Surface keypoints and 3D boxes in the object frame (mm).

Farthest-point sampling as in PVNet / CB-PVNet (seeds 001, 002): K = 8 keypoints on the model surface,
started from the centre so that they spread over the whole part; the centre is appended as keypoint K.
"""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points, k: int, start=None) -> np.ndarray:
    """Greedy FPS. ``points``: (N, 3) -> indices (k,). The first pick is the point farthest from ``start``
    (default: the points' centroid), which makes the result deterministic."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must be (N, 3) with N > 0, got {pts.shape}")
    k = min(int(k), len(pts))
    start = pts.mean(axis=0) if start is None else np.asarray(start, dtype=np.float64)
    d = np.linalg.norm(pts - start, axis=1)
    idx = np.empty(k, dtype=np.int64)
    for i in range(k):
        j = int(np.argmax(d))
        idx[i] = j
        d = np.minimum(d, np.linalg.norm(pts - pts[j], axis=1))
    return idx


def bbox_center(model_info: dict) -> np.ndarray:
    """Centre (3,) of the model's axis-aligned box from models_info (``min_x``, ``size_x``, ...)."""
    return np.array([model_info[f"min_{a}"] + 0.5 * model_info[f"size_{a}"] for a in "xyz"], dtype=np.float64)


def bbox_corners(model_info: dict) -> np.ndarray:
    """The 8 corners (8, 3) of the axis-aligned 3D box from models_info, in mm (x fastest)."""
    mn = np.array([model_info[f"min_{a}"] for a in "xyz"], dtype=np.float64)
    sz = np.array([model_info[f"size_{a}"] for a in "xyz"], dtype=np.float64)
    corners = [[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)]
    return mn + np.asarray(corners, dtype=np.float64) * sz


def fps_keypoints(vertices, k: int = 8, center=None) -> np.ndarray:
    """K FPS keypoints on the surface plus the centre: (k + 1, 3) mm; the centre is the last row.

    ``center`` defaults to the centre of the vertices' bounding box (PVNet uses the box centre).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if center is None:
        center = 0.5 * (v.min(axis=0) + v.max(axis=0))
    center = np.asarray(center, dtype=np.float64)
    idx = farthest_point_sampling(v, k, start=center)
    return np.concatenate([v[idx], center[None]], axis=0)
