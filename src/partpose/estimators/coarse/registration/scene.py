"""The per-frame data of the mask-free search (``maskfree.py``): the search region, the table plane, and what is
derived from the depth image once per frame (normal maps, the organised points of the projective ICP, the voxelised
clouds of the PPF voting). All mm, camera frame."""

from __future__ import annotations

import numpy as np

from partpose.estimators.base import Observation
from partpose.estimators.coarse.registration.points import PointSet, cloud
from partpose.estimators.coarse.registration.scoring import observed_normals


class Scene:
    """Per-frame data shared by the objects searched: the search-region ``points`` (N, 3) mm -- back-projected depth
    pixels, ``pixels`` (N, 2) int their (v, u) --, the table ``plane`` ``(n, d)`` (unit normal towards the camera
    side, ``n . p + d`` = height above it, mm) or None, and lazily the observed normal map (H, W, 3), the organised
    points of the projective ICP and the voxel versions of the points with normals."""

    def __init__(self, observation: Observation, points: np.ndarray, plane, pixels: np.ndarray,
                 normal_radius_mm: float = 10.0, normal_reach_mm: float = 6.0, normal_min_px: float = 3.1,
                 normal_min_count: int = 15):
        self.observation = observation
        self.normal_radius_mm = normal_radius_mm
        self.normal_reach_mm = normal_reach_mm
        self.normal_min_px = normal_min_px
        self.normal_min_count = normal_min_count
        self._point_normals = None
        self._with_normal = None
        self.points = points
        self.pixels = pixels
        self.plane = plane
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

    @property
    def point_normals(self) -> np.ndarray:
        """(N, 3) unit normals of ``points``, towards the camera: PCA over the search-region pixels around each
        (``scene_kernels.pca_normals``: the pixels within ``normal_radius_mm`` in 3-D and in a disk spanning
        ``normal_reach_mm`` at their depth, at least ``normal_min_px`` (29 pixels); the disk spanning the radius where
        that holds fewer than ``normal_min_count``); (0, 0, 0) where fewer than 3 neighbours. Made once."""
        if self._point_normals is None:
            from partpose.estimators.coarse.registration.scene_kernels import pca_normals

            h, w = self.observation.depth.shape
            v, u = self.pixels[:, 0], self.pixels[:, 1]
            X = np.zeros((h, w, 3))
            X[v, u] = self.points
            region = np.zeros((h, w), np.bool_)
            region[v, u] = True
            self._point_normals = pca_normals(X, region, v, u, float(self.observation.camera.K[0, 0]),
                                              self.normal_reach_mm, self.normal_min_px, self.normal_radius_mm,
                                              self.normal_min_count)
        return self._point_normals

    def voxelised(self, voxel_mm: float) -> PointSet:
        """The search region at ``voxel_mm`` (rounded to 0.1 mm): per occupied voxel the mean of its points and the
        normalised sum of their ``point_normals``; points without a normal are left out. Voxels in grid order."""
        key = round(float(voxel_mm), 1)
        if key not in self._voxels:
            if self._with_normal is None:
                N = self.point_normals
                ok = np.any(N != 0, axis=1)
                self._with_normal = (self.points[ok], N[ok])
            P, N = voxel_average(*self._with_normal, key)
            self._voxels[key] = PointSet(cloud(P, N))
        return self._voxels[key]


def voxel_average(points: np.ndarray, normals: np.ndarray, voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Voxel downsampling of ``points`` (N, 3) mm with unit ``normals`` (N, 3): per occupied cell of a ``voxel_mm``
    grid (from the points' lower corner) the mean point and the normalised normal sum, cells in (x, y, z) grid
    order; cells whose normals cancel are left out. (Open3D's ``voxel_down_sample`` does the same per cell, in a
    hash map's order: its output order then decided which points were PPF references.)"""
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    if len(P) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    ijk = ((P - P.min(axis=0)) / float(voxel_mm)).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    cell = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    uniq, inv, cnt = np.unique(cell, return_inverse=True, return_counts=True)
    k = len(uniq)
    mean = np.stack([np.bincount(inv, P[:, a], k) for a in range(3)], axis=1) / cnt[:, None]
    nsum = np.stack([np.bincount(inv, N[:, a], k) for a in range(3)], axis=1)
    norm = np.linalg.norm(nsum, axis=1)
    ok = norm > 1e-9
    return mean[ok], nsum[ok] / norm[ok, None]


def dominant_plane(pts: np.ndarray, dist_mm: float, tukey_mm=(18.0, 12.0, 9.0, 6.0), sample: int = 4000,
                   trials: int = 300, seed: int = 0) -> tuple[tuple[np.ndarray, float], np.ndarray]:
    """The dominant plane of ``pts`` (N, 3) mm, well defined: a RANSAC start (``trials`` random point triples of a
    ``sample``-point subset, the one with most points within ``dist_mm``) refined on every point by
    iteratively reweighted least squares with a Tukey biweight whose width anneals through ``tukey_mm`` (an
    M-estimator: its fixed point is a property of the cloud, not of the start). Returns ((n, d) with
    n . p + d = 0, the indices of the points within ``dist_mm`` of it).

    Why not RANSAC alone (Open3D's ``segment_plane``, the plane before): on the LM-O frame its plane moved by up to
    1.2 deg and 5 mm from one seed to the next (the table is not flat to the 8 mm band, a sensor's depth bias),
    and the search region with it: over 8 seeds the frame gave 4-7 parts right and 0-1 confident wrong. From every
    one of those starts the annealed refinement reaches the same plane (to 0.02 deg, 0.02 mm), in ~0.1 s instead
    of ~0.45 s. The last width sets which plane: 6 mm locks onto the table's densest part; ending at 18 mm (a
    least-squares fit of the whole band, 0.5 deg away) made the glue confidently wrong on 4 of 8 seeds."""
    from partpose.estimators.coarse.registration.scene_kernels import tukey_plane_moments

    pts = np.ascontiguousarray(pts, np.float64)
    if len(pts) < 3:
        return (np.array([0.0, 0.0, 1.0]), 0.0), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    sub = pts[rng.choice(len(pts), min(sample, len(pts)), replace=False)]
    tri = sub[rng.integers(0, len(sub), (trials, 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(nrm, axis=1)
    ok = norm > 1e-9
    if not ok.any():
        return (np.array([0.0, 0.0, 1.0]), 0.0), np.zeros(0, np.int64)
    nrm = nrm[ok] / norm[ok, None]
    dd = -np.einsum("ij,ij->i", nrm, tri[ok, 0])
    counts = (np.abs(nrm @ sub.T + dd[:, None]) < dist_mm).sum(axis=1)
    k = int(np.argmax(counts))
    n, d = nrm[k], float(dd[k])
    origin = pts.mean(axis=0)
    for c_mm in tukey_mm:
        for _ in range(10):
            sw, s, S = tukey_plane_moments(pts, origin, n, d, float(c_mm))
            if sw < 3:
                break
            mean = s / sw
            w, v = np.linalg.eigh(S / sw - np.outer(mean, mean))
            n2 = v[:, 0] * (1.0 if v[:, 0] @ n >= 0 else -1.0)
            d2 = float(-n2 @ (mean + origin))
            moved = abs(d2 - d) + float(np.linalg.norm(n2 - n)) * 1000.0
            n, d = n2, d2
            if moved < 0.005:  # mm at 1 m
                break
    return (n, d), np.flatnonzero(np.abs(pts @ n + d) < dist_mm)
