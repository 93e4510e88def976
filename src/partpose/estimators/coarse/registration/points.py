"""Point sets for registration: voxel-downsampled Open3D clouds (mm) with normals and FPFH features (Rusu et al.,
"Fast Point Feature Histograms (FPFH) for 3D Registration")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FeatureConfig:
    """Voxel downsampling + normals + FPFH (radii as multiples of the voxel)."""

    voxel_mm: float = 5.0  # voxel size (mm)
    normal_radius_factor: float = 2.5  # normal neighbourhood radius = factor * voxel
    fpfh_radius_factor: float = 5.0  # FPFH radius = factor * voxel
    fpfh_max_nn: int = 100  # FPFH neighbours


@dataclass
class PointSet:
    """Downsampled Open3D cloud ``pcd`` (mm) with normals and (optionally) FPFH features ``fpfh`` (33, N)."""

    pcd: object
    fpfh: object | None = None

    @property
    def points(self) -> np.ndarray:
        """(N, 3) mm."""
        return np.asarray(self.pcd.points)

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) unit normals (empty when the cloud has none)."""
        return np.asarray(self.pcd.normals)

    def __len__(self):
        return len(self.pcd.points)


def cloud(points, normals=None):
    """(N, 3) mm (and (N, 3) normals) -> Open3D ``PointCloud``."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pcd


def make_point_set(points, normals=None, config: FeatureConfig = FeatureConfig(), fpfh: bool = True,
                   camera_normals: bool = True) -> PointSet:
    """(N, 3) mm (and normals) -> voxel-downsampled PointSet with normals (estimated and, with
    ``camera_normals``, oriented towards the camera at the origin when not given) and FPFH."""
    import open3d as o3d

    pcd = cloud(points, normals).voxel_down_sample(config.voxel_mm)
    if normals is None:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(config.voxel_mm * config.normal_radius_factor, 30))
        if camera_normals:
            pcd.orient_normals_towards_camera_location(np.zeros(3))
    else:
        pcd.normalize_normals()
    return PointSet(pcd, fpfh_features(pcd, config) if fpfh and len(pcd.points) > 0 else None)


def fpfh_features(pcd, config: FeatureConfig):
    """FPFH features (Open3D ``Feature``, 33 x N) of a cloud with normals, radius ``fpfh_radius_factor`` x voxel."""
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(config.voxel_mm * config.fpfh_radius_factor, config.fpfh_max_nn))


def subset(ps: PointSet, idx) -> PointSet:
    """The points ``idx`` of ``ps`` (with their normals and features)."""
    import open3d as o3d

    idx = np.asarray(idx, dtype=np.int64)
    pcd = ps.pcd.select_by_index(idx.tolist())
    f = None
    if ps.fpfh is not None:
        f = o3d.pipelines.registration.Feature()
        f.data = np.asarray(ps.fpfh.data)[:, idx]
    return PointSet(pcd, f)


def remove_outliers(pts: np.ndarray, diameter: float, radius_frac_d: float = 0.75) -> np.ndarray:
    """Drop points (N, 3) mm farther than ``radius_frac_d`` x the diameter from their median (background bleeding
    through a mask's edge); unchanged when fewer than 10 would remain."""
    if len(pts) < 10:
        return pts
    med = np.median(pts, axis=0)
    keep = np.linalg.norm(pts - med, axis=1) < radius_frac_d * diameter
    return pts[keep] if keep.sum() >= 10 else pts
