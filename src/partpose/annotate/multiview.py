"""Part poses without depth: several views at once, with the camera poses known from the board.

1. Foreground per frame: the board's appearance is known, so the frame is compared with the board rendered at
   the frame's pose (``robot.synthetic.render_board_view``, a gain/offset fitted for the exposure); pixels that
   differ are the parts. Outside the board's image region nothing is known (neither part nor background).
2. Visual hull (Laurentini, "The Visual Hull Concept for Silhouette-Based Image Understanding"): voxels above
   the board kept where every view that knows them sees foreground. Its surface stands in for the fused depth
   cloud in the CAD registration (``align.align_depth``): a rough initial pose per part.
3. Joint silhouette alignment of all parts: the parts are rendered in each view, the pixels on the outline of
   their union are lifted onto the model surfaces (rendered depth), and all poses are moved so that these points
   project onto the observed outline: residual = signed distance (px) of the observed foreground at the
   projection (a region-based silhouette term in the spirit of Rosenhahn et al., "A Comparison of Shape Matching
   Methods for Contour Based Pose Estimation"), soft-L1, ``scipy.optimize.least_squares``, a few re-render rounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import project
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

UNKNOWN, BACKGROUND, FOREGROUND = 0, 1, 2


@dataclass(frozen=True)
class MultiViewConfig:
    diff_threshold: float = 30.0  # grey levels (any channel): observed vs expected board
    close_px: int = 5  # morphological closing of the foreground (fills low-contrast gaps)
    hull_voxel_mm: float = 3.0
    hull_height_mm: float = 300.0  # parts are at most this tall
    hull_claim_mm: float = 10.0  # hull points this close to a registered part are its (hull registration)
    min_known_frac: float = 0.3  # a voxel must be seen inside the board region in this fraction of the views
    max_views: int = 16  # views used by the silhouette alignment (evenly picked)
    rounds: int = 4  # re-render rounds
    select_views: int = 6  # views that pick among the 180-degree turns of each start
    max_nfev: int = 15  # least-squares evaluations per round
    robust_px: float = 2.0  # soft-L1 scale (px)
    max_step_deg: float = 15.0  # the alignment's basin: no part moves more than this per round


def expected_board(board, camera, cam_from_world, board_img=None):
    """(H, W) float expected grey image of the board and (H, W) bool region where it is known."""
    from partpose.robot.synthetic import render_board_view

    board_img = board.image(10.0) if board_img is None else board_img
    grey = render_board_view(board, camera, cam_from_world, supersample=2, image_noise=0.0, background=0,
                             _board_img=board_img).astype(np.float32)
    # the known region: board + its one-square white border (render_board_view pads it), from a flat render
    region = render_board_view(board, camera, cam_from_world, supersample=1, image_noise=0.0, background=0,
                               _board_img=np.full_like(board_img, 255)) > 128
    return grey, region


def foreground(rgb, board, camera, cam_from_world, cfg: MultiViewConfig, board_img=None) -> np.ndarray:
    """(H, W) uint8 labels UNKNOWN / BACKGROUND / FOREGROUND of one frame."""
    import cv2

    exp, region = expected_board(board, camera, cam_from_world, board_img)
    region = cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    e = cv2.GaussianBlur(exp, (0, 0), 1.0)
    o = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), 1.0)
    dark, bright = region & (e < 50), region & (e > 205)
    diff = np.zeros(e.shape, np.float32)
    for c in range(3):  # the board is grey: colour differences count per channel; exposure fitted per channel
        # robust exposure fit: medians of the observed dark and bright squares (the parts cover less than half)
        lo, hi = float(np.median(o[..., c][dark])), float(np.median(o[..., c][bright]))
        e_lo, e_hi = float(np.median(e[dark])), float(np.median(e[bright]))
        a = (hi - lo) / max(e_hi - e_lo, 1.0)
        diff = np.maximum(diff, np.abs(o[..., c] - (lo + a * (e - e_lo))))
    fg = (diff > cfg.diff_threshold) & region
    k = np.ones((cfg.close_px, cfg.close_px), np.uint8)
    fg = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, k)
    # fill holes (parts with board-like colours inside): every outer contour is filled
    cnts, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(fg)
    cv2.drawContours(filled, [c for c in cnts if cv2.contourArea(c) > 30], -1, 1, thickness=cv2.FILLED)
    lab = np.full(fg.shape, UNKNOWN, np.uint8)
    lab[region] = BACKGROUND
    lab[filled > 0] = FOREGROUND  # parts may stick out of the board region
    return lab


@dataclass
class Hull:
    """Occupancy ``occ`` (X, Y, Z) bool on voxels of ``voxel_mm`` whose centres are ``xs``, ``ys``, ``zs`` (mm)."""

    occ: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    zs: np.ndarray
    voxel_mm: float

    def _points(self, mask: np.ndarray) -> np.ndarray:
        i, j, k = np.nonzero(mask)
        return np.stack([self.xs[i], self.ys[j], self.zs[k]], axis=1)

    def components(self, min_voxels: int = 50) -> list[np.ndarray]:
        """Surface points (N, 3) of each connected part of the hull, largest first."""
        from scipy import ndimage

        lab, n = ndimage.label(self.occ, np.ones((3, 3, 3)))
        surf = self.occ & ~ndimage.binary_erosion(self.occ)
        sizes = ndimage.sum(self.occ, lab, range(1, n + 1))
        order = [int(c) + 1 for c in np.argsort(-sizes) if sizes[c] >= min_voxels]
        return [self._points(surf & (lab == c)) for c in order]

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the points fall in occupied voxels."""
        v = self.voxel_mm
        i = np.round((points[:, 0] - self.xs[0]) / v).astype(int)
        j = np.round((points[:, 1] - self.ys[0]) / v).astype(int)
        k = np.round((self.zs[0] - points[:, 2]) / v).astype(int)  # zs decrease (up is -z)
        ok = (i >= 0) & (i < len(self.xs)) & (j >= 0) & (j < len(self.ys)) & (k >= 0) & (k < len(self.zs))
        out = np.zeros(len(points), bool)
        out[ok] = self.occ[i[ok], j[ok], k[ok]]
        return out


