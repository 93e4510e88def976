"""Random sampling for synthetic scenes: per-image generators, rotations, hemisphere cameras, distance ranges.

Every random quantity of image ``index`` comes from ``image_rng(seed, index)`` so that an image does not depend
on which worker made it, on how many workers there are, or on whether the run was interrupted.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat

#: Stream tags, so that e.g. the physics of a scene and the look of one of its views never share numbers.
STREAM_IMAGE = 1
STREAM_SCENE = 2
STREAM_CROP = 3  # paste crop bank


def image_rng(seed: int, index: int, stream: int = STREAM_IMAGE) -> np.random.Generator:
    """Independent generator for image (or physics scene) ``index`` of a dataset made with ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(stream), int(index)]))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed rotation (3, 3) (normalised Gaussian quaternion)."""
    w, x, y, z = rng.normal(size=4)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def inplane_rotation(angle_rad: float) -> np.ndarray:
    """Rotation about the camera's optical (z) axis."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def distance_range_for(camera: Camera, diameters, fill=(0.40, 0.12)) -> tuple[float, float]:
    """Camera distances (mm) at which a part of median ``diameter`` spans ``fill[0]`` (near) to ``fill[1]`` (far)
    of the image's shorter side. For the LM-O parts and intrinsics this gives about 0.48 - 1.6 m, LM-O's range."""
    d = float(np.median(np.asarray(diameters, dtype=np.float64)))
    f = 0.5 * (camera.fx + camera.fy)
    side = float(min(camera.width, camera.height))
    return f * d / (fill[0] * side), f * d / (fill[1] * side)


def sample_hemisphere_camera(rng: np.random.Generator, target, distance: tuple[float, float],
                             elevation_deg: tuple[float, float] = (15.0, 89.0),
                             inplane_deg: tuple[float, float] = (-180.0, 180.0),
                             target_jitter_mm: float = 0.0) -> Pose:
    """``world_from_cam`` for a camera on the upper hemisphere (world z up) around ``target`` looking at it.

    Elevation is measured from the horizontal plane; azimuth uniform; distance uniform in ``distance``; the
    in-plane rotation (about the optical axis) uniform in ``inplane_deg``."""
    target = np.asarray(target, dtype=np.float64) + rng.normal(scale=target_jitter_mm, size=3) * (target_jitter_mm > 0)
    # uniform on the spherical cap: sin(elevation) uniform
    lo, hi = np.sin(np.radians(elevation_deg[0])), np.sin(np.radians(elevation_deg[1]))
    el = np.arcsin(rng.uniform(lo, hi))
    az = rng.uniform(0.0, 2.0 * np.pi)
    r = rng.uniform(*distance)
    eye = target + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    R = look_at_rotmat(eye, target, up=(0.0, 0.0, 1.0))  # world_from_cam, image "up" ~ world up
    R = R @ inplane_rotation(np.radians(rng.uniform(*inplane_deg)))
    return Pose(R, eye)


def backproject_pixel(camera: Camera, u: float, v: float, z: float) -> np.ndarray:
    """Camera-frame point (mm) seen at pixel (u, v) at depth z."""
    return np.array([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z])
