"""Depth sources for depth-based estimators: a depth image or a rectified stereo pair (OpenCV SGBM, Hirschmueller,
"Stereo Processing by Semiglobal Matching and Mutual Information"; a learned stereo model can plug in as another
``StereoMatcher``), validated, and back-projected to a point cloud with normals (mm, camera frame). A frame with
depth is a ``base.Observation`` (``Observation(rgb_or_None, camera, depth)`` or ``Observation.from_files``; from
a stereo pair: ``Observation(left_rgb, camera, stereo_depth(left, right, camera, baseline_mm))``).

Every bad input raises ``partpose.errors.InputError`` with a one-line reason: empty or all-zero depth, NaN
depth, an image whose size differs from the camera's, a mask of another size or with no depth inside.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera, backproject_depth


# ----------------------------------------------------------------------------------------------- validation
def check_depth(depth, camera: Camera | None = None, name: str = "depth") -> np.ndarray:
    """Validate a depth image (mm) and return it as float32 (H, W). Raises InputError when it is empty,
    all zero, not 2-D, holds NaN/inf or negative values, or its size differs from ``camera``'s."""
    if depth is None:
        raise InputError(f"{name}: no depth given")
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"{name}: depth must be a single-channel (H, W) image, got shape {d.shape}")
    if d.size == 0:
        raise InputError(f"{name}: depth image is empty")
    d = d.astype(np.float32)
    if not np.all(np.isfinite(d)):
        raise InputError(f"{name}: depth contains NaN or inf (use 0 for missing measurements)")
    if np.any(d < 0):
        raise InputError(f"{name}: depth has negative values (min {float(d.min()):g})")
    if not np.any(d > 0):
        raise InputError(f"{name}: depth is all zero (no valid measurement)")
    if camera is not None and d.shape != (camera.height, camera.width):
        raise InputError(
            f"{name}: depth is {d.shape[1]}x{d.shape[0]} but the camera is {camera.width}x{camera.height}"
        )
    return d


def check_mask(mask, depth: np.ndarray, name: str = "mask", min_points: int = 30) -> np.ndarray:
    """Validate an instance mask against a depth image: same size, non-empty, with at least ``min_points``
    valid depth pixels. Returns a bool (H, W) array."""
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., 0]
    if m.shape != depth.shape:
        raise InputError(f"{name}: mask is {m.shape[1]}x{m.shape[0]} but the depth is {depth.shape[1]}x{depth.shape[0]}")
    m = m > 0
    if not m.any():
        raise InputError(f"{name}: mask is empty")
    n = int(np.count_nonzero(m & (depth > 0)))
    if n < min_points:
        raise InputError(f"{name}: mask has only {n} pixels with depth (need >= {min_points}); no depth under the mask")
    return m


def check_same_size(a: np.ndarray, b: np.ndarray, name_a: str = "image", name_b: str = "depth") -> None:
    if np.asarray(a).shape[:2] != np.asarray(b).shape[:2]:
        sa, sb = np.asarray(a).shape, np.asarray(b).shape
        raise InputError(f"{name_a} is {sa[1]}x{sa[0]} but {name_b} is {sb[1]}x{sb[0]}; they must have the same size")


# ----------------------------------------------------------------------------------------------- depth images
def read_depth_image(path, depth_scale: float = 1.0, camera: Camera | None = None) -> np.ndarray:
    """A BOP-style uint16 depth PNG -> validated float32 depth in mm (value * ``depth_scale``)."""
    from partpose.data.io import read_depth

    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise InputError(f"{path}: depth_scale must be positive, got {depth_scale}")
    return check_depth(read_depth(path, depth_scale), camera, name=str(path))


# ----------------------------------------------------------------------------------------------- stereo
class StereoMatcher(Protocol):
    """Anything that turns a rectified pair into a disparity map (px, left image; <= 0 = invalid)."""

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class SgbmConfig:
    """OpenCV StereoSGBM parameters (rectified pair)."""

    min_disparity: int = 0  # smallest disparity searched (px)
    num_disparities: int = 128  # disparity range (px), multiple of 16
    block_size: int = 5  # matching block side (odd, px)
    uniqueness_ratio: int = 10  # margin (%) by which the best match must win
    speckle_window_size: int = 100  # largest speckle region (px) to remove; 0 = off
    speckle_range: int = 2  # disparity variation inside a speckle (px)
    disp12_max_diff: int = 1  # left-right check tolerance (px); < 0 = off
    mode_3way: bool = True  # SGBM 3-way mode (faster than full 8-path, close in quality)