def visual_hull(labels: list[np.ndarray], cam_from_world: list[Pose], camera, board_size_mm,
                cfg: MultiViewConfig) -> Hull:
    """The visual hull of the foreground above the board (voxels of ``hull_voxel_mm``)."""
    from scipy import ndimage

    w, h = board_size_mm
    v = cfg.hull_voxel_mm
    xs, ys, zs = np.arange(v / 2, w, v), np.arange(v / 2, h, v), -np.arange(v / 2, cfg.hull_height_mm, v)
    X = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = np.ones(len(X), bool)
    known = np.zeros(len(X), np.int32)
    for lab, cw in zip(labels, cam_from_world):
        pc = cw.apply(X)
        uv = np.round(project(pc, camera.K)).astype(int)
        inside = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < camera.height)
        lv = np.full(len(X), UNKNOWN, np.uint8)
        lv[inside] = lab[uv[inside, 1], uv[inside, 0]]
        keep &= lv != BACKGROUND
        known += lv != UNKNOWN
    keep &= known >= cfg.min_known_frac * len(labels)
    occ = ndimage.binary_opening(keep.reshape(len(xs), len(ys), len(zs)))
    return Hull(occ, xs, ys, zs, v)


def init_from_hull(hull: Hull, catalog, obj_ids, board_size_mm, align_cfg, pairs=None) -> dict[int, Pose]:
    """A rough ``world_from_obj`` per part from the visual hull (``align.align_depth`` on hull surfaces): each part
    is registered into each connected hull part big enough to hold it, scored by the fraction of its points inside
    the hull (the hull holds the part) x its surface fit, and given to the best one; parts sharing a hull part
    (touching parts, or merged silhouettes) are then registered into it together, each claiming its points."""
    import open3d as o3d

    from partpose.annotate.align import align_depth

    comps = [c for c in hull.components() if len(c) >= 30]
    if not comps:
        raise InputError("the visual hull is empty: the parts could not be told apart from the board")
    normals = []
    for pts in comps:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(4 * hull.voxel_mm, 30))
        pcd.orient_normals_to_align_with_direction(np.array([0.0, 0.0, -1.0]))
        normals.append(np.asarray(pcd.normals))

    def score(o, P):
        return float(hull.inside(P.apply(catalog[o].sample_points(2000, seed=0))).mean())

    best: dict[int, tuple[float, int, Pose]] = {}
    for o in obj_ids:
        for ci, (pts, nrm) in enumerate(zip(comps, normals)):
            if np.linalg.norm(np.ptp(pts, axis=0)) < 0.6 * catalog[o].diameter:
                continue  # too small to hold the part (a phantom volume of the hull)
            a = align_depth(pts, nrm, catalog, [o], board_size_mm, align_cfg, pairs)[0]
            sc = score(o, a.world_from_obj) * a.fitness
            if o not in best or sc > best[o][0]:
                best[o] = (sc, ci, a.world_from_obj)
    missing = [o for o in obj_ids if o not in best]
    if missing:
        raise InputError(f"parts {missing}: not found in the visual hull of the images")
    out = {o: best[o][2] for o in obj_ids}
    for ci in {b[1] for b in best.values()}:
        share = [o for o in obj_ids if best[o][1] == ci]
        if len(share) > 1:
            for a in align_depth(comps[ci], normals[ci], catalog, share, board_size_mm, align_cfg, pairs):
                out[a.obj_id] = a.world_from_obj
    return out


