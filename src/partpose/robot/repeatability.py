"""Repeatability of a fixed part measured from N robot poses (seed 000, Fig. 16).

Each capture gives ``base_from_obj_k = base_from_cam_k @ cam_from_obj_k``; the part did not move, so the spread
of these poses is the measurement error of the whole chain (detection, pose, hand-eye, robot). As seed 000 we
report the largest deviation from the mean along x, y, z (mm) and about x, y, z (deg, A/B/C), and as a
percentage of the field of view: x / FOV width, y / FOV height, z / camera distance (seed 000: +-7 mm over
166 mm = 4.21 %, +-4 mm over 136 mm = 2.94 %, 0.39 % of the 377.72 mm camera height).
"""

from __future__ import annotations

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import rotmat_to_axis_angle


def field_of_view_mm(camera: Camera, distance_mm: float) -> tuple[float, float]:
    """Width and height (mm) that the image covers on a plane at ``distance_mm``."""
    return camera.width * distance_mm / camera.fx, camera.height * distance_mm / camera.fy


def repeatability(base_from_obj: list[Pose], fov_mm: tuple[float, float], distance_mm: float,
                  frame: Pose | None = None) -> dict:
    """Spread of repeated part poses. Deviations are expressed in ``frame`` axes (default: the base frame)."""
    if len(base_from_obj) < 2:
        raise InputError(f"repeatability needs at least 2 captures, got {len(base_from_obj)}")
    R_f = np.eye(3) if frame is None else frame.R
    t = np.array([R_f.T @ p.t for p in base_from_obj])
    M = sum(p.R for p in base_from_obj)
    U, _, Vt = np.linalg.svd(M)
    R_mean = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    # small rotation deviation of each capture from the mean, as a rotation vector in the frame axes (deg)
    rot = np.degrees(np.array([R_f.T @ rotmat_to_axis_angle(p.R @ R_mean.T) for p in base_from_obj]))
    dt = t - t.mean(axis=0)
    max_dev = np.abs(dt).max(axis=0)
    max_rot = np.abs(rot).max(axis=0)
    return {
        "n": len(base_from_obj),
        "mean_t_mm": t.mean(axis=0).tolist(),
        "std_mm": dt.std(axis=0, ddof=1).tolist(),
        "max_dev_mm": max_dev.tolist(),
        "std_deg": rot.std(axis=0, ddof=1).tolist(),
        "max_dev_deg": max_rot.tolist(),
        "max_angle_deg": float(np.linalg.norm(rot, axis=1).max()),
        "fov_mm": [float(fov_mm[0]), float(fov_mm[1])],
        "distance_mm": float(distance_mm),
        "percent_fov": [100 * max_dev[0] / fov_mm[0], 100 * max_dev[1] / fov_mm[1], 100 * max_dev[2] / distance_mm],
    }
