"""CAD registration into the fused scene (world = board frame, mm), reusing the registration stage
(``estimators.coarse.registration``: FPFH point sets, ``FpfhRansac``, point-to-plane ``Icp``).

The scene is cut to what stands on the board (farther than ``board_clearance_mm`` above its plane, inside its
footprint). Per part, largest first: global registration (FPFH-RANSAC, a few seeds, plus the 180-degree turns of
the best), coarse-to-fine ICP, the candidate with the most model points on the scene surface wins, and the scene
points it explains are taken out for the next part. An optional initial alignment from 3+ picked point pairs
(``{"<obj_id>": {"model_mm": [[x, y, z], ...], "scene_mm": [[x, y, z], ...]}}``, scene points in the board frame)
replaces the global search for that part.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.errors import FormatError, InputError
from partpose.geometry.pose import Pose, half_turns_about


@dataclass(frozen=True)
class AlignConfig:
    board_clearance_mm: float = 2.0  # scene points nearer the board plane are the board
    ransac_seeds: int = 3  # FPFH-RANSAC runs per part
    ransac_iterations: int = 50000
    voxel_frac_d: float = 0.03  # global-registration voxel = this x diameter, clamped to [2, 6] mm
    model_points: int = 40000  # surface samples of the CAD model (voxelised to fine_voxel_mm for the fine ICP)
    fine_top: int = 2  # candidates (best coarse scores) refined by the fine ICP
    fine_voxel_mm: float = 1.0  # fine ICP: distances below are multiples of this
    fine_distances: tuple[float, ...] = (4.0, 2.0, 1.0)
    fine_iterations: tuple[int, ...] = (20, 20, 30)
    claim_mm: float = 4.0  # scene points this close to a registered part are taken out for the next ones


@dataclass
class Alignment:
    obj_id: int
    world_from_obj: Pose
    fitness: float  # fraction of the model's points within 1.5 mm of the scene surface
    rmse_mm: float  # RMS point-to-point distance of those inliers (mm)
    source: str  # "ransac", "flip" or "pairs"


def read_pairs(path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The picked point pairs file (see the module docstring) -> {obj_id: (model (N, 3), scene (N, 3))}."""
    from partpose.data.io import read_json

    raw = read_json(path)
    if not isinstance(raw, dict):
        raise FormatError(path, 'expected {"<obj_id>": {"model_mm": [[x, y, z], ...], "scene_mm": [...]}}')
    out = {}
    for k, v in raw.items():
        try:
            m = np.asarray(v["model_mm"], np.float64).reshape(-1, 3)
            s = np.asarray(v["scene_mm"], np.float64).reshape(-1, 3)
            oid = int(k)
        except (KeyError, TypeError, ValueError) as e:
            raise FormatError(path, f"object {k!r}: needs model_mm and scene_mm as lists of [x, y, z] ({e})") from None
        if len(m) != len(s) or len(m) < 3:
            raise FormatError(path, f"object {k}: needs 3 or more pairs, as many model as scene points "
                              f"(got {len(m)} and {len(s)})")
        out[oid] = (m, s)
    return out


def kabsch(src: np.ndarray, dst: np.ndarray) -> Pose:
    """``dst_from_src`` least squares rigid fit (Umeyama, "Least-squares estimation of transformation parameters
    between two point patterns", without scale)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return Pose(R, md - R @ ms)


def scene_on_board(points, normals, board_size_mm, clearance_mm: float, margin_mm: float = 40.0):
    """The scene points standing on the board: z < -clearance (z points into the board), inside its footprint."""
    w, h = board_size_mm
    keep = (points[:, 2] < -clearance_mm) & (points[:, 0] > -margin_mm) & (points[:, 0] < w + margin_mm) & \
        (points[:, 1] > -margin_mm) & (points[:, 1] < h + margin_mm)
    return points[keep], normals[keep]


def _score(model_pts, pose: Pose, tree, dist_mm: float = 1.5) -> tuple[float, float]:
    d, _ = tree.query(pose.apply(model_pts), distance_upper_bound=dist_mm)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")


def align_depth(points, normals, catalog, obj_ids, board_size_mm, cfg: AlignConfig = AlignConfig(),
                pairs: dict | None = None, progress=None) -> list[Alignment]:
    """``world_from_obj`` for every part in ``obj_ids`` from the fused scene ``points`` / ``normals`` (N, 3)."""
    from scipy.spatial import cKDTree

    from partpose.estimators.coarse.registration.points import FeatureConfig, PointSet, cloud, make_point_set
    from partpose.estimators.coarse.registration.strategies import FpfhRansac, FpfhRansacConfig, Icp, IcpConfig

    pts, nrm = scene_on_board(points, normals, board_size_mm, cfg.board_clearance_mm)
    if len(pts) < 100:
        raise InputError(f"the fused scene has only {len(pts)} points above the board: are the parts on the board "
                         "and in view of the depth camera?")
    free = np.ones(len(pts), bool)
    order = sorted(obj_ids, key=lambda o: -catalog[o].diameter)
    out = {}
    for oid in order:
        m = catalog[oid]
        vox = float(np.clip(cfg.voxel_frac_d * m.diameter, 2.0, 6.0))
        mp, mn = m.sample_surface(cfg.model_points, seed=0)
        avail = pts[free]
        if len(avail) < 50:
            raise InputError(f"object {oid}: no scene points left to register it (is it on the board?)")
        tree = cKDTree(avail)
        fine_target = PointSet(cloud(avail, nrm[free]))
        fine = Icp(IcpConfig(cfg.fine_distances, cfg.fine_iterations))
        coarse = Icp(IcpConfig((4.0, 2.0, 1.0), (30, 30, 30)))
        src_fine = PointSet(cloud(mp, mn).voxel_down_sample(cfg.fine_voxel_mm))
        cands: list[tuple[Pose, str]] = []
        if pairs is not None and oid in pairs:
            mpair, spair = pairs[oid]
            cands.append((kabsch(mpair, spair), "pairs"))
        else:
            fc = FeatureConfig(vox)
            src = make_point_set(mp, mn, fc)
            tgt = make_point_set(avail, nrm[free], fc)
            for s in range(cfg.ransac_seeds):
                r = FpfhRansac(FpfhRansacConfig(max_iterations=cfg.ransac_iterations, seed=s)).run(src, tgt, vox)
                cands.append((coarse.run(src, tgt, r.transformation, vox).transformation, "ransac"))
            best = max(cands, key=lambda c: _score(mp, c[0], tree)[0])[0]
            cands += [(coarse.run(src, tgt, p, vox).transformation, "flip") for p in
                      half_turns_about(best, (mp.min(axis=0) + mp.max(axis=0)) / 2)]
        refined = []
        cands = sorted(cands, key=lambda c: -_score(mp, c[0], tree, 2.0 * vox)[0])[:cfg.fine_top]
        for p, srcname in cands:
            q = fine.run(src_fine, fine_target, p, cfg.fine_voxel_mm).transformation
            refined.append((q, srcname, *_score(mp, q, tree)))
        pose, srcname, fit, rmse = max(refined, key=lambda c: c[2])
        out[oid] = Alignment(int(oid), pose, fit, rmse, srcname)
        d, _ = cKDTree(pose.apply(mp)).query(pts, distance_upper_bound=cfg.claim_mm)
        free &= ~np.isfinite(d)
        if progress is not None:
            progress()
    return [out[o] for o in obj_ids]


def pairs_path_check(path) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: point pairs file not found")
    return p