def signed_distance(lab: np.ndarray) -> np.ndarray:
    """(H, W) float32 px: > 0 outside the foreground, < 0 inside; NaN where unknown."""
    import cv2

    fg = (lab == FOREGROUND).astype(np.uint8)
    out = cv2.distanceTransform(1 - fg, cv2.DIST_L2, 5) - cv2.distanceTransform(fg, cv2.DIST_L2, 5)
    out = out.astype(np.float32)
    out[(lab == UNKNOWN) & (fg == 0)] = np.nan
    return out


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = img.shape
    u = np.clip(uv[:, 0], 0, w - 1.001)
    v = np.clip(uv[:, 1], 0, h - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return (img[v0, u0] * (1 - a) * (1 - b) + img[v0, u0 + 1] * a * (1 - b) + img[v0 + 1, u0] * (1 - a) * b
            + img[v0 + 1, u0 + 1] * a * b)


def outline_points(renderer, obj_ids, world_from_obj, cw: Pose, camera, stride: int = 2):
    """Pixels on the outer outline of the rendered union of the parts (every ``stride``-th), lifted to model
    points: (owner index (M,), object-frame points (M, 3))."""
    import cv2

    inst = [(o, cw @ world_from_obj[o]) for o in obj_ids]
    out = renderer.render(inst, camera, rgb=False, depth=True, masks=False)
    fg = (out.inst >= 0).astype(np.uint8)
    # the outer outline only: the observed foreground has its holes filled too
    cnts, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        return np.zeros(0, int), np.zeros((0, 3))
    uv = np.concatenate([c.reshape(-1, 2) for c in cnts])[::stride]
    u, v = uv[:, 0], uv[:, 1]
    z = out.depth[v, u].astype(np.float64)
    owner = out.inst[v, u].astype(int)
    pc = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=1)
    X = np.zeros_like(pc)
    for k, o in enumerate(obj_ids):
        s = owner == k
        X[s] = (cw @ world_from_obj[o]).inverse().apply(pc[s])
    return owner, X


class _Residuals:
    """Signed outline distances (px) of all parts in all views for pose updates ``x`` (6 per part: rotation
    vector about the part's centre, world frame, and translation, mm)."""

    def __init__(self, data, cams, sdfs, obj_ids, poses, centres, camera):
        self.data, self.cams, self.obj_ids, self.poses, self.centres, self.camera = data, cams, obj_ids, poses, \
            centres, camera
        self.sdfs = [np.nan_to_num(s, nan=0.0) for s in sdfs]
        self.known = [np.isfinite(s).astype(np.float32) for s in sdfs]

    def moved(self, x) -> dict[int, Pose]:
        out = {}
        for k, o in enumerate(self.obj_ids):
            d = x[6 * k:6 * k + 6]
            P = self.poses[o]
            c = P.apply(self.centres[o])
            R = axis_angle_to_rotmat(d[:3])
            out[o] = Pose(R @ P.R, R @ (P.t - c) + c + d[3:])
        return out

    def __call__(self, x) -> np.ndarray:
        res = []
        moved = self.moved(x)
        for (owner, X), cw, sdf, known in zip(self.data, self.cams, self.sdfs, self.known):
            for k, o in enumerate(self.obj_ids):
                s = owner == k
                if not s.any():
                    continue
                uv = project((cw @ moved[o]).apply(X[s]), self.camera.K)
                res.append(np.where(_bilinear(known, uv) > 0.99, _bilinear(sdf, uv), 0.0))
        return np.concatenate(res) if res else np.zeros(1)


