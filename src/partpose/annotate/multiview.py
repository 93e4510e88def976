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
    diff_threshold: float = 45.0  # grey levels: observed vs expected board
    close_px: int = 5  # morphological closing of the foreground (fills low-contrast gaps)
    hull_voxel_mm: float = 3.0
    hull_height_mm: float = 300.0  # parts are at most this tall
    min_known_frac: float = 0.3  # a voxel must be seen inside the board region in this fraction of the views
    max_views: int = 16  # views used by the silhouette alignment (evenly picked)
    rounds: int = 6  # re-render rounds
    robust_px: float = 2.0  # soft-L1 scale (px)
    max_step_deg: float = 15.0  # the alignment's basin: no part moves more than this per round


def expected_board(board, camera, cam_from_world, board_img=None):
    """(H, W) float expected grey image of the board and (H, W) bool region where it is known."""
    from partpose.robot.synthetic import render_board_view

    grey = render_board_view(board, camera, cam_from_world, supersample=1, image_noise=0.0, background=0,
                             _board_img=board_img).astype(np.float32)
    # the known region: board + its one-square white border (render_board_view pads it), from a flat render
    region = render_board_view(board, camera, cam_from_world, supersample=1, image_noise=0.0, background=0,
                               _board_img=np.full_like(board_img, 255) if board_img is not None else None) > 128
    return grey, region


def foreground(rgb, board, camera, cam_from_world, cfg: MultiViewConfig, board_img=None) -> np.ndarray:
    """(H, W) uint8 labels UNKNOWN / BACKGROUND / FOREGROUND of one frame."""
    import cv2

    exp, region = expected_board(board, camera, cam_from_world, board_img)
    obs = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    region = cv2.erode(region.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    e, o = cv2.GaussianBlur(exp, (0, 0), 1.0), cv2.GaussianBlur(obs, (0, 0), 1.0)
    A = np.stack([e[region], np.ones(int(region.sum()))], axis=1)
    a, b = np.linalg.lstsq(A, o[region], rcond=None)[0]  # exposure: obs ~ a * expected + b
    fg = (np.abs(o - (a * e + b)) > cfg.diff_threshold) & region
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


def visual_hull(labels: list[np.ndarray], cam_from_world: list[Pose], camera, board_size_mm,
                cfg: MultiViewConfig) -> np.ndarray:
    """(N, 3) world points (mm) on the surface of the visual hull of the foreground above the board."""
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
    occ = keep.reshape(len(xs), len(ys), len(zs))
    occ = ndimage.binary_opening(occ)
    surf = occ & ~ndimage.binary_erosion(occ)
    return X[surf.reshape(-1)]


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


def outline_points(renderer, obj_ids, world_from_obj, cw: Pose, camera):
    """Pixels on the outline of the rendered union of the parts, lifted to model points: (owner index (M,),
    object-frame points (M, 3))."""
    import cv2

    inst = [(o, cw @ world_from_obj[o]) for o in obj_ids]
    out = renderer.render(inst, camera, rgb=False, depth=True, masks=False)
    fg = (out.inst >= 0).astype(np.uint8)
    edge = (fg > 0) & (cv2.erode(fg, np.ones((3, 3), np.uint8)) == 0)
    v, u = np.nonzero(edge)
    z = out.depth[v, u].astype(np.float64)
    owner = out.inst[v, u].astype(int)
    pc = np.stack([(u - camera.cx) * z / camera.fx, (v - camera.cy) * z / camera.fy, z], axis=1)
    X = np.zeros_like(pc)
    for k, o in enumerate(obj_ids):
        s = owner == k
        X[s] = (cw @ world_from_obj[o]).inverse().apply(pc[s])
    return owner, X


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
        for _ in range(cfg.rounds):
            data = [outline_points(r, obj_ids, poses, cw, camera) for cw in cams]

            def apply(x, o, k):
                d = x[6 * k:6 * k + 6]
                P = poses[o]
                c = P.apply(centres[o])  # rotate about the part's centre (world), then translate
                R = axis_angle_to_rotmat(d[:3])
                return Pose(R @ P.R, R @ (P.t - c) + c + d[3:])

            def residuals(x):
                res = []
                moved = {o: apply(x, o, k) for k, o in enumerate(obj_ids)}
                for (owner, X), cw, sdf in zip(data, cams, sdfs):
                    for k, o in enumerate(obj_ids):
                        s = owner == k
                        if not s.any():
                            continue
                        uv = project((cw @ moved[o]).apply(X[s]), camera.K)
                        val = _bilinear(np.nan_to_num(sdf, nan=0.0), uv)
                        known = np.isfinite(_bilinear(sdf, uv))
                        res.append(np.where(known, val, 0.0))
                return np.concatenate(res) if res else np.zeros(1)

            sol = least_squares(residuals, np.zeros(6 * len(obj_ids)), loss="soft_l1", f_scale=cfg.robust_px,
                                diff_step=1e-4, x_scale=np.tile([0.01, 0.01, 0.01, 1.0, 1.0, 1.0], len(obj_ids)),
                                max_nfev=30)
            step = np.degrees(np.linalg.norm(sol.x.reshape(-1, 6)[:, :3], axis=1))
            if np.any(step > cfg.max_step_deg):
                break  # left the basin: keep the last good poses
            poses = {o: apply(sol.x, o, k) for k, o in enumerate(obj_ids)}
            rms.append(float(np.sqrt(np.mean(sol.fun ** 2))))
            if progress is not None:
                progress()
    if not rms:
        raise InputError("the multi-view silhouette alignment did not converge (parts not separable from the "
                         "board in the images?)")
    return poses, {"silhouette_rms_px": rms, "views": [int(i) for i in pick]}
