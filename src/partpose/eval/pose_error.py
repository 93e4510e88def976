"""Pose error functions with bop_toolkit's names, arguments and semantics (``bop_toolkit_lib/pose_error.py``).

Conventions as in bop_toolkit: ``R_*`` (3, 3), ``t_*`` (3,) or (3, 1) in mm, ``pts`` (N, 3) model points in mm
(bop_toolkit uses the vertices of ``models_eval``), ``K`` (3, 3), ``syms`` a list of symmetry transforms, each a
``Pose`` (``partpose.geometry.symmetry.symmetry_transforms``) or a dict with ``"R"`` and ``"t"``.
Everything is vectorised with numpy over the points (and over the symmetries for mssd / mspd).

Also here: the keypoint error sigma of seed 000 (Eq. 9): mean over images of the mean 2D keypoint distance.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

# ---------------------------------------------------------------------------------------------------------------
# helpers


def _R(R) -> np.ndarray:
    return np.asarray(R, dtype=np.float64).reshape(3, 3)


def _t(t) -> np.ndarray:
    return np.asarray(t, dtype=np.float64).reshape(3)


def transform_pts_Rt(pts, R, t) -> np.ndarray:
    """(N, 3) -> R @ p + t for every point (bop_toolkit ``misc.transform_pts_Rt``)."""
    return np.asarray(pts, dtype=np.float64) @ _R(R).T + _t(t)


def project_pts(pts, K, R, t) -> np.ndarray:
    """Object points (N, 3) -> pixels (N, 2) (bop_toolkit ``misc.project_pts``; no distortion)."""
    K = np.asarray(K, dtype=np.float64)
    p = transform_pts_Rt(pts, R, t) @ K.T
    return p[..., :2] / p[..., 2:3]


def _sym_Rt(syms) -> tuple[np.ndarray, np.ndarray]:
    """Symmetry list -> stacked rotations (S, 3, 3) and translations (S, 3)."""
    if syms is None or len(syms) == 0:
        return np.eye(3)[None], np.zeros((1, 3))
    Rs, ts = [], []
    for s in syms:
        if isinstance(s, dict):
            Rs.append(_R(s["R"]))
            ts.append(_t(s["t"]))
        else:  # Pose
            Rs.append(_R(s.R))
            ts.append(_t(s.t))
    return np.stack(Rs), np.stack(ts)


def _gt_sym_poses(R_gt, t_gt, syms) -> tuple[np.ndarray, np.ndarray]:
    """All symmetric GT poses: R_gt @ R_s, R_gt @ t_s + t_gt (as bop_toolkit mssd / mspd)."""
    Rs, ts = _sym_Rt(syms)
    R_gt, t_gt = _R(R_gt), _t(t_gt)
    return R_gt @ Rs, ts @ R_gt.T + t_gt


# Max number of (symmetry x point) pairs handled in one numpy block (keeps memory bounded for continuous syms).
_BLOCK = 2_000_000

# ---------------------------------------------------------------------------------------------------------------
# 3D errors


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """Average Distance of model points (ADD, Hinterstoisser et al. ACCV'12), mm."""
    pts = np.asarray(pts, dtype=np.float64)
    d = pts @ (_R(R_est) - _R(R_gt)).T + (_t(t_est) - _t(t_gt))
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S / ADI: mean distance from each GT-posed point to the nearest estimated-posed point (cKDTree), mm."""
    pts_est = transform_pts_Rt(pts, R_est, t_est)
    pts_gt = transform_pts_Rt(pts, R_gt, t_gt)
    nn_dists, _ = cKDTree(pts_est).query(pts_gt, k=1)
    return float(nn_dists.mean())


def mssd(R_est, t_est, R_gt, t_gt, pts, syms) -> float:
    """Maximum Symmetry-aware Surface Distance (BOP19), mm: min over symmetries of the max point distance."""
    pts = np.asarray(pts, dtype=np.float64)
    pts_est = transform_pts_Rt(pts, R_est, t_est)
    Rg, tg = _gt_sym_poses(R_gt, t_gt, syms)
    best = math.inf
    step = max(1, _BLOCK // max(len(pts), 1))
    for i in range(0, len(Rg), step):
        pg = np.einsum("nj,sij->sni", pts, Rg[i : i + step]) + tg[i : i + step, None, :]
        e = np.sqrt(((pg - pts_est[None]) ** 2).sum(-1)).max(axis=1)
        best = min(best, float(e.min()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) -> float:
    """Maximum Symmetry-aware Projection Distance (BOP19), px: min over symmetries of the max 2D distance."""
    pts = np.asarray(pts, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    proj_est = project_pts(pts, K, R_est, t_est)
    Rg, tg = _gt_sym_poses(R_gt, t_gt, syms)
    best = math.inf
    step = max(1, _BLOCK // max(len(pts), 1))
    for i in range(0, len(Rg), step):
        pc = np.einsum("nj,sij->sni", pts, Rg[i : i + step]) + tg[i : i + step, None, :]
        p = pc @ K.T
        uv = p[..., :2] / p[..., 2:3]
        e = np.sqrt(((uv - proj_est[None]) ** 2).sum(-1)).max(axis=1)
        best = min(best, float(e.min()))
    return best


def re(R_est, R_gt) -> float:
    """Rotational error (deg): angle of R_est R_gt^-1, cosine clipped to [-1, 1]."""
    R_est, R_gt = _R(R_est), _R(R_gt)
    error_cos = float(0.5 * (np.trace(R_est @ np.linalg.inv(R_gt)) - 1.0))
    error_cos = min(1.0, max(-1.0, error_cos))
    return math.degrees(math.acos(error_cos))


def te(t_est, t_gt) -> float:
    """Translational error (mm): ||t_gt - t_est||."""
    return float(np.linalg.norm(_t(t_gt) - _t(t_est)))


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """Mean 2D distance of the projected model points (Brachmann et al. CVPR'16), px."""
    pe = project_pts(pts, K, R_est, t_est)
    pg = project_pts(pts, K, R_gt, t_gt)
    return float(np.linalg.norm(pe - pg, axis=1).mean())


# ---------------------------------------------------------------------------------------------------------------
# VSD


@lru_cache(maxsize=8)
def _dist_factor(K_bytes: bytes, h: int, w: int) -> np.ndarray:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    f = np.sqrt(x * x + y * y + 1.0)
    f.setflags(write=False)
    return f


def depth_im_to_dist_im_fast(depth_im, K) -> np.ndarray:
    """Depth (z) image -> distance-from-optical-centre image (bop_toolkit ``misc.depth_im_to_dist_im_fast``)."""
    depth = np.asarray(depth_im, dtype=np.float64)
    K = np.ascontiguousarray(K, dtype=np.float64).reshape(3, 3)
    return depth * _dist_factor(K.tobytes(), depth.shape[0], depth.shape[1])


def _estimate_visib_mask(d_test, d_model, delta) -> np.ndarray:
    """bop_toolkit ``visibility._estimate_visib_mask``, mode 'bop19' (missing depth counts as visible)."""
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def estimate_visib_mask_gt(d_test, d_gt, delta) -> np.ndarray:
    return _estimate_visib_mask(d_test, d_gt, delta)


def estimate_visib_mask_est(d_test, d_est, visib_gt, delta) -> np.ndarray:
    visib_est = _estimate_visib_mask(d_test, d_est, delta)
    return np.logical_or(visib_est, np.logical_and(visib_gt, d_est > 0))


def vsd_from_depths(depth_est, depth_gt, depth_test, K, delta, taus, normalized_by_diameter, diameter,
                    cost_type="step") -> list[float]:
    """VSD given the rendered depth images (mm, 0 = background) of the model in the estimated and GT poses."""
    dist_test = depth_im_to_dist_im_fast(depth_test, K)
    dist_gt = depth_im_to_dist_im_fast(depth_gt, K)
    dist_est = depth_im_to_dist_im_fast(depth_est, K)

    visib_gt = estimate_visib_mask_gt(dist_test, dist_gt, delta)
    visib_est = estimate_visib_mask_est(dist_test, dist_est, visib_gt, delta)

    visib_inter = np.logical_and(visib_gt, visib_est)
    visib_union = np.logical_or(visib_gt, visib_est)
    visib_union_count = int(visib_union.sum())
    visib_comp_count = visib_union_count - int(visib_inter.sum())

    dists = np.abs(dist_gt[visib_inter] - dist_est[visib_inter])
    if normalized_by_diameter:
        dists = dists / diameter

    if visib_union_count == 0:
        return [1.0] * len(taus)
    errors = []
    for tau in taus:
        if cost_type == "step":
            costs_sum = float(np.count_nonzero(dists >= tau))
        elif cost_type == "tlinear":
            costs_sum = float(np.minimum(dists / tau, 1.0).sum())
        else:
            raise ValueError(f"unknown pixel matching cost {cost_type!r} (use 'step' or 'tlinear')")
        errors.append((costs_sum + visib_comp_count) / float(visib_union_count))
    return errors


#: Pixel conventions of the VSD depth renders. "bop_toolkit": pixel (u, v) samples the image plane at
#: (u + 0.5, v + 0.5), as bop_toolkit's vispy / C++ renderers do (their GL projection puts pixel corners at
#: integers), so VSD matches the official evaluation; "geometric": pixel (u, v) samples (u, v), the OpenCV / BOP
#: pixel-centre convention that partpose's renderer uses everywhere else. docs/eval.md gives the measured difference.
PIXEL_CONVENTIONS = ("bop_toolkit", "geometric")


def vsd_camera(K, width: int, height: int, pixel_convention: str = "bop_toolkit"):
    """The ``Camera`` VSD renders with: ``K`` itself ("geometric") or with the principal point moved by -0.5 px
    ("bop_toolkit": then the renderer's pixel (u, v), centred at integers, sees the ray through (u + 0.5, v + 0.5)
    of ``K``). Only the renders move; the depth-to-distance conversion keeps ``K`` as bop_toolkit does."""
    from partpose.geometry.camera import Camera

    K = np.array(K, dtype=np.float64).reshape(3, 3)
    if pixel_convention == "bop_toolkit":
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
    elif pixel_convention != "geometric":
        raise ValueError(f"unknown VSD pixel convention {pixel_convention!r} (use one of {PIXEL_CONVENTIONS})")
    return Camera(K, int(width), int(height))


def _render_depth(renderer, obj_id, R, t, K, h, w, pixel_convention="bop_toolkit") -> np.ndarray:
    """(h, w) float32 depth (mm, 0 = background) of ``obj_id`` at ``R``, ``t`` in the given pixel convention."""
    from partpose.geometry.pose import Pose

    cam = vsd_camera(K, w, h, pixel_convention)
    return np.asarray(renderer.render_depth([(obj_id, Pose(_R(R), _t(t)))], cam), dtype=np.float32)


def sphere_projections_overlap(radius, t1, t2) -> bool:
    """bop_toolkit ``misc.overlapping_sphere_projections``: do the (approximate) image discs of spheres of
    ``radius`` (mm) centred at ``t1`` and ``t2`` (camera frame, mm) overlap? Its eval_calc_errors sets every VSD
    error to 1 without rendering when they do not."""
    t1, t2 = _t(t1), _t(t2)
    if t1[2] == 0 or t2[2] == 0:
        return False
    return bool(np.linalg.norm(t1[:2] / t1[2] - t2[:2] / t2[2]) < radius * (1.0 / t1[2] + 1.0 / t2[2]))


def box_corners(vertices) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box of ``vertices`` (N, 3), object frame."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def render_box(corners, R, t, K, width: int, height: int, margin: int = 2):
    """Pixel box ``(u0, v0, u1, v1)`` (end exclusive, inside the image) holding every pixel the object can cover
    in either pixel convention: the projected ``corners`` (``box_corners``) widened by ``margin`` px. The whole
    image when a corner is not in front of the camera; None when the box misses the image."""
    pc = transform_pts_Rt(corners, R, t)
    if np.any(pc[:, 2] <= 1e-6):
        return 0, 0, int(width), int(height)
    uv = pc @ np.asarray(K, dtype=np.float64).T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - margin
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + margin + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, int(width)), min(v1, int(height))
    return (int(u0), int(v0), int(u1), int(v1)) if u1 > u0 and v1 > v0 else None


def render_depth_box(renderer, obj_id, R, t, K, box, pixel_convention="bop_toolkit"):
    """Depth (mm) of the pixels of ``box`` (``render_box``) only: the camera's principal point moves by the box
    origin, so pixel (u, v) of the result is pixel (u0 + u, v0 + v) of the full render. ``box`` None -> None."""
    if box is None:
        return None
    u0, v0, u1, v1 = box
    K = np.array(K, dtype=np.float64).reshape(3, 3)
    K[0, 2] -= u0
    K[1, 2] -= v0
    return _render_depth(renderer, obj_id, R, t, K, v1 - v0, u1 - u0, pixel_convention)


def vsd_from_boxes(est, gt, depth_test, K, delta, taus, normalized_by_diameter, diameter, cost_type="step"):
    """``vsd_from_depths`` on the union of two boxes: ``est`` and ``gt`` are ``(box, depth)`` from
    ``render_box`` / ``render_depth_box`` (box None: nothing visible). Outside both boxes both renders are empty and
    no pixel can count, so this equals the full-image result; disjoint boxes give 1 (no intersection)."""
    (be, de), (bg, dg) = est, gt
    if be is None or bg is None or be[0] >= bg[2] or bg[0] >= be[2] or be[1] >= bg[3] or bg[1] >= be[3]:
        return [1.0] * len(taus)  # intersection empty: (0 + |union|) / |union|, or 1 for an empty union
    u0, v0, u1, v1 = min(be[0], bg[0]), min(be[1], bg[1]), max(be[2], bg[2]), max(be[3], bg[3])
    out = []
    for (a0, b0, a1, b1), d in ((be, de), (bg, dg)):
        full = np.zeros((v1 - v0, u1 - u0), np.float32)
        full[b0 - v0 : b1 - v0, a0 - u0 : a1 - u0] = d
        out.append(full)
    Kc = np.array(K, dtype=np.float64).reshape(3, 3)
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    return vsd_from_depths(out[0], out[1], np.asarray(depth_test)[v0:v1, u0:u1], Kc, delta, taus,
                           normalized_by_diameter, diameter, cost_type)


def vsd(R_est, t_est, R_gt, t_gt, depth_test, K, delta, taus, normalized_by_diameter, diameter, renderer, obj_id,
        cost_type="step", pixel_convention="bop_toolkit") -> list[float]:
    """Visible Surface Discrepancy (Hodan, Michel et al. ECCV'18), one error per tau in ``taus``.

    ``renderer`` follows the partpose API: ``renderer.render_depth([(obj_id, cam_from_obj)], camera)`` -> (H, W)
    float32 depth in mm (the model must have been added with ``renderer.add_model``). ``depth_test`` in mm.
    ``delta`` (mm) is the visibility tolerance; with ``normalized_by_diameter`` the taus are fractions of the
    diameter. Visibility masks follow bop_toolkit's 'bop19' mode. ``pixel_convention`` (``PIXEL_CONVENTIONS``)
    says where the depth renders sample each pixel; the default reproduces bop_toolkit's renders.
    """
    depth_test = np.asarray(depth_test)
    h, w = depth_test.shape
    depth_est = _render_depth(renderer, obj_id, R_est, t_est, K, h, w, pixel_convention)
    depth_gt = _render_depth(renderer, obj_id, R_gt, t_gt, K, h, w, pixel_convention)
    return vsd_from_depths(depth_est, depth_gt, depth_test, K, delta, taus, normalized_by_diameter, diameter,
                           cost_type)


# ---------------------------------------------------------------------------------------------------------------
# keypoints (seed 000, Eq. 9)


def keypoint_error_2d(kpts_est_2d, kpts_gt_2d) -> float:
    """Mean 2D distance (px) between predicted and true keypoints of one image: the inner term of Eq. 9."""
    a = np.asarray(kpts_est_2d, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(kpts_gt_2d, dtype=np.float64).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"keypoint arrays differ in shape: {a.shape} vs {b.shape}")
    return float(np.linalg.norm(a - b, axis=1).mean())


def keypoint_sigma(kpts_est_2d_per_image, kpts_gt_2d_per_image) -> float:
    """Seed 000 Eq. 9: sigma = mean over the m test images of the mean keypoint distance (px) in each image."""
    errs = [keypoint_error_2d(a, b) for a, b in zip(kpts_est_2d_per_image, kpts_gt_2d_per_image, strict=True)]
    if not errs:
        raise ValueError("keypoint_sigma needs at least one image")
    return float(np.mean(errs))


def kpt_proj(R_est, t_est, R_gt, t_gt, K, kpts) -> float:
    """Eq. 9's per-image term for keypoints given in 3D (object frame, mm) projected with both poses."""
    return keypoint_error_2d(project_pts(kpts, K, R_est, t_est), project_pts(kpts, K, R_gt, t_gt))