def _cost(r, obj_ids, poses, cams, sdfs, centres, camera, robust_px: float) -> float:
    """Soft-L1 silhouette cost of ``poses`` as they are."""
    data = [outline_points(r, obj_ids, poses, cw, camera, stride=3) for cw in cams]
    f = _Residuals(data, cams, sdfs, obj_ids, poses, centres, camera)(np.zeros(6 * len(obj_ids))) / robust_px
    return float(np.mean(2 * (np.sqrt(1 + f ** 2) - 1)))


def _choose_turns(r, obj_ids, poses, cams, sdfs, centres, catalog, camera, cfg: MultiViewConfig) -> dict:
    """Per part, keep the start or one of its 180-degree turns (the usual wrong basins of hull registration),
    whichever fits the silhouettes best (a few views)."""
    from partpose.geometry.pose import half_turns_about

    k = np.unique(np.linspace(0, len(cams) - 1, min(cfg.select_views, len(cams))).round().astype(int))
    cs, ss = [cams[i] for i in k], [sdfs[i] for i in k]
    poses = dict(poses)
    for o in obj_ids:
        v = np.asarray(catalog[o].vertices, np.float64)
        cands = [poses[o]] + half_turns_about(poses[o], (v.min(axis=0) + v.max(axis=0)) / 2)
        costs = [_cost(r, obj_ids, {**poses, o: c}, cs, ss, centres, camera, cfg.robust_px) for c in cands]
        poses[o] = cands[int(np.argmin(costs))]
    return poses


def refine_silhouettes(labels, cam_from_world: list[Pose], camera, catalog, init: dict[int, Pose],
                       cfg: MultiViewConfig, progress=None) -> tuple[dict[int, Pose], dict]:
    """Joint silhouette alignment of all parts (see the module docstring). Returns poses and figures."""
    from scipy.optimize import least_squares

    from partpose.render.renderer import Renderer

    obj_ids = list(init)
    pick = np.unique(np.linspace(0, len(labels) - 1, min(cfg.max_views, len(labels))).round().astype(int))
    sdfs = [signed_distance(labels[i]) for i in pick]
    cams = [cam_from_world[i] for i in pick]
    poses = dict(init)
    centres = {o: catalog[o].vertices.mean(axis=0) for o in obj_ids}
    rms = []
    with Renderer(camera.width, camera.height) as r:
        for o in obj_ids:
            r.add_model(catalog[o], o)
        poses = _choose_turns(r, obj_ids, poses, cams, sdfs, centres, catalog, camera, cfg)
        for _ in range(cfg.rounds):
            data = [outline_points(r, obj_ids, poses, cw, camera) for cw in cams]

            fun = _Residuals(data, cams, sdfs, obj_ids, dict(poses), centres, camera)
            sol = least_squares(fun, np.zeros(6 * len(obj_ids)), loss="soft_l1", f_scale=cfg.robust_px,
                                diff_step=1e-4, x_scale=np.tile([0.01, 0.01, 0.01, 1.0, 1.0, 1.0], len(obj_ids)),
                                max_nfev=cfg.max_nfev)
            step = np.degrees(np.linalg.norm(sol.x.reshape(-1, 6)[:, :3], axis=1))
            if np.any(step > cfg.max_step_deg):
                break  # left the basin: keep the last good poses
            poses = fun.moved(sol.x)
            rms.append(float(np.sqrt(np.mean(sol.fun ** 2))))
            if progress is not None:
                progress()
    if not rms:
        raise InputError("the multi-view silhouette alignment did not converge (parts not separable from the "
                         "board in the images?)")
    return poses, {"silhouette_rms_px": rms, "views": [int(i) for i in pick]}
