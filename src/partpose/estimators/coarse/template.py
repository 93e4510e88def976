"""Training-free coarse pose from RGB: shape-based template search over the refiner's sparse viewpoint model.

For each 2D detection (box), every view of the part's viewpoint model (``render.viewpoints``, ~2000 directions,
contour points + normals) turned by every in-plane angle is fitted to the box (scale from the box size, position
from its centre) and scored by how well the image's gradient orientations agree with its projected contour
normals; the best distinct rotations become pose hypotheses of one group (``extras['group']``) for the refiner and
the verifier to finish. After "Recognition and pose estimation of 3D objects" (Ulrich, Wiedemann & Steger, the
HALCON shape-based matching: a view sphere of contour templates, the similarity ``|n . g| / |g|``) and the fast
similarity of LINE-2D ("Gradient response maps for real-time detection of textureless objects", Hinterstoisser et
al., TPAMI 2012): gradient orientations quantised into ``orientations`` bins, spread over ``spread_px`` and turned
into one response map per template orientation, so that a template's score is a table look-up per point.

Frames: templates are 2D points in mm at the view's centre depth, in a camera looking at the object's centre
along its optical axis; a hypothesis turns that camera onto the ray through the fitted centre pixel
(``cam_from_obj = R_ray Rz(theta) R_view``), the distance from the fitted scale (``f / px_per_mm``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat
from partpose.render.viewpoints import SparseViewpointModel, ViewpointCache, ViewpointConfig


@dataclass(frozen=True)
class TemplateSearchConfig:
    """Search grid and scoring. ``inplane_step_deg``: in-plane angle step; ``n_points``: contour points per template
    in the coarse pass (of the viewpoint model's 200); ``orientations``: gradient-orientation bins over 180 deg;
    ``spread_px``: how far a gradient orientation is spread (LINE-2D's T); ``min_grad``: gradient magnitude (0..255,
    Sobel / 8, the strongest colour channel) that counts as an edge; ``fine_keep``: candidates of the coarse pass
    re-scored with all contour points over ``scales`` x ``shifts_frac`` (of the box size) x ``fine_angles_deg``;
    ``top_k`` hypotheses per detection, at least ``distinct_deg`` apart in rotation."""

    inplane_step_deg: float = 10.0
    n_points: int = 64
    orientations: int = 8
    spread_px: int = 3
    min_grad: float = 12.0
    fine_keep: int = 300
    fine_orientations: int = 16  # the fine pass's maps: finer orientations, less spread (the coarse maps saturate
    fine_spread_px: int = 0  # in clutter: most candidates score near 1 there; LM-O, 18 GT boxes: top-10 within
    # 15 deg 0.56 with 1 px, 0.67 with 0 px)
    blur_px: float = 0.0  # Gaussian sigma of the image before the coarse maps' gradients
    fine_blur_px: float = 0.0  # ... before the fine maps' gradients
    aspect_sigma: float = 0.0  # > 0: scores x exp(-log(template aspect / box aspect)^2 / (2 sigma^2)), the box's
    # second number (its shape) as evidence beside its area; 0: off
    scales: tuple[float, ...] = (0.93, 1.0, 1.07)
    shifts_frac: tuple[float, ...] = (-0.06, 0.0, 0.06)
    fine_angles_deg: tuple[float, ...] = (-4.0, 0.0, 4.0)
    top_k: int = 10
    distinct_deg: float = 20.0
    viewpoints: ViewpointConfig = field(default_factory=ViewpointConfig)

    def __post_init__(self):
        if not (0 < self.inplane_step_deg <= 180):
            raise InputError(f"template search: inplane_step_deg must be in (0, 180], got {self.inplane_step_deg}")
        if self.n_points < 8:
            raise InputError(f"template search: n_points must be >= 8, got {self.n_points}")
        if not (2 <= self.orientations <= 32 and 2 <= self.fine_orientations <= 32):
            raise InputError(f"template search: orientations must be 2..32, got {self.orientations}, "
                             f"{self.fine_orientations}")
        if self.blur_px < 0 or self.fine_blur_px < 0:
            raise InputError(f"template search: blur_px and fine_blur_px must be >= 0, got {self.blur_px}, "
                             f"{self.fine_blur_px}")
        if self.spread_px < 0 or self.fine_spread_px < 0 or self.min_grad < 0:
            raise InputError(f"template search: spread_px, fine_spread_px and min_grad must be >= 0, got "
                             f"{self.spread_px}, {self.fine_spread_px}, {self.min_grad}")
        if self.top_k < 1 or self.fine_keep < 1:
            raise InputError(f"template search: top_k and fine_keep must be >= 1, got {self.top_k}, {self.fine_keep}")
        if not self.scales or any(s <= 0 for s in self.scales):
            raise InputError(f"template search: scales must be positive, got {self.scales}")
        if not self.shifts_frac or not self.fine_angles_deg:
            raise InputError("template search: shifts_frac and fine_angles_deg need at least one value (0 for none)")
        if self.aspect_sigma < 0:
            raise InputError(f"template search: aspect_sigma must be >= 0, got {self.aspect_sigma}")
        if self.distinct_deg < 0:
            raise InputError(f"template search: distinct_deg must be >= 0, got {self.distinct_deg}")


@dataclass(eq=False)
class Templates:
    """One part's templates: per view ``pts_mm`` (V, N, 2) contour points in mm at the centre's depth (camera
    looking at the centre; x right, y down), ``normal_rad`` (V, N) image angle of their outward normals,
    ``cam_from_obj_R`` (V, 3, 3) the view's rotation, ``centre`` (3,) object frame, ``coarse_idx`` the points used in
    the coarse pass."""

    obj_id: int
    pts_mm: np.ndarray
    normal_rad: np.ndarray
    cam_from_obj_R: np.ndarray
    centre: np.ndarray
    coarse_idx: np.ndarray


def make_templates(vm: SparseViewpointModel, n_points: int, distance_frac_d: float) -> Templates:
    """The 2D templates of a viewpoint model whose views were rendered from ``distance_frac_d`` diameters."""
    V, N = vm.contour_pts.shape[:2]
    Rs = np.zeros((V, 3, 3))
    for i, d in enumerate(vm.view_dirs.astype(np.float64)):
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
        Rs[i] = look_at_rotmat(vm.centre + d, vm.centre, up).T  # cam_from_obj rotation, as the views were rendered
    X = np.einsum("vij,vnj->vni", Rs, vm.contour_pts.astype(np.float64) - vm.centre)  # camera frame, centre at 0
    dist = distance_frac_d * vm.diameter_mm  # the renders' camera distance
    z = dist + X[..., 2]
    pts = X[..., :2] * (dist / np.maximum(z, 1e-6))[..., None]  # perspective of the render, in mm at the centre
    n3 = np.einsum("vij,vnj->vni", Rs, vm.contour_normals.astype(np.float64))
    ang = np.arctan2(n3[..., 1], n3[..., 0])
    idx = np.round(np.linspace(0, N, n_points, endpoint=False)).astype(np.int64) % N
    return Templates(int(vm.obj_id), pts.astype(np.float32), ang.astype(np.float32), Rs, np.asarray(vm.centre, float),
                     idx)


def response_maps(image: np.ndarray, orientations: int, spread_px: int, min_grad: float,
                  blur_px: float = 0.0) -> np.ndarray:
    """LINE-2D response maps (orientations, H, W) float32: for a template point of orientation bin ``o`` at pixel
    ``x``, the best ``|cos|`` between ``o`` and any edge orientation within ``spread_px`` of ``x`` (0 where there is
    none). Gradients from the colour channel with the largest magnitude (Hinterstoisser et al.), of the image
    smoothed by a Gaussian of sigma ``blur_px`` (0: none; the coarse level of a pyramid: fewer clutter and noise
    edges, broader true ones)."""
    import cv2

    img = image.astype(np.float32)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    gx = np.stack([cv2.Sobel(img[..., c], cv2.CV_32F, 1, 0, ksize=3) for c in range(3)]) / 8.0
    gy = np.stack([cv2.Sobel(img[..., c], cv2.CV_32F, 0, 1, ksize=3) for c in range(3)]) / 8.0
    mag2 = gx * gx + gy * gy
    best = np.argmax(mag2, axis=0)
    gx = np.take_along_axis(gx, best[None], 0)[0]
    gy = np.take_along_axis(gy, best[None], 0)[0]
    mag = np.sqrt(np.take_along_axis(mag2, best[None], 0)[0])
    ang = np.mod(np.arctan2(gy, gx), np.pi)
    q = np.floor(ang / (np.pi / orientations)).astype(np.int64) % orientations
    strong = mag > min_grad
    kernel = np.ones((2 * spread_px + 1, 2 * spread_px + 1), np.uint8)
    spread = np.stack([cv2.dilate(((q == b) & strong).astype(np.uint8), kernel) for b in range(orientations)])
    centres = (np.arange(orientations) + 0.5) * np.pi / orientations
    cos = np.abs(np.cos(centres[:, None] - centres[None, :]))  # (template bin, edge bin)
    out = np.zeros((orientations,) + q.shape, np.float32)
    for o in range(orientations):
        for b in range(orientations):
            np.maximum(out[o], spread[b] * np.float32(cos[o, b]), out=out[o])
    return out


class PaddedMaps:
    """Response maps (n, H, W) with a zero border of one pixel, flattened: a look-up clipped to the border scores 0,
    so points outside the image need no mask."""

    def __init__(self, maps: np.ndarray):
        self.n, self.h, self.w = maps.shape
        self.flat = np.pad(maps, ((0, 0), (1, 1), (1, 1))).reshape(-1)
        self.W, self.HW = self.w + 2, (self.h + 2) * (self.w + 2)

    def score(self, u: np.ndarray, v: np.ndarray, bins: np.ndarray) -> np.ndarray:
        """Mean response over the last axis at pixels ``u, v`` (float, image coordinates) with orientation bins
        ``bins`` (int)."""
        ui = np.clip(np.floor(u + 1.5), 0, self.w + 1).astype(np.int32)
        vi = np.clip(np.floor(v + 1.5), 0, self.h + 1).astype(np.int32)
        idx = bins.astype(np.int32) * np.int32(self.HW)
        idx += vi * np.int32(self.W)
        idx += ui
        return self.flat[idx].mean(axis=-1, dtype=np.float32)


def _bins(angle_rad: np.ndarray, orientations: int) -> np.ndarray:
    """Orientation bin (int32) of angles (rad) over 180 deg."""
    a = np.floor(angle_rad * np.float32(orientations / np.pi)).astype(np.int32)
    return a % np.int32(orientations)


@dataclass
class Candidates:
    """Scored candidates of one detection, best first: view index, in-plane angle (rad), px per mm at the centre's
    depth, centre pixel (2,), score."""

    view: np.ndarray
    theta: np.ndarray
    px_per_mm: np.ndarray
    centre_px: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.score)


def coarse_pass(maps: PaddedMaps, tpl: Templates, box_xywh, config: TemplateSearchConfig):
    """Every view x in-plane angle fitted to ``box_xywh`` (px: scale from the box area, the template's extent
    centred in the box) and scored with the coarse points. -> ``theta`` (A,) rad, and (A, V) arrays: px per mm,
    centre pixel x, y, score, and the aspect prior (1 with ``aspect_sigma`` 0) the score includes."""
    c = config
    x0, y0, bw, bh = (float(x) for x in box_xywh)
    bw, bh = max(bw, 2.0), max(bh, 2.0)
    bx, by = x0 + bw / 2, y0 + bh / 2
    theta = np.radians(np.arange(0.0, 360.0, c.inplane_step_deg))
    ct, st = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    # the coarse points give the extent too (evenly spaced along the contour: within a fraction of a px of it)
    P = tpl.pts_mm[:, tpl.coarse_idx]  # (V, n, 2)
    qx = P[None, ..., 0] * ct[:, None, None] - P[None, ..., 1] * st[:, None, None]  # (A, V, n)
    qy = P[None, ..., 0] * st[:, None, None] + P[None, ..., 1] * ct[:, None, None]
    xmin, xmax, ymin, ymax = qx.min(-1), qx.max(-1), qy.min(-1), qy.max(-1)  # (A, V)
    s = np.sqrt(bw * bh / np.maximum((xmax - xmin) * (ymax - ymin), 1e-6))
    cx = bx - s * (xmin + xmax) / 2
    cy = by - s * (ymin + ymax) / 2
    b = _bins(tpl.normal_rad[None, :, tpl.coarse_idx] + theta[:, None, None].astype(np.float32), c.orientations)
    qx *= s[..., None]
    qx += cx[..., None]
    qy *= s[..., None]
    qy += cy[..., None]
    prior = np.ones_like(s, dtype=np.float32)
    if c.aspect_sigma > 0:
        la = np.log(np.maximum(xmax - xmin, 1e-6) / np.maximum(ymax - ymin, 1e-6) / (bw / bh))
        prior = np.exp(-la * la / (2 * c.aspect_sigma**2)).astype(np.float32)
    score = maps.score(qx, qy, b) * prior
    return theta, s, cx, cy, score, prior


def search_box(maps: PaddedMaps, fine_maps: PaddedMaps, tpl: Templates, box_xywh,
               config: TemplateSearchConfig) -> Candidates:
    """:func:`coarse_pass` on ``maps``, then its best ``fine_keep`` re-scored on ``fine_maps`` with all points over
    the scale / shift / angle variants. -> the fine candidates, best first (one per coarse candidate: its best
    variant)."""
    c = config
    x0, y0, bw, bh = (float(x) for x in box_xywh)
    bw, bh = max(bw, 2.0), max(bh, 2.0)
    bx, by = x0 + bw / 2, y0 + bh / 2
    theta, s, cx, cy, score, prior = coarse_pass(maps, tpl, box_xywh, config)
    order = np.argsort(-score, axis=None)[: c.fine_keep]
    ai, vi = np.unravel_index(order, score.shape)
    # fine pass: all points, variants of scale, shift and angle around each kept candidate
    var = np.array([(ds, sx, sy, da) for ds in c.scales for sx in c.shifts_frac for sy in c.shifts_frac
                    for da in c.fine_angles_deg], np.float32)  # (K, 4)
    th = (theta[ai][:, None] + np.radians(var[None, :, 3])).astype(np.float32)  # (M, K)
    P2 = tpl.pts_mm[vi]  # (M, N, 2)
    cth, sth = np.cos(th)[..., None], np.sin(th)[..., None]
    fx = P2[:, None, :, 0] * cth - P2[:, None, :, 1] * sth  # (M, K, N)
    fy = P2[:, None, :, 0] * sth + P2[:, None, :, 1] * cth
    s0 = s[ai, vi][:, None] * var[None, :, 0]
    # the centre moves with the scale about the box centre (the box stays put), then shifts by a fraction of the box
    ccx = bx + (cx[ai, vi] - bx)[:, None] * var[None, :, 0] + var[None, :, 1] * bw
    ccy = by + (cy[ai, vi] - by)[:, None] * var[None, :, 0] + var[None, :, 2] * bh
    fb = _bins(tpl.normal_rad[vi][:, None, :] + th[..., None], c.fine_orientations)
    fs = fine_maps.score(ccx[..., None] + s0[..., None] * fx, ccy[..., None] + s0[..., None] * fy, fb)  # (M, K)
    fs *= prior[ai, vi][:, None]
    k = np.argmax(fs, axis=1)
    m = np.arange(len(k))
    best = np.argsort(-fs[m, k], kind="stable")
    m, k = m[best], k[best]
    return Candidates(vi[m], th[m, k], s0[m, k], np.stack([ccx[m, k], ccy[m, k]], axis=1), fs[m, k])


def ray_rotation(ray: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking the optical axis (0, 0, 1) onto the direction ``ray``."""
    r = ray / np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], r)
    s, c = np.linalg.norm(axis), r[2]
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * Kx + (1 - c) * Kx @ Kx


