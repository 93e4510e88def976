"""TSDF fusion of the depth frames into one scene (world = board frame, mm): Open3D ``VoxelBlockGrid``
(Curless and Levoy, "A Volumetric Method for Building Complex Models from Range Images"; Newcombe et al.,
KinectFusion), with the camera poses of the bundle adjustment. Returns the fused cloud with normals and the mesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FusionConfig:
    voxel_mm: float = 1.5  # TSDF voxel
    trunc_voxels: float = 4.0  # truncation distance = this x voxel
    max_depth_mm: float = 2000.0  # depth beyond this is ignored
    crop_margin_mm: float = 60.0  # only fuse the board's footprint + this margin ...
    crop_height_mm: float = 400.0  # ... and up to this height above the board (parts are on it)
    min_weight: float = 3.0  # surface kept where this many frames (at most all) saw it
    block_count: int = 25000  # voxel-block (8^3 voxels) hash map capacity


@dataclass
class Fused:
    points: np.ndarray  # (N, 3) mm, world frame
    normals: np.ndarray  # (N, 3)
    colors: np.ndarray  # (N, 3) float in [0, 1]
    mesh: object  # open3d TriangleMesh (mm, world frame)


def fuse(frames, camera, board_size_mm, cfg: FusionConfig = FusionConfig(), progress=None) -> Fused:
    """``frames``: iterable of (rgb (H, W, 3) uint8, depth (H, W) float32 mm, cam_from_world Pose)."""
    import open3d as o3d
    import open3d.core as o3c

    dev = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                        ((1), (1), (3)), voxel_size=cfg.voxel_mm, block_resolution=8,
                                        block_count=cfg.block_count, device=dev)
    K = o3c.Tensor(camera.K, o3c.float64)
    w, h = board_size_mm
    m = cfg.crop_margin_mm
    n = 0
    for rgb, depth, cam_from_world in frames:
        d = _crop_depth(depth, camera, cam_from_world, (-m, -m, -cfg.crop_height_mm), (w + m, h + m, 5.0))
        dt = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d[..., None])))
        ct = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0))
        E = o3c.Tensor(cam_from_world.matrix, o3c.float64)
        blocks = vbg.compute_unique_block_coordinates(dt, K, E, 1.0, cfg.max_depth_mm, cfg.trunc_voxels)
        vbg.integrate(blocks, dt, ct, K, K, E, 1.0, cfg.max_depth_mm, cfg.trunc_voxels)
        n += 1
        if progress is not None:
            progress()
    thr = float(min(cfg.min_weight, max(n, 1)))
    pcd = vbg.extract_point_cloud(weight_threshold=thr)
    mesh = vbg.extract_triangle_mesh(weight_threshold=thr).to_legacy()
    mesh.compute_vertex_normals()
    pts = pcd.point.positions.numpy().astype(np.float64)
    nrm = pcd.point.normals.numpy().astype(np.float64) if "normals" in pcd.point else np.zeros_like(pts)
    col = pcd.point.colors.numpy().astype(np.float64) if "colors" in pcd.point else np.zeros_like(pts)
    return Fused(pts, nrm, np.clip(col, 0, 1), mesh)


def _crop_depth(depth, camera, cam_from_world, lo, hi) -> np.ndarray:
    """Depth (H, W) float32 mm with the pixels whose world point is outside the box [lo, hi] set to 0."""
    from partpose.geometry.camera import backproject_depth

    pts, vu = backproject_depth(depth, camera.K)
    pw = cam_from_world.inverse().apply(pts)
    inside = np.all((pw >= np.asarray(lo)) & (pw <= np.asarray(hi)), axis=1)
    out = np.zeros_like(depth, dtype=np.float32)
    out[vu[inside, 0], vu[inside, 1]] = depth[vu[inside, 0], vu[inside, 1]]
    return out
