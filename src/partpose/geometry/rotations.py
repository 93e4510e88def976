"""Rotation format conversions, named ``<src>_to_<dst>``.

Quaternions are (w, x, y, z), scalar first. Angles in radians. Batched where noted: leading dims ``...``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotmat_to_quat(R) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) wxyz, w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # xyzw
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_rotmat(q) -> np.ndarray:
    """(..., 4) wxyz (normalised here) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.reshape(-1, 4)
    R = Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def axis_angle_to_rotmat(aa) -> np.ndarray:
    """Rodrigues vector(s) (..., 3), angle = norm in rad -> (..., 3, 3)."""
    aa = np.asarray(aa, dtype=np.float64)
    R = Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix()
    return R.reshape(aa.shape[:-1] + (3, 3))


def rotmat_to_axis_angle(R) -> np.ndarray:
    """(..., 3, 3) -> Rodrigues vector(s) (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    aa = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return aa.reshape(R.shape[:-2] + (3,))


def euler_to_rotmat(angles, order: str = "xyz") -> np.ndarray:
    """Extrinsic Euler angles (rad) in ``order`` -> (..., 3, 3)."""
    angles = np.asarray(angles, dtype=np.float64)
    R = Rotation.from_euler(order, angles.reshape(-1, 3)).as_matrix()
    return R.reshape(angles.shape[:-1] + (3, 3))


def rotmat_to_6d(R) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns (Zhou et al. CVPR 2019, used by GDR-Net / OA-Pose)."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def r6d_to_rotmat(r6) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) via Gram-Schmidt (Zhou et al. CVPR 2019)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2p / np.linalg.norm(a2p, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def rotation_angle_deg(R_a, R_b) -> np.ndarray:
    """Angle (deg) of the relative rotation ``R_a R_b^T`` (bop_toolkit ``re``), clipped for stability."""
    R_a = np.asarray(R_a, dtype=np.float64)
    R_b = np.asarray(R_b, dtype=np.float64)
    tr = np.trace(R_a @ np.swapaxes(R_b, -1, -2), axis1=-2, axis2=-1)
    cos = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def look_at_rotmat(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation ``world_from_cam`` (OpenCV camera: x right, y down, z forward) looking from eye to target."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking along up: pick another up
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)