def candidate_pose(tpl: Templates, cands: Candidates, i: int, K: np.ndarray) -> Pose:
    """``cam_from_obj`` (mm) of candidate ``i``: the view turned in-plane, then onto the ray through its centre
    pixel, at the range ``f / px_per_mm``."""
    th = float(cands.theta[i])
    Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1.0]])
    u, v = cands.centre_px[i]
    ray = np.linalg.solve(K, np.array([u, v, 1.0]))
    f = 0.5 * (K[0, 0] + K[1, 1])
    rng = f / float(cands.px_per_mm[i])
    R = ray_rotation(ray) @ Rz @ tpl.cam_from_obj_R[int(cands.view[i])]
    c_cam = rng * ray / np.linalg.norm(ray)
    return Pose(R, c_cam - R @ tpl.centre)


def pose_score(maps: PaddedMaps, vm: SparseViewpointModel, cam_from_obj: Pose, K: np.ndarray,
               orientations: int) -> float:
    """The template score of a full pose: its contour (the viewpoint model's closest view, projected) looked up in
    ``maps`` (``orientations`` bins)."""
    from partpose.estimators.common.contour import projected_contour

    X, uv, n2, *_ = projected_contour(vm, cam_from_obj, K)
    b = _bins(np.arctan2(n2[:, 1], n2[:, 0]).astype(np.float32), orientations)
    return float(maps.score(uv[:, 0], uv[:, 1], b)) if np.all(X[:, 2] > 0) else 0.0


