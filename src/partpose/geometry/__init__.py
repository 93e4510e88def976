"""Geometry at the bottom of the stack: poses, rotations, cameras, symmetries, keypoints (mm, rad)."""

from partpose.geometry.camera import Camera, backproject_depth, project, project_points
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import (
    axis_angle_to_rotmat,
    quat_to_rotmat,
    rotation_angle_deg,
    rotmat_to_axis_angle,
    rotmat_to_quat,
)
from partpose.geometry.symmetry import is_symmetric, symmetry_transforms

__all__ = [
    "Camera",
    "Pose",
    "axis_angle_to_rotmat",
    "backproject_depth",
    "is_symmetric",
    "project",
    "project_points",
    "quat_to_rotmat",
    "rotation_angle_deg",
    "rotmat_to_axis_angle",
    "rotmat_to_quat",
    "symmetry_transforms",
]
