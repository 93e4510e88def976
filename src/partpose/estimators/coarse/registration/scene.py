"""The per-frame data of the mask-free search (``maskfree.py``): the search region, the table plane, and what is
derived from the depth image once per frame (normal maps, the organised points of the projective ICP, the voxelised
clouds of the PPF voting). All mm, camera frame."""

from __future__ import annotations

import numpy as np

from partpose.estimators.base import Observation
from partpose.estimators.coarse.registration.points import PointSet, cloud
from partpose.estimators.coarse.registration.scoring import observed_normals


class Scene:
    """Per-frame data shared by the objects searched: the search-region ``points`` (N, 3) mm, the table ``plane``
    ``(n, d)`` (unit normal towards the camera side, ``n . p + d`` = height above it, mm) or None, and lazily the
    scene cloud with normals, its voxel versions and the observed normal map (H, W, 3)."""

    def __init__(self, observation: Observation, points: np.ndarray, plane, normal_radius_mm: float):
        self.observation = observation
        self.points = points
        self.plane = plane
        self.normal_radius_mm = normal_radius_mm
        self._pcd = None
        self._normals = None
        self._organised = None
        self._normals64 = None
        self._depth64 = None
        self._voxels: dict[float, PointSet] = {}

    @property
    def normals(self) -> np.ndarray:
        if self._normals is None:
            self._normals = observed_normals(self.observation.depth, self.observation.camera)
        return self._normals

    @property
    def normals64(self) -> np.ndarray:
        """``normals`` as float64 (the compiled loops' type), made once."""
        if self._normals64 is None:
            self._normals64 = np.ascontiguousarray(self.normals, np.float64)
        return self._normals64

    @property
    def depth64(self) -> np.ndarray:
        """The observed depth (H, W) mm as float64, made once."""
        if self._depth64 is None:
            self._depth64 = np.ascontiguousarray(self.observation.depth, np.float64)
        return self._depth64

    @property
    def organised(self) -> np.ndarray:
        """(H, W, 3) float64 mm: the observed points of the search region's pixels (0 elsewhere) -- the targets of
        the projective ICP."""
        if self._organised is None:
            from partpose.estimators.coarse.registration.segments import above_table_mask

            obs = self.observation
            cam, depth = obs.camera, obs.depth
            keep = above_table_mask(self.points, cam, depth.shape) & (depth > 0)
            v, u = np.nonzero(keep)
            z = depth[v, u].astype(np.float64)
            X = np.zeros((*depth.shape, 3))
            K = cam.K
            X[v, u] = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
            self._organised = X
        return self._organised

    def voxelised(self, voxel_mm: float) -> PointSet:
        """The search region at ``voxel_mm`` (rounded to 0.1 mm), with camera-facing normals."""
        import open3d as o3d

        key = round(float(voxel_mm), 1)
        if self._pcd is None:
            self._pcd = cloud(self.points)
            self._pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.normal_radius_mm, 30))
            self._pcd.orient_normals_towards_camera_location(np.zeros(3))
        if key not in self._voxels:
            ds = self._pcd.voxel_down_sample(key)
            ds.normalize_normals()
            self._voxels[key] = PointSet(ds)
        return self._voxels[key]


def dominant_plane(pts: np.ndarray, dist_mm: float) -> tuple[tuple[np.ndarray, float], np.ndarray]:
    """The dominant plane of ``pts`` (N, 3) mm: Open3D's seeded RANSAC over every point, at most 500 iterations,
    stopping once a better plane is 99.99 % unlikely given the best inlier ratio so far (the standard RANSAC rule;
    on the LM-O frame the same plane as all 500, in half the time). Returns ((n, d) with n . p + d = 0, the inlier
    indices). Kept on the whole cloud: planes from a sample (numpy RANSAC, 0.07-0.7 s) moved the search region by a
    few mm and lost or mis-posed the LM-O glue (a thin part whose base the 8 mm plane margin cuts), measured over
    3 seeds."""
    import open3d as o3d

    from partpose.estimators.coarse.registration.points import cloud

    if len(pts) < 3:
        return (np.array([0.0, 0.0, 1.0]), 0.0), np.zeros(0, np.int64)
    o3d.utility.random.seed(0)  # deterministic plane
    plane, inl = cloud(pts).segment_plane(dist_mm, 3, 500, probability=0.9999)
    return (np.asarray(plane[:3], np.float64), float(plane[3])), np.asarray(inl, np.int64)