def distinct(rotations: np.ndarray, min_deg: float, k: int) -> list[int]:
    """Greedy: indices of up to ``k`` of ``rotations`` (M, 3, 3, best first) at least ``min_deg`` from all kept."""
    keep: list[int] = []
    cos_min = np.cos(np.radians(min_deg))
    for i in range(len(rotations)):
        if keep:
            tr = np.einsum("kij,ij->k", rotations[keep], rotations[i])
            if np.any((tr - 1) / 2 > cos_min):
                continue
        keep.append(i)
        if len(keep) == k:
            break
    return keep


class TemplateSearch:
    """The coarse stage (``base.PoseEstimator``): detections in, ``top_k`` pose hypotheses per detection out, one
    ``extras['group']`` per detection (the verifier keeps the best of each group). Needs detections (a pipeline
    detector or ``detections=``); without them it returns nothing."""

    name = "template"

    def __init__(self, config: TemplateSearchConfig = TemplateSearchConfig(), log=None,
                 views: ViewpointCache | None = None):
        self.config = config
        self.views = views if views is not None else ViewpointCache(config.viewpoints, log=log)
        self._templates: dict = {}

    def templates(self, model) -> Templates:
        key = (int(model.obj_id), id(model))
        if key not in self._templates:
            self._templates[key] = make_templates(self.views.get(model), self.config.n_points,
                                                   self.config.viewpoints.distance_frac_d)
        return self._templates[key]

    def maps(self, image: np.ndarray) -> tuple[PaddedMaps, PaddedMaps]:
        """The coarse and the fine response maps of one image."""
        c = self.config
        return (PaddedMaps(response_maps(image, c.orientations, c.spread_px, c.min_grad, c.blur_px)),
                PaddedMaps(response_maps(image, c.fine_orientations, c.fine_spread_px, c.min_grad, c.fine_blur_px)))

    def hypotheses(self, maps: tuple[PaddedMaps, PaddedMaps], tpl: Templates, box_xywh,
                   K: np.ndarray) -> tuple[list[Pose], list[float]]:
        """The ``top_k`` distinct poses of one box and their template scores; ``maps`` from :meth:`maps`."""
        cands = search_box(maps[0], maps[1], tpl, box_xywh, self.config)
        n = min(len(cands), 20 * self.config.top_k)
        poses = [candidate_pose(tpl, cands, i, K) for i in range(n)]
        keep = distinct(np.stack([p.R for p in poses]), self.config.distinct_deg, self.config.top_k) if poses else []
        return [poses[i] for i in keep], [float(cands.score[i]) for i in keep]

    def estimate(self, observation: Observation, catalog, detections: list[Detection2D] | None = None) -> PoseEstimates:
        t0 = time.perf_counter()
        image = observation.require_rgb("the template search")
        if catalog is None:
            raise InputError("the template search needs a catalog: its templates come from the parts' CAD models")
        out = PoseEstimates()
        dets = [d for d in (detections or []) if d.obj_id in catalog]
        if not dets:
            out.timings["search"] = time.perf_counter() - t0
            return out
        maps = self.maps(image)
        for g, det in enumerate(dets):
            tpl = self.templates(catalog[det.obj_id])
            poses, scores = self.hypotheses(maps, tpl, det.box_xywh, observation.camera.K)
            for rank, (pose, sc) in enumerate(zip(poses, scores)):
                out.append(det.obj_id, pose, sc, {"source": self.name, "group": g, "rank": rank,
                                                  "template_score": sc, "box_xywh": list(det.box_xywh),
                                                  "det_score": det.score})
        out.timings["search"] = time.perf_counter() - t0
        return out
