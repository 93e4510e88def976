"""Registration strategies (Open3D style: a frozen config, ``run(...) -> RegistrationResult``, all mm):

- ``FpfhRansac``: global registration, RANSAC over FPFH feature matches (Rusu et al., "Fast Point Feature
  Histograms (FPFH) for 3D Registration"; Open3D's ``registration_ransac_based_on_feature_matching``).
- ``Icp``: coarse-to-fine point-to-plane ICP (Chen and Medioni, "Object Modelling by Registration of Multiple
  Range Images") with a Tukey robust kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.estimators.coarse.registration.points import PointSet
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of one registration strategy: ``target_from_source`` and Open3D-style quality figures."""

    transformation: Pose  # target_from_source (here: cam_from_obj)
    fitness: float = 0.0  # fraction of source points with a target point within the max distance
    inlier_rmse: float = float("inf")  # RMS distance (mm) of those inlier pairs
    n_correspondences: int = 0  # inlier correspondences (RANSAC) / pairs (ICP)


@dataclass(frozen=True)
class FpfhRansacConfig:
    """Global registration: RANSAC over FPFH nearest-neighbour matches (Open3D)."""

    max_corr_factor: float = 1.5  # inlier distance = factor * voxel
    max_iterations: int = 100000  # RANSAC iterations at most
    confidence: float = 0.999  # early-stop confidence
    ransac_n: int = 3  # points per sample
    edge_length_ratio: float = 0.9  # edge-length consistency checker (similar triangles)
    mutual_filter: bool = False  # keep only mutual nearest feature matches
    seed: int | None = 0  # Open3D random seed (None: not set)


class FpfhRansac:
    """``run(source, target, voxel_mm) -> RegistrationResult`` with ``target_from_source``."""

    def __init__(self, config: FpfhRansacConfig = FpfhRansacConfig()):
        self.config = config

    def run(self, source: PointSet, target: PointSet, voxel_mm: float) -> RegistrationResult:
        import open3d as o3d

        reg = o3d.pipelines.registration
        c = self.config
        if source.fpfh is None or target.fpfh is None:
            raise InputError("FpfhRansac needs FPFH features on both point sets")
        if len(source) < c.ransac_n or len(target) < c.ransac_n:
            return RegistrationResult(Pose.identity())
        if c.seed is not None:
            o3d.utility.random.seed(int(c.seed))
        dist = c.max_corr_factor * voxel_mm
        r = reg.registration_ransac_based_on_feature_matching(
            source.pcd, target.pcd, source.fpfh, target.fpfh, c.mutual_filter, dist,
            reg.TransformationEstimationPointToPoint(False), c.ransac_n,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(c.edge_length_ratio), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(c.max_iterations, c.confidence))
        return RegistrationResult(Pose.from_matrix(np.asarray(r.transformation)), float(r.fitness),
                                  float(r.inlier_rmse), len(r.correspondence_set))


@dataclass(frozen=True)
class IcpConfig:
    """Point-to-plane ICP, coarse to fine, with a Tukey robust kernel."""

    distances_factor: tuple[float, ...] = (2.5, 1.0)  # max pair distance per stage, x voxel
    iterations: tuple[int, ...] = (20, 20)  # ICP iterations per stage
    tukey_factor: float = 1.0  # Tukey kernel width = factor * stage distance (0 = no kernel)


class Icp:
    """``run(source, target, init, voxel_mm) -> RegistrationResult``; the target needs normals."""

    def __init__(self, config: IcpConfig = IcpConfig()):
        self.config = config

    def run(self, source: PointSet, target: PointSet, init: Pose, voxel_mm: float) -> RegistrationResult:
        import open3d as o3d

        reg = o3d.pipelines.registration
        T = init.matrix
        r = None
        for fac, it in zip(self.config.distances_factor, self.config.iterations):
            d = fac * voxel_mm
            est = (reg.TransformationEstimationPointToPlane(reg.TukeyLoss(self.config.tukey_factor * d))
                   if self.config.tukey_factor > 0 else reg.TransformationEstimationPointToPlane())
            r = reg.registration_icp(source.pcd, target.pcd, d, T, est, reg.ICPConvergenceCriteria(max_iteration=it))
            if len(r.correspondence_set) >= 6:
                T = np.asarray(r.transformation)
        if r is None:
            return RegistrationResult(init)
        return RegistrationResult(Pose.from_matrix(T).orthonormalized(), float(r.fitness), float(r.inlier_rmse),
                                  len(r.correspondence_set))
