"""Rigid transforms (SE(3)) in millimetres.

A ``Pose`` named ``b_from_a`` maps points expressed in frame ``a`` into frame ``b``:
``p_b = b_from_a.apply(p_a) = R @ p_a + t``. Composition reads right to left:
``c_from_a = c_from_b @ b_from_a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError


def _as_rotation(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (9,):
        R = R.reshape(3, 3)
    if R.shape != (3, 3):
        raise InputError(f"rotation must be 3x3 (or 9 numbers), got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise InputError("rotation contains NaN or inf")
    return R


def _as_translation(t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (3,):
        raise InputError(f"translation must have 3 numbers, got {t.size}")
    if not np.all(np.isfinite(t)):
        raise InputError("translation contains NaN or inf")
    return t


@dataclass(frozen=True, eq=False)
class Pose:
    """Rigid transform ``x -> R x + t``. ``R``: (3, 3) rotation, ``t``: (3,) translation in mm."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        R = _as_rotation(self.R)
        t = _as_translation(self.t)
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # --- constructors ---------------------------------------------------------------
    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T) -> Pose:
        """From a (4, 4) homogeneous matrix or 16 numbers row-major."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape == (16,):
            T = T.reshape(4, 4)
        if T.shape != (4, 4):
            raise InputError(f"homogeneous matrix must be 4x4 (or 16 numbers), got shape {T.shape}")
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise InputError(f"last row of a homogeneous matrix must be [0 0 0 1], got {T[3].tolist()}")
        return cls(T[:3, :3], T[:3, 3])

    @classmethod
    def from_rvec_tvec(cls, rvec, tvec) -> Pose:
        """From an OpenCV Rodrigues vector (rad) and translation (mm)."""
        from partpose.geometry.rotations import axis_angle_to_rotmat

        return cls(axis_angle_to_rotmat(np.asarray(rvec, dtype=np.float64).reshape(3)), tvec)

    # --- accessors ------------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def to_list16(self) -> list[float]:
        """16 numbers row-major (the JSON format used by the service and robot files)."""
        return [float(x) for x in self.matrix.reshape(-1)]

    # --- algebra --------------------------------------------------------------------
    def __matmul__(self, other):
        if isinstance(other, Pose):
            return Pose(self.R @ other.R, self.R @ other.t + self.t)
        return NotImplemented

    def inverse(self) -> Pose:
        Rt = self.R.T
        return Pose(Rt, -Rt @ self.t)

    def apply(self, points) -> np.ndarray:
        """Transform points. ``points``: (..., 3) in the source frame -> (..., 3) in the target frame."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.R.T + self.t

    def orthonormalized(self) -> Pose:
        """Nearest rotation (SVD) to ``R``; use after reading rounded numbers from text files."""
        U, _, Vt = np.linalg.svd(self.R)
        D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
        return Pose(U @ D @ Vt, self.t)

    def __repr__(self) -> str:
        from partpose.geometry.rotations import rotmat_to_axis_angle

        aa = rotmat_to_axis_angle(self.R)
        return (
            f"Pose(angle={np.degrees(np.linalg.norm(aa)):.3f}deg, axis={np.round(aa / max(np.linalg.norm(aa), 1e-12), 4).tolist()}, "
            f"t_mm={np.round(self.t, 3).tolist()})"
        )

    def allclose(self, other: Pose, atol_R: float = 1e-6, atol_t: float = 1e-6) -> bool:
        return bool(np.allclose(self.R, other.R, atol=atol_R) and np.allclose(self.t, other.t, atol=atol_t))


def half_turns_about(pose: Pose, centre) -> list[Pose]:
    """``pose`` (cam_from_obj) turned by 180 degrees about each object axis through ``centre`` (object frame, mm):
    the usual wrong basins of elongated or flat parts."""
    c = np.asarray(centre, dtype=np.float64)
    out = []
    for F in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        R = pose.R @ F
        out.append(Pose(R, pose.t + pose.R @ c - R @ c))
    return out