class SgbmMatcher:
    """Semi-global block matching (Hirschmueller 2008) with OpenCV's StereoSGBM."""

    def __init__(self, config: SgbmConfig = SgbmConfig()):
        if config.num_disparities <= 0 or config.num_disparities % 16:
            raise InputError(f"num_disparities must be a positive multiple of 16, got {config.num_disparities}")
        if config.block_size < 1 or config.block_size % 2 == 0:
            raise InputError(f"block_size must be odd and >= 1, got {config.block_size}")
        self.config = config

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        import cv2

        c = self.config
        gl, gr = _gray(left), _gray(right)
        ch = 1
        sgbm = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity,
            numDisparities=c.num_disparities,
            blockSize=c.block_size,
            P1=8 * ch * c.block_size**2,
            P2=32 * ch * c.block_size**2,
            disp12MaxDiff=c.disp12_max_diff,
            uniquenessRatio=c.uniqueness_ratio,
            speckleWindowSize=c.speckle_window_size,
            speckleRange=c.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY if c.mode_3way else cv2.STEREO_SGBM_MODE_HH,
        )
        return sgbm.compute(gl, gr).astype(np.float32) / 16.0


def _gray(im) -> np.ndarray:
    import cv2

    a = np.asarray(im)
    if a.ndim == 3:
        a = cv2.cvtColor(a.astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return a


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_mm: float, min_disparity: float = 0.5) -> np.ndarray:
    """depth = fx * baseline / disparity (mm); disparities below ``min_disparity`` -> 0 (no measurement)."""
    disp = np.asarray(disparity, dtype=np.float32)
    out = np.zeros_like(disp)
    ok = disp > min_disparity
    out[ok] = float(fx) * float(baseline_mm) / disp[ok]
    return out


def stereo_depth(left, right, camera: Camera, baseline_mm: float, matcher: StereoMatcher | None = None) -> np.ndarray:
    """Depth (mm) in the left camera from a rectified pair; ``camera`` is the rectified left camera."""
    left, right = np.asarray(left), np.asarray(right)
    if left.size == 0 or right.size == 0:
        raise InputError("stereo: empty image")
    check_same_size(left, right, "left image", "right image")
    if left.shape[:2] != (camera.height, camera.width):
        raise InputError(
            f"stereo: images are {left.shape[1]}x{left.shape[0]} but the camera is {camera.width}x{camera.height}"
        )
    if not np.isfinite(baseline_mm) or baseline_mm <= 0:
        raise InputError(f"stereo: baseline must be positive (mm), got {baseline_mm}")
    matcher = matcher or SgbmMatcher()
    depth = disparity_to_depth(matcher.disparity(left, right), camera.fx, baseline_mm)
    return check_depth(depth, camera, name="stereo depth")


# ----------------------------------------------------------------------------------------------- point clouds
@dataclass(frozen=True)
class CloudConfig:
    """Back-projection of depth to a point cloud."""

    min_depth_mm: float = 100.0  # ignore closer measurements
    max_depth_mm: float = 5000.0  # ignore farther measurements
    normal_radius_mm: float = 10.0  # radius of the normal estimation neighbourhood
    normal_max_nn: int = 30  # neighbours used for a normal


def depth_points(depth, camera: Camera, mask=None, config: CloudConfig = CloudConfig()
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Validated depth (mm) -> the points (N, 3) mm, camera frame, of its pixels within the working range (and
    ``mask``) and their (v, u) (N, 2), row-major. Raises InputError when none remains (all-zero depth, or a mask
    with no depth under it)."""
    d = check_depth(depth, camera)
    d = np.where((d >= config.min_depth_mm) & (d <= config.max_depth_mm), d, 0.0)
    if mask is not None:
        mask = check_mask(mask, d)
    pts, pix = backproject_depth(d, camera.K, mask)
    if len(pts) == 0:
        raise InputError(
            f"depth: no measurement between {config.min_depth_mm:g} and {config.max_depth_mm:g} mm"
            + (" under the mask" if mask is not None else "")
        )
    return pts, pix


def depth_to_cloud(depth, camera: Camera, mask=None, config: CloudConfig = CloudConfig(), normals: bool = True):
    """Depth (mm) -> Open3D point cloud (mm, camera frame) with normals oriented towards the camera.

    Raises InputError when no valid point remains (all-zero depth, or a mask with no depth under it)."""
    import open3d as o3d

    pts, _ = depth_points(depth, camera, mask, config)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if normals:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(config.normal_radius_mm, config.normal_max_nn))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
    return pcd
