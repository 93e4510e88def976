"""Depth-based estimator (seed 004): CAD model -> point cloud registration from RGB-D or stereo depth.

Pipeline per object (all mm, camera frame):

1. **Instances**: masks with scores (from a network or a user mask image), de-duplicated with Shape-NMS
   (mask-IoU NMS, seed 004 Sec. 3.1) -- or, without masks, the *mask-free* mode: the dominant (table) plane is
   removed and the CAD model is searched in overlapping crops of the remaining scene cloud.
2. **View selection** (seed 004 Algorithm 1): the CAD model is rendered from a view sphere (x in-plane
   rotations); views and the observed crop are described by a classical descriptor (surface normals of the
   depth crop, 24x24 -- a network encoder can replace ``NormalMapDescriptor``), cosine similarity votes for
   initial rotations.
3. **Registration** (Open3D): voxel downsampling, FPFH, RANSAC on feature matches (``FpfhRansac``), point-to-
   plane ICP against the model points visible from the hypothesis (``Icp``).
4. **Scoring**: every refined hypothesis is rendered; the score is the agreement of rendered and observed depth
   (``DepthScorer``): ``fit`` = inliers / (inliers + free-space violations), ``coverage`` = inliers / rendered
   pixels, ``score = fit * coverage``. Hypotheses that are equal up to an object symmetry are merged (pose NMS
   with the ADD-S distance). A poor fit keeps its low score -- nothing is promoted to "good".

Strategies are small objects with frozen dataclass configs (Open3D style): ``FpfhRansac(cfg).run(src, tgt)``,
``Icp(cfg).run(src, tgt, init)`` return ``RegistrationResult``. The estimator is
``RegistrationEstimator(catalog, config).estimate(frame, obj_ids=..., masks=...) -> PoseEstimates``.

Results are the shared ``partpose.estimators.base.PoseEstimates`` (poses, obj_ids, scores in [0, 1], extras with
``fit``, ``coverage``, ``time``, ``source`` per estimate); ``estimate`` takes a ``DepthFrame`` or a
``base.Observation`` with depth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from partpose.errors import InputError
from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.depth import CloudConfig, DepthFrame, check_mask, depth_to_cloud
from partpose.estimators.registration_ppf import PpfConfig, PpfModel, cluster_poses
from partpose.estimators.registration_render import RaycastRenderer
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import look_at_rotmat


# =============================================================================================== results
@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of one registration strategy: ``target_from_source`` and Open3D-style quality figures."""

    transformation: Pose  # target_from_source (here: cam_from_obj)
    fitness: float = 0.0  # fraction of source points with a target point within the max distance
    inlier_rmse: float = float("inf")  # RMS distance (mm) of those inlier pairs
    n_correspondences: int = 0  # inlier correspondences (RANSAC) / pairs (ICP)


# =============================================================================================== point sets
@dataclass(frozen=True)
class FeatureConfig:
    """Voxel downsampling + normals + FPFH (radii as multiples of the voxel)."""

    voxel_mm: float = 5.0  # voxel size (mm)
    normal_radius_factor: float = 2.5  # normal neighbourhood radius = factor * voxel
    fpfh_radius_factor: float = 5.0  # FPFH radius = factor * voxel
    fpfh_max_nn: int = 100  # FPFH neighbours


@dataclass
class PointSet:
    """Downsampled Open3D cloud with normals and (optionally) FPFH features."""

    pcd: object
    fpfh: object | None = None

    @property
    def points(self) -> np.ndarray:
        return np.asarray(self.pcd.points)

    def __len__(self):
        return len(self.pcd.points)


def make_point_set(points, normals=None, config: FeatureConfig = FeatureConfig(), fpfh: bool = True,
                   camera_normals: bool = True) -> PointSet:
    """(N, 3) mm (and normals) -> voxel-downsampled PointSet with normals and FPFH."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    pcd = pcd.voxel_down_sample(config.voxel_mm)
    if normals is None:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(config.voxel_mm * config.normal_radius_factor, 30))
        if camera_normals:
            pcd.orient_normals_towards_camera_location(np.zeros(3))
    else:
        pcd.normalize_normals()
    f = None
    if fpfh and len(pcd.points) > 0:
        f = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(config.voxel_mm * config.fpfh_radius_factor, config.fpfh_max_nn))
    return PointSet(pcd, f)


def subset(ps: PointSet, idx) -> PointSet:
    import open3d as o3d

    idx = np.asarray(idx, dtype=np.int64)
    pcd = ps.pcd.select_by_index(idx.tolist())
    f = None
    if ps.fpfh is not None:
        f = o3d.pipelines.registration.Feature()
        f.data = np.asarray(ps.fpfh.data)[:, idx]
    return PointSet(pcd, f)


def model_surface_points(model, n: int = 20000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform surface samples (n, 3) mm with face normals (n, 3), deterministic."""
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(model.vertices, np.float64), np.asarray(model.faces), process=False)
    pts, fi = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[fi])


# =============================================================================================== strategies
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


# =============================================================================================== scoring
@dataclass(frozen=True)
class DepthScoreConfig:
    """Rendered-vs-observed depth agreement."""

    tau_mm: float = 10.0  # |observed - rendered| below this is an inlier (mm)
    tau_diameter: float = 0.05  # ... or below this fraction of the diameter, whichever is larger
    min_pixels: int = 30  # fewer rendered pixels: score 0
    stride: int = 2  # render every stride-th pixel (speed)
    edge_px: int = 1  # free-space violations are not counted this close to the rendered silhouette (px)
    normal_deg: float = 35.0  # with observed normals: an inlier's rendered and observed normals agree this well
    occlusion_aware: bool = False  # coverage over the rendered pixels not hidden by a nearer observed surface
    # (at least 30 % of them), so that occluded parts are not penalised for what they cannot show
    fit_power: float = 1.0  # score = fit ** fit_power * coverage (* ...): > 1 punishes free-space violations more
    outside_unexplained: bool = False  # coverage x the fraction of the model that projects into the image: what the
    # camera does not see is not confirmed (a pose half off the image border is no better than a half occluded one)
    boundary_px: int = 0  # > 0: ring this wide (strided px) outside the silhouette; the fraction of it where the
    # observed surface continues at the model's depth (no depth edge at the outline) scales the score by (1 - it)


@dataclass(frozen=True)
class DepthScore:
    score: float
    fit: float
    coverage: float
    n_rendered: int
    continuation: float = 0.0  # fraction of the outline ring where the observed surface continues (boundary_px)
    colour: float | None = None  # colour agreement (mask-free with RGB), already multiplied into score
    support: float | None = None  # support plausibility (mask-free with a table plane), already in score
    n_inliers: int = 0  # rendered pixels (strided) whose observed depth (and normal) agrees
    n_violations: int = 0  # ... where the observed surface lies behind the model (free-space violations)
    n_occluded: int = 0  # ... where the observed surface lies in front of the model (occluders or wrong pose)


class DepthScorer:
    """How well the CAD model rendered at a pose explains the observed depth."""

    def __init__(self, renderer: RaycastRenderer, config: DepthScoreConfig = DepthScoreConfig()):
        self.renderer = renderer
        self.config = config

    def score(self, key, pose: Pose, depth: np.ndarray, camera: Camera, diameter: float, mask=None,
              normals: np.ndarray | None = None, contact=None) -> DepthScore:
        """``normals``: observed normal map (H, W, 3) of ``depth`` (``observed_normals``); when given, an inlier
        pixel also needs the rendered surface normal within ``normal_deg`` of the observed one. ``contact`` = (n, d,
        h): the support plane ``n . p + d = 0`` and the part's lowest height ``h`` above it: outline-ring pixels no
        higher than ``h + tau`` are where the part touches its support, not a continuation (``_continuation``)."""
        st = self.config.stride
        rd, roi = self.renderer.render_depth_roi(key, pose, camera, stride=st)
        if rd is None:
            return DepthScore(0.0, 0.0, 0.0, 0)
        u0, v0, w, h = roi
        obs = depth[v0 : v0 + h : st, u0 : u0 + w : st]
        ren = rd > 0
        n = int(ren.sum())
        if n * st * st < self.config.min_pixels:
            return DepthScore(0.0, 0.0, 0.0, n)
        tau = max(self.config.tau_mm, self.config.tau_diameter * diameter)
        valid = ren & (obs > 0)
        diff = obs - rd
        inl = valid & (np.abs(diff) < tau)
        if normals is not None:
            Ks = camera.K.copy()
            Ks[:2] /= st
            nr = normal_map(rd, Ks, u0 / st, v0 / st)
            no = normals[v0 : v0 + h : st, u0 : u0 + w : st]
            dot = np.einsum("ijk,ijk->ij", nr, no)
            defined = (np.abs(nr).sum(-1) > 0) & (np.abs(no).sum(-1) > 0)
            inl &= ~defined | (dot > np.cos(np.radians(self.config.normal_deg)))
        inner = ren
        if self.config.edge_px > 0:  # silhouette pixels mix depths (and RGB-D misregistration): no violations
            import cv2

            k = 2 * self.config.edge_px + 1
            inner = cv2.erode(ren.astype(np.uint8), np.ones((k, k), np.uint8), borderValue=0).astype(bool)
        viol = valid & inner & (diff >= tau)  # we see behind the model: free space where the model should be
        if mask is not None:  # observed pixels of this instance that the model leaves unexplained also count
            m = mask[v0 : v0 + h : st, u0 : u0 + w : st]
            n_mask_out = max(int(mask[::st, ::st].sum()) - int((m & ren).sum()), 0)
        else:
            n_mask_out = 0
        ni, nv = int(inl.sum()), int(viol.sum())
        n_occ = int((valid & (diff <= -tau)).sum())
        fit = ni / max(ni + nv + n_mask_out, 1)
        cov = ni / n
        if self.config.occlusion_aware:
            cov = ni / max(n - n_occ, 0.3 * n)
        if self.config.outside_unexplained:
            cov *= self.renderer.in_image_fraction(key, pose, camera)
        cont = 0.0
        if self.config.boundary_px > 0:
            cont = self._continuation(rd, ren, depth, roi, st, tau, camera, contact)
        return DepthScore(float(fit**self.config.fit_power * cov * (1.0 - cont)), float(fit), float(cov), n, float(cont),
                          n_inliers=ni, n_violations=nv, n_occluded=n_occ)

    def _continuation(self, rd, ren, depth, roi, st, tau, camera=None, contact=None) -> float:
        """Fraction of the ring just outside the rendered silhouette whose observed depth is within ``tau`` of the
        model's depth at the outline: a real part ends at a depth edge (or an occluder), a pose pasted onto a
        larger surface does not."""
        import cv2

        b = self.config.boundary_px
        u0, v0, w, h = roi
        H, W = depth.shape
        # pad so that the ring outside the ROI box is seen too
        ua, va = max(u0 - b * st, 0), max(v0 - b * st, 0)
        ub, vb = min(u0 + w + b * st, W), min(v0 + h + b * st, H)
        obs = depth[va:vb:st, ua:ub:st]
        big = np.zeros(obs.shape, np.float32)
        oy, ox = (v0 - va) // st, (u0 - ua) // st
        hh, ww = min(rd.shape[0], big.shape[0] - oy), min(rd.shape[1], big.shape[1] - ox)
        big[oy : oy + hh, ox : ox + ww] = rd[:hh, :ww]
        k = np.ones((2 * b + 1, 2 * b + 1), np.uint8)
        sil = big > 0
        ring = cv2.dilate(sil.astype(np.uint8), k).astype(bool) & ~sil & (obs > 0)
        if not ring.any():
            return 0.0
        near = cv2.dilate(big, k)  # the (farthest) model depth next to each ring pixel
        cont = ring & (np.abs(obs - near) < tau)
        if contact is not None and cont.any():
            n, d, h_low = contact
            vv, uu = np.nonzero(cont)
            z = obs[vv, uu].astype(np.float64)
            x = (ua + uu * st - camera.cx) * z / camera.fx
            y = (va + vv * st - camera.cy) * z / camera.fy
            height = np.stack([x, y, z], axis=1) @ n + d
            cont[vv[height < h_low + tau], uu[height < h_low + tau]] = False
        return float(cont.sum()) / float(ring.sum())


# =============================================================================================== Shape-NMS
def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.count_nonzero(a & b)
    union = np.count_nonzero(a | b)
    return inter / union if union else 0.0


def shape_nms(masks, scores, iou_threshold: float = 0.5, top_n: int | None = None) -> list[int]:
    """Shape-NMS (seed 004, Eq. 1): greedy NMS on mask IoU. Returns the kept indices, best score first."""
    masks = [np.asarray(m, dtype=bool) for m in masks]
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(masks) != len(scores):
        raise InputError(f"shape_nms: {len(masks)} masks but {len(scores)} scores")
    order = list(np.argsort(-scores, kind="stable"))
    keep: list[int] = []
    for i in order:
        if all(mask_iou(masks[i], masks[j]) <= iou_threshold for j in keep):
            keep.append(int(i))
            if top_n is not None and len(keep) >= top_n:
                break
    return keep


def pose_distance_sym(a: Pose, b: Pose, pts: np.ndarray, syms) -> float:
    """Smallest mean point distance between ``a`` and ``b @ S`` over the object symmetries ``S`` (mm)."""
    pa = a.apply(pts)
    return min(float(np.linalg.norm(pa - (b @ s).apply(pts), axis=1).mean()) for s in syms)


# =============================================================================================== view selection
def view_sphere(n: int) -> np.ndarray:
    """``n`` unit directions on a Fibonacci sphere (object-to-camera directions)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def normal_map(depth: np.ndarray, K: np.ndarray, u0: float = 0.0, v0: float = 0.0) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) from a depth crop whose top-left pixel is (u0, v0); 0 where invalid."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w) + u0, np.arange(h) + v0)
    z = depth.astype(np.float64)
    P = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=-1)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    ok = (z > 0)
    ok[:, 1:-1] &= (z[:, 2:] > 0) & (z[:, :-2] > 0)
    ok[1:-1] &= (z[2:] > 0) & (z[:-2] > 0)
    ok[[0, -1]] = False
    ok[:, [0, -1]] = False
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(ok[..., None] & (nn > 0), n / np.maximum(nn, 1e-12), 0.0)
    n *= np.where(n[..., 2:3] > 0, -1.0, 1.0)  # towards the camera
    return n


class NormalMapDescriptor:
    """Classical view descriptor for Algorithm 1 when no network is trained: the normal map of the depth
    crop, square-resized to ``size`` x ``size`` (3 channels), flattened and L2-normalised."""

    def __init__(self, size: int = 24):
        self.size = size

    def __call__(self, depth_crop: np.ndarray, K: np.ndarray, u0: float, v0: float, mask_crop=None) -> np.ndarray:
        import cv2

        d = depth_crop.astype(np.float32)
        if mask_crop is not None:
            d = np.where(mask_crop, d, 0.0)
        n = normal_map(d, K, u0, v0).astype(np.float32)
        h, w = d.shape
        s = max(h, w)
        pad = np.zeros((s, s, 3), np.float32)
        pad[(s - h) // 2 : (s - h) // 2 + h, (s - w) // 2 : (s - w) // 2 + w] = n
        f = cv2.resize(pad, (self.size, self.size), interpolation=cv2.INTER_AREA).reshape(-1)
        return f / max(float(np.linalg.norm(f)), 1e-9)


@dataclass(frozen=True)
class ViewSelectionConfig:
    """Templates on a view sphere and cosine-similarity voting (seed 004, Algorithm 1)."""

    n_views: int = 100  # viewpoints on the sphere
    n_inplane: int = 8  # in-plane rotations per viewpoint
    template_px: int = 48  # template render size (px); the object spans ~80 % of it
    threshold: float = 0.6  # a template votes for its viewpoint when its similarity exceeds this
    top_k: int = 6  # initial rotations returned


class ViewSelector:
    """Render CAD templates once per model; ``select(...)`` -> initial rotations (cam_from_obj R), best first."""

    def __init__(self, renderer: RaycastRenderer, config: ViewSelectionConfig = ViewSelectionConfig(),
                 descriptor: NormalMapDescriptor | None = None):
        self.renderer = renderer
        self.config = config
        self.descriptor = descriptor or NormalMapDescriptor()
        self._templates: dict = {}

    def templates(self, key, diameter: float):
        if key in self._templates:
            return self._templates[key]
        c = self.config
        px = c.template_px
        dist = 3.0 * diameter
        f = 0.8 * px * dist / diameter
        cam = Camera(np.array([[f, 0, (px - 1) / 2], [0, f, (px - 1) / 2], [0, 0, 1]]), px, px)
        Rs, descs, views = [], [], []
        for vi, d in enumerate(view_sphere(c.n_views)):
            up = (0, 0, 1) if abs(d[2]) < 0.95 else (0, 1, 0)
            R_wc = look_at_rotmat(d * dist, np.zeros(3), up)  # obj_from_cam
            R0 = R_wc.T
            for k in range(c.n_inplane):
                a = 2 * np.pi * k / c.n_inplane
                Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
                R = Rz @ R0
                depth = self.renderer.render_depth(key, Pose(R, [0, 0, dist]), cam)
                descs.append(self.descriptor(depth, cam.K, 0, 0))
                Rs.append(R)
                views.append(vi)
        out = (np.asarray(Rs), np.asarray(descs, np.float32), np.asarray(views))
        self._templates[key] = out
        return out

    def select(self, key, diameter: float, depth: np.ndarray, mask: np.ndarray, camera: Camera,
               ranks: tuple[int, int] | None = None) -> list[np.ndarray]:
        """Initial rotations of the viewpoints ranked ``ranks[0]:ranks[1]`` (default ``0:top_k``)."""
        v, u = np.nonzero(mask & (depth > 0))
        if len(v) == 0:
            return []
        u0, v0, u1, v1 = u.min(), v.min(), u.max() + 1, v.max() + 1
        # square crop around the mask centre so that the scale matches the templates' framing
        z = float(np.median(depth[v, u]))
        side = int(np.ceil(diameter / 0.8 * camera.fx / z * 0.8 / 0.8))
        cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
        a0, b0 = int(round(cu - side / 2)), int(round(cv - side / 2))
        crop = np.zeros((side, side), np.float32)
        mc = np.zeros((side, side), bool)
        ya, yb = max(b0, 0), min(b0 + side, depth.shape[0])
        xa, xb = max(a0, 0), min(a0 + side, depth.shape[1])
        crop[ya - b0 : yb - b0, xa - a0 : xb - a0] = depth[ya:yb, xa:xb]
        mc[ya - b0 : yb - b0, xa - a0 : xb - a0] = mask[ya:yb, xa:xb]
        q = self.descriptor(crop, camera.K, a0, b0, mc)
        Rs, descs, views = self.templates(key, diameter)
        sim = descs @ q
        # voting (Algorithm 1): each template above threshold votes for its viewpoint; ties -> best similarity
        votes = np.bincount(views[sim > self.config.threshold], minlength=views.max() + 1)
        best_sim = np.full(views.max() + 1, -1.0)
        np.maximum.at(best_sim, views, sim)
        order = np.lexsort((-best_sim, -votes))
        out = []
        a, b = ranks if ranks is not None else (0, self.config.top_k)
        for vi in order[a:b]:
            j = np.flatnonzero(views == vi)
            out.append(Rs[j[np.argmax(sim[j])]])
        return out


# =============================================================================================== estimator
@dataclass(frozen=True)
class RegistrationConfig:
    """The whole depth-based estimator."""

    voxel_diameter: float = 0.04  # voxel = this fraction of the model diameter ...
    voxel_min_mm: float = 2.5  # ... clamped to [min, max] mm
    voxel_max_mm: float = 8.0
    model_points: int = 20000  # surface samples of the CAD model before downsampling
    ransac: FpfhRansacConfig = FpfhRansacConfig(max_iterations=10000)  # global registration per mask/crop
    ransac_restarts: int = 1  # RANSAC runs (different seeds) per mask
    icp: IcpConfig = IcpConfig()  # refinement
    score: DepthScoreConfig = DepthScoreConfig()  # hypothesis scoring
    views: ViewSelectionConfig = ViewSelectionConfig()  # Algorithm 1 (masked mode)
    use_view_selection: bool = True  # add view-selection hypotheses in masked mode
    nms_iou: float = 0.5  # Shape-NMS threshold on mask IoU
    # mask-free mode
    plane_distance_mm: float = 8.0  # RANSAC plane inlier distance for the table
    plane_min_fraction: float = 0.2  # remove the plane only when it holds this fraction of points
    colour_tol: float = 0.08  # chromaticity distance (L1 of r, g) for a colour match
    use_colour: bool = True  # mask-free: multiply the score by the colour agreement when RGB and model colours exist
    maskfree_boundary_px: int = 2  # mask-free: outline-continuation ring (DepthScoreConfig.boundary_px)
    maskfree_occlusion_aware: bool = False  # mask-free: DepthScoreConfig.occlusion_aware
    maskfree_fit_power: float = 2.0  # mask-free: DepthScoreConfig.fit_power
    maskfree_outside_unexplained: bool = True  # mask-free: DepthScoreConfig.outside_unexplained
    maskfree_contact: bool = True  # mask-free: outline pixels at the part's base level (it touches the table
    # there) do not count as outline continuation
    maskfree_icp_occlusion: bool = True  # mask-free ICP leaves out model points hidden behind observed occluders
    support_sink: float = 0.15  # mask-free support plausibility: lowest model point at most this x d below ...
    support_float: float = 0.15  # ... and this x d above the table plane (0: not checked; stacked parts: 0)
    support_floor: float = 0.1  # ... the factor never drops below this (a wrong plane does not zero every score)
    plane_height: float = 1.2  # mask-free: search points up to this x the largest diameter above the plane ...
    plane_margin_mm: float = 30.0  # ... and over the plane's footprint (this close to a plane point)
    ppf: PpfConfig = PpfConfig(dist_step=0.07, model_voxel=0.07)  # point-pair-feature voting (mask-free)
    scene_normal_radius_mm: float = 10.0  # mask-free: scene normals for PPF from this neighbourhood
    ppf_refs: int = 1500  # scene reference points (random subset) voted with per object
    ppf_seed: int = 0  # seed of that random subset (with the obj_id)
    ppf_clusters: int = 16  # heaviest pose clusters refined by ICP and scored (mask-free) ...
    ppf_prescore: int = 64  # ... plus, among this many heaviest, the ``ppf_prescore_top`` best by the (pre-ICP)
    ppf_prescore_top: int = 8  # score that are not already among them (thin / occluded parts get few votes)
    ppf_symmetric: bool = True  # pose clustering merges symmetric equivalents (models_info symmetries)
    top_hypotheses: int = 12  # (kept for configs) refined hypotheses at most
    refine_rounds: int = 2  # ICP rounds, each re-rendering the visible model points
    cloud: CloudConfig = CloudConfig()  # depth back-projection
    render_max_faces: int | None = 6000  # CAD meshes decimated to this for scoring renders (None: exact)
    refine_top: int = 3  # hypotheses (after a pre-score) refined by ICP in masked mode
    masked_icp_occlusion: bool = True  # masked ICP leaves out model points hidden behind observed occluders
    masked_fit_power: float = 2.0  # masked mode reports fit ** this x occlusion-aware coverage (masked_confidence)
    retry_fit: float = 0.95  # masked mode: a best fit below this (or a score below retry_score) is "poor" ...
    retry_score: float = 0.0
    retry_views: int = 14  # ... and triggers stage 2: the next view-selection ranks and 180-degree flips of the
    retry_refine: int = 5  # best pose, the best this many refined; still poor -> stage 3:
    retry_ransac: int = 2  # this many more RANSAC seeds
    retry_ransac_iterations: int = 100000  # of this many iterations each; not for a target of fewer than
    retry_ransac_min_points: int = 100  # this many voxels (tiny / hopeless instances: 1 of 5 right on the synthetic
    # benchmark, and that one from a stage-2 flip)
    retry_icp: IcpConfig = IcpConfig(distances_factor=(6.0, 2.5, 1.0), iterations=(20, 20, 20))  # wider basin


class RegistrationEstimator:
    """CAD-model-to-depth registration (seed 004). One instance per catalog; caches models and templates."""

    def __init__(self, catalog, config: RegistrationConfig = RegistrationConfig()):
        self.catalog = catalog
        self.config = config
        self.renderer = RaycastRenderer(max_faces=config.render_max_faces)
        self.scorer = DepthScorer(self.renderer, config.score)
        self.maskfree_scorer = DepthScorer(self.renderer, replace(config.score, boundary_px=config.maskfree_boundary_px,
                                                                  occlusion_aware=config.maskfree_occlusion_aware,
                                                                  outside_unexplained=config.maskfree_outside_unexplained,
                                                                  fit_power=config.maskfree_fit_power))
        self.views = ViewSelector(self.renderer, config.views)
        self._models: dict = {}
        self._ppf: dict = {}
        self._colour_pts: dict = {}

    # ---- per-model data ----------------------------------------------------------------------------------
    def voxel(self, diameter: float) -> float:
        c = self.config
        return float(np.clip(c.voxel_diameter * diameter, c.voxel_min_mm, c.voxel_max_mm))

    def _model(self, obj_id: int):
        if obj_id not in self._models:
            m = self.catalog[obj_id]
            self.renderer.add_model(m, obj_id)
            vox = self.voxel(m.diameter)
            pts, nrm = model_surface_points(m, self.config.model_points)
            ps = make_point_set(pts, nrm, FeatureConfig(vox))
            eval_pts = pts[:: max(1, len(pts) // 1000)]
            self._models[obj_id] = (m, vox, ps, eval_pts)
        return self._models[obj_id]

    def visible_model_points(self, obj_id: int, pose: Pose, camera: Camera, voxel: float,
                             depth: np.ndarray | None = None) -> PointSet | None:
        """The model points (object frame, with normals) seen from the camera at ``pose``: front-facing and not
        self-occluded in the rendered depth -- the rendered-view cloud of seed 004, Algorithm 1. With the observed
        ``depth``, points hidden behind a nearer observed surface (an occluder, by more than the scoring
        tolerance) are left out too, so that ICP does not pull the model onto the occluder."""
        import open3d as o3d

        _, _, ps, _ = self._model(obj_id)
        st = 2
        d, roi = self.renderer.render_depth_roi(obj_id, pose, camera, stride=st)
        if d is None or not np.any(d > 0):
            return None
        P = ps.points
        N = np.asarray(ps.pcd.normals)
        pc = pose.apply(P)
        front = np.einsum("ij,ij->i", N @ pose.R.T, pc) < 0
        uv = pc[:, :2] / pc[:, 2:3] * np.array([camera.fx, camera.fy]) + np.array([camera.cx, camera.cy])
        u0, v0, w, h = roi
        iu = np.clip(np.round((uv[:, 0] - u0) / st).astype(int), 0, d.shape[1] - 1)
        iv = np.clip(np.round((uv[:, 1] - v0) / st).astype(int), 0, d.shape[0] - 1)
        rd = d[iv, iu]
        vis = front & (rd > 0) & (pc[:, 2] <= rd + max(2 * voxel, 0.02 * self.catalog[obj_id].diameter))
        if depth is not None:
            tau = max(self.config.score.tau_mm, self.config.score.tau_diameter * self.catalog[obj_id].diameter)
            u = np.clip(np.round(uv[:, 0]).astype(int), 0, camera.width - 1)
            v = np.clip(np.round(uv[:, 1]).astype(int), 0, camera.height - 1)
            zo = depth[v, u]
            occ = vis & (zo > 0) & (zo < pc[:, 2] - tau)
            if np.count_nonzero(vis & ~occ) >= max(6, 0.2 * np.count_nonzero(vis)):
                vis &= ~occ
        idx = np.flatnonzero(vis)
        if len(idx) < 6:
            return None
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[idx]))
        pcd.normals = o3d.utility.Vector3dVector(N[idx])
        return PointSet(pcd)

    # ---- refinement + scoring ---------------------------------------------------------------------------
    def refine(self, obj_id: int, init: Pose, target: PointSet, frame: DepthFrame, voxel: float,
               icp_config: IcpConfig | None = None, occlusion_aware: bool = False) -> Pose:
        """ICP rounds against ``target``, each with the model points visible at the current pose (and, with
        ``occlusion_aware``, not hidden behind the observed depth)."""
        icp = Icp(icp_config or self.config.icp)
        pose = init
        for _ in range(self.config.refine_rounds):
            src = self.visible_model_points(obj_id, pose, frame.camera, voxel,
                                            frame.depth if occlusion_aware else None)
            if src is None or len(src) < 6:
                break
            pose = icp.run(src, target, pose, voxel).transformation
        return pose

    def colour_agreement(self, obj_id: int, pose: Pose, frame: DepthFrame, n_points: int = 2000) -> float | None:
        """Fraction of the CAD model's visible, depth-confirmed vertices whose colour (chromaticity r, g over
        r + g + b, with brightness > 40; surface samples carry their face's mean vertex colour) matches the observed RGB within ``colour_tol``; None without RGB or
        model colours, or with fewer than 20 comparable points."""
        m = self.catalog[obj_id]
        if frame.rgb is None or getattr(m, "colors", None) is None:
            return None
        st = self.config.score.stride
        rd, roi = self.renderer.render_depth_roi(obj_id, pose, frame.camera, stride=st)
        if rd is None:
            return None
        if obj_id not in self._colour_pts:  # surface samples with their face's mean vertex colour
            import trimesh

            mesh = trimesh.Trimesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces), process=False)
            pts, fi = trimesh.sample.sample_surface(mesh, n_points, seed=1)
            cols = np.asarray(m.colors, np.float64)[:, :3][np.asarray(m.faces)[fi]].mean(axis=1)
            self._colour_pts[obj_id] = (np.asarray(pts), cols)
        V, C = self._colour_pts[obj_id]
        pc = pose.apply(V)
        cam = frame.camera
        ok = pc[:, 2] > 1e-3
        uv = pc[:, :2] / np.where(ok, pc[:, 2], 1.0)[:, None] * np.array([cam.fx, cam.fy]) + np.array([cam.cx, cam.cy])
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok &= (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
        u0, v0, w, h = roi
        iu, iv = np.clip((u - u0) // st, 0, rd.shape[1] - 1), np.clip((v - v0) // st, 0, rd.shape[0] - 1)
        tol = max(self.config.score.tau_mm, self.config.score.tau_diameter * m.diameter)
        z_obs = frame.depth[np.clip(v, 0, cam.height - 1), np.clip(u, 0, cam.width - 1)]
        ok &= (rd[iv, iu] > 0) & (pc[:, 2] < rd[iv, iu] + 0.02 * m.diameter) & (np.abs(z_obs - pc[:, 2]) < tol)
        if ok.sum() < 20:
            return None
        Ob = frame.rgb[v[ok], u[ok]].astype(np.float64)
        Cm = C[ok]
        bright = (Ob.sum(1) > 40) & (Cm.sum(1) > 40)
        if bright.sum() < 20:
            return None
        co = Ob[bright, :2] / Ob[bright].sum(1, keepdims=True)
        cm = Cm[bright, :2] / Cm[bright].sum(1, keepdims=True)
        return float(np.mean(np.abs(co - cm).sum(1) < self.config.colour_tol))

    def _score(self, obj_id, pose, frame, diameter, mask=None, normals=None) -> DepthScore:
        return self.scorer.score(obj_id, pose, frame.depth, frame.camera, diameter, mask, normals)

    def _dedupe(self, obj_id, cands):
        """Pose NMS, symmetry-aware: drop hypotheses within 0.05 d (ADD-S-like) of a better one."""
        m, _, _, pts = self._model(obj_id)
        syms = m.symmetries if m.symmetric else [Pose.identity()]
        syms = syms[:: max(1, len(syms) // 36)]
        out = []
        for c in sorted(cands, key=lambda c: -c[1].score):
            if all(pose_distance_sym(c[0], o[0], pts[::4], syms) > 0.05 * m.diameter for o in out):
                out.append(c)
        return out

    # ---- masked mode -------------------------------------------------------------------------------------
    def estimate_masked(self, frame: DepthFrame, obj_id: int, mask: np.ndarray) -> PoseEstimates:
        t0 = time.perf_counter()
        m, vox, model_ps, _ = self._model(obj_id)
        mask = check_mask(mask, frame.depth, name=f"mask of object {obj_id}")
        pcd = depth_to_cloud(frame.depth, frame.camera, mask, replace(self.config.cloud, normal_radius_mm=2.5 * vox),
                             normals=False)
        pts = np.asarray(pcd.points)
        pts = _remove_outliers(pts, m.diameter)
        target = make_point_set(pts, None, FeatureConfig(vox))
        if len(target) < 6:
            raise InputError(f"mask of object {obj_id}: too few depth points ({len(target)}) to register")
        c = self.config
        centre = pts.mean(axis=0)
        inits = self._ransac_inits(model_ps, target, vox, range(c.ransac_restarts))
        if c.use_view_selection:
            inits += self._view_inits(obj_id, m, frame, mask, centre, vox, (0, c.views.top_k))
        cands = self._refine_ranked(obj_id, inits, target, frame, m, vox, mask, c.refine_top)
        best = max(cands, key=lambda q: self._select_key(q))
        stage = 1
        def poor(b):
            return b[1].fit < c.retry_fit or b[1].score < c.retry_score

        if poor(best):
            # poor first fit, stage 2 (cheap): lower-ranked views and 180-degree flips of the best, wider ICP
            stage = 2
            more = [(p, "flip") for p in _flips(best[0], m)]
            if c.use_view_selection:
                more += self._view_inits(obj_id, m, frame, mask, centre, vox, (c.views.top_k, c.views.top_k + c.retry_views))
            cands += self._refine_ranked(obj_id, more, target, frame, m, vox, mask, c.retry_refine, c.retry_icp)
            best = max(cands, key=lambda q: self._select_key(q))
        if poor(best) and c.retry_ransac > 0 and len(target) >= c.retry_ransac_min_points:
            # stage 3 (expensive): more RANSAC seeds with many more iterations
            stage = 3
            seeds = range(c.ransac_restarts, c.ransac_restarts + c.retry_ransac)
            more = self._ransac_inits(model_ps, target, vox, seeds, c.retry_ransac_iterations)
            cands += self._refine_ranked(obj_id, more, target, frame, m, vox, mask, len(more), c.retry_icp)
            best = max(cands, key=lambda q: self._select_key(q))
        out = _one(obj_id, best[0], best[1], time.perf_counter() - t0, best[2])
        out.extras[0]["stage"] = stage
        out.extras[0]["n_target"] = len(target)
        out.extras[0]["select_score"] = out.scores[0]
        out.scores[0] = masked_confidence(best[1], c.masked_fit_power)
        return out

    def _ransac_inits(self, model_ps, target, vox, seeds, iterations: int | None = None) -> list:
        cfg = self.config.ransac
        cfg = cfg if iterations is None else replace(cfg, max_iterations=iterations)
        base = cfg.seed or 0
        return [(FpfhRansac(replace(cfg, seed=base + k)).run(model_ps, target, vox).transformation, "ransac")
                for k in seeds]

    def _view_inits(self, obj_id, m, frame, mask, centre, vox, ranks) -> list:
        """View-selection rotations; translation puts the template's visible-surface centroid on the observed one."""
        out = []
        for R in self.views.select(obj_id, m.diameter, frame.depth, mask, frame.camera, ranks):
            vis = self.visible_model_points(obj_id, Pose(R, centre + np.array([0, 0, 0.3 * m.diameter])),
                                            frame.camera, vox)
            off = R @ vis.points.mean(axis=0) if vis is not None and len(vis) else np.zeros(3)
            out.append((Pose(R, centre - off), "view"))
        return out

    def _refine_ranked(self, obj_id, inits, target, frame, m, vox, mask, top: int, icp: IcpConfig | None = None) -> list:
        """Pre-score ``inits`` by rendered depth, ICP-refine the best ``top``, score them again."""
        pre = sorted(inits, key=lambda q: -self._score(obj_id, q[0], frame, m.diameter, mask).score)
        out = []
        for p, src in pre[:top]:
            p = self.refine(obj_id, p, target, frame, vox, icp, occlusion_aware=self.config.masked_icp_occlusion)
            out.append((p, self._score(obj_id, p, frame, m.diameter, mask), src))
        return out

    @staticmethod
    def _select_key(cand) -> float:
        return cand[1].score

    # ---- mask-free mode ----------------------------------------------------------------------------------
    def scene_points(self, frame: DepthFrame, max_height: float | None = None, out: dict | None = None) -> np.ndarray:
        """Scene cloud (mm) without the dominant plane (the table): points on the camera side of it only and, with
        ``max_height`` (mm), at most that far above it and over the plane's footprint (within ``plane_margin``
        of a plane point) -- parts rest on the table; walls and clutter beyond it are not searched. With ``out`` (a
        dict), ``out["plane"]`` is set to ``(n, d)`` (unit normal towards the camera side, ``n . p + d`` = height
        above the plane, mm) when a plane was found."""
        import open3d as o3d
        from scipy.spatial import cKDTree

        pcd = depth_to_cloud(frame.depth, frame.camera, None, self.config.cloud, normals=False)
        pcd = pcd.voxel_down_sample(2.0)
        pts = np.asarray(pcd.points)
        o3d.utility.random.seed(0)  # deterministic plane
        plane, inl = pcd.segment_plane(self.config.plane_distance_mm, 3, 500)
        if len(inl) >= self.config.plane_min_fraction * len(pts):
            n, d = np.asarray(plane[:3]), float(plane[3])
            if d < 0:  # signed distance positive on the camera side (camera at origin: n.0 + d = d)
                n, d = -n, -d
            s = pts @ n + d
            keep = s > self.config.plane_distance_mm
            if out is not None:
                out["plane"] = (n, d)
            if max_height is not None:
                keep &= s < max_height
                onplane = pts[np.asarray(inl)][:: 4]
                foot = pts[keep] - s[keep, None] * n  # projections onto the plane
                near = cKDTree(onplane).query(foot, distance_upper_bound=self.config.plane_margin_mm)[0]
                sel = np.flatnonzero(keep)
                keep[sel[~np.isfinite(near)]] = False
            pts = pts[keep]
        return pts

    def _ppf_model(self, obj_id: int) -> PpfModel:
        if obj_id not in self._ppf:
            import open3d as o3d

            m = self.catalog[obj_id]
            pts, nrm = model_surface_points(m, self.config.model_points)
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pcd.normals = o3d.utility.Vector3dVector(nrm)
            pcd = pcd.voxel_down_sample(self.config.ppf.model_voxel * m.diameter)
            pcd.normalize_normals()
            self._ppf[obj_id] = PpfModel(np.asarray(pcd.points), np.asarray(pcd.normals), m.diameter, self.config.ppf)
        return self._ppf[obj_id]

    def _scene_cache(self, frame: DepthFrame, scene_pts: np.ndarray, cache: dict, key):
        """Per-frame data shared by the objects: scene cloud with normals, its voxel versions, observed normals."""
        import open3d as o3d

        if "pcd" not in cache:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_pts))
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(self.config.scene_normal_radius_mm, 30))
            pcd.orient_normals_towards_camera_location(np.zeros(3))
            cache["pcd"] = pcd
            cache["normals"] = observed_normals(frame.depth, frame.camera)
        if key not in cache:
            ds = cache["pcd"].voxel_down_sample(key)
            ds.normalize_normals()
            cache[key] = PointSet(ds)
        return cache[key]

    def _maskfree_score(self, obj_id, pose, frame, diameter, normals, plane=None) -> DepthScore:
        """Depth + normal agreement x (1 - outline continuation) x colour agreement (when RGB is given) x support
        plausibility (with the table ``plane``): a pose pasted onto some other surface of the scene scores low."""
        contact = None
        if plane is not None and self.config.maskfree_contact:
            m, _, _, pts = self._model(obj_id)
            contact = (plane[0], plane[1], float((pose.apply(pts) @ plane[0]).min() + plane[1]))
        ds = self.maskfree_scorer.score(obj_id, pose, frame.depth, frame.camera, diameter, None, normals, contact)
        col = self.colour_agreement(obj_id, pose, frame) if self.config.use_colour else None
        if col is not None:
            ds = replace(ds, score=ds.score * col, colour=col)
        if plane is not None:
            sup = self.support_plausibility(obj_id, pose, plane)
            ds = replace(ds, score=ds.score * sup, support=sup)
        return ds

    def support_plausibility(self, obj_id: int, pose: Pose, plane) -> float:
        """1 when the part rests on the table ``plane`` = (n, d): its lowest point within ``support_sink`` x d
        below and ``support_float`` x d above the plane; falls off as exp(-(excess / (0.1 d))^2) beyond, down to
        ``support_floor`` (a part cannot sink into the table; in a table scene it does not float either). A limit
        of 0 is not checked."""
        c = self.config
        m, _, _, pts = self._model(obj_id)
        n, d = plane
        low = float((pose.apply(pts) @ n).min() + d)
        ex = 0.0
        if c.support_sink > 0:
            ex = max(ex, -low - c.support_sink * m.diameter)
        if c.support_float > 0:
            ex = max(ex, low - c.support_float * m.diameter)
        return float(max(np.exp(-((ex / (0.1 * m.diameter)) ** 2)), c.support_floor))

    def maskfree_candidates(self, frame: DepthFrame, obj_id: int, scene_pts: np.ndarray, scene_cache: dict) -> list:
        """PPF voting over the scene (table removed) -> pose clusters -> ICP on the heaviest -> depth + normal
        agreement score. Returns every refined hypothesis as (pose, DepthScore, source), unsorted."""
        c = self.config
        m, vox, _, _ = self._model(obj_id)
        if len(scene_pts) < 10:
            return []
        pm = self._ppf_model(obj_id)
        vs = round(float(c.ppf.model_voxel * m.diameter), 1)
        scene_v = self._scene_cache(frame, scene_pts, scene_cache, vs)
        scene_icp = self._scene_cache(frame, scene_pts, scene_cache, round(vox, 1))
        nrm = scene_cache["normals"]
        plane = scene_cache.get("plane")
        hyps = pm.match(scene_v.points, np.asarray(scene_v.pcd.normals), c.ppf_refs,
                        np.random.default_rng(obj_id + 7919 * c.ppf_seed))
        hyps = [h for h in hyps if h[0].t[2] > c.cloud.min_depth_mm]
        syms = m.symmetries[:: max(1, len(m.symmetries) // 36)] if c.ppf_symmetric and m.symmetric else None
        clusters = cluster_poses(hyps, m.diameter, max_clusters=max(c.ppf_clusters, c.ppf_prescore), symmetries=syms)
        if c.ppf_prescore > c.ppf_clusters and c.ppf_prescore_top > 0:
            # the heaviest by votes plus the best of the next ones by the (pre-ICP) score
            rest = clusters[c.ppf_clusters :]
            pre = [self._maskfree_score(obj_id, q[0], frame, m.diameter, nrm, plane).score for q in rest]
            order = np.argsort(-np.asarray(pre), kind="stable")[: c.ppf_prescore_top]
            clusters = clusters[: c.ppf_clusters] + [rest[k] for k in order]
        else:
            clusters = clusters[: c.ppf_clusters]
        if not clusters:
            return []
        from scipy.spatial import cKDTree

        P = scene_icp.points
        tree = cKDTree(P)
        cands = []
        for p, _w in clusters:
            idx = tree.query_ball_point(p.t, 0.8 * m.diameter)
            if len(idx) < 10:
                continue
            p = self.refine(obj_id, p, subset(scene_icp, idx), frame, vox, occlusion_aware=c.maskfree_icp_occlusion)
            cands.append((p, self._maskfree_score(obj_id, p, frame, m.diameter, nrm, plane), "ppf"))
        if not cands:
            p = clusters[0][0]
            cands.append((p, self._maskfree_score(obj_id, p, frame, m.diameter, nrm, plane), "ppf"))
        return cands

    def estimate_maskfree(self, frame: DepthFrame, obj_id: int, scene_pts: np.ndarray, scene_cache: dict) -> PoseEstimates:
        """``maskfree_candidates``; the best-scoring pose is returned with its score."""
        t0 = time.perf_counter()
        cands = self.maskfree_candidates(frame, obj_id, scene_pts, scene_cache)
        if not cands:
            return _one(obj_id, Pose.identity(), None, time.perf_counter() - t0)
        best = max(cands, key=lambda q: q[1].score)
        return _one(obj_id, best[0], best[1], time.perf_counter() - t0, best[2])

    # ---- entry point -------------------------------------------------------------------------------------
    def estimate(self, frame: DepthFrame | Observation, obj_ids=None, masks=None, mask_obj_ids=None, mask_scores=None) -> PoseEstimates:
        """Estimate poses in one frame.

        With ``masks`` (list of (H, W) bool), ``mask_obj_ids`` (one obj_id per mask) and optional ``mask_scores``:
        Shape-NMS, then one registration per kept mask. Without masks: mask-free search of every object in
        ``obj_ids`` (default: the whole catalog), one instance each.
        """
        t0 = time.perf_counter()
        frame = as_depth_frame(frame)
        out = PoseEstimates()
        if masks is not None and len(masks):
            if mask_obj_ids is None or len(mask_obj_ids) != len(masks):
                raise InputError("each mask needs an obj_id (mask_obj_ids has a different length)")
            scores = np.ones(len(masks)) if mask_scores is None else np.asarray(mask_scores, np.float64)
            masks = [check_mask(mk, frame.depth, name=f"mask {i}") for i, mk in enumerate(masks)]
            keep = []
            for oid in sorted(set(int(o) for o in mask_obj_ids)):  # NMS per object class
                ii = [i for i, o in enumerate(mask_obj_ids) if int(o) == oid]
                keep += [ii[k] for k in shape_nms([masks[i] for i in ii], scores[ii], self.config.nms_iou)]
            for i in sorted(keep):
                _extend(out, self.estimate_masked(frame, int(mask_obj_ids[i]), masks[i]))
        else:
            ids = list(self.catalog.obj_ids) if obj_ids is None else [int(o) for o in obj_ids]
            for oid in ids:
                if oid not in self.catalog:
                    raise InputError(f"unknown obj_id {oid}; the catalog has {self.catalog.obj_ids}")
            cache: dict = {}
            scene = self.scene_points(frame, self.config.plane_height * max(self.catalog[o].diameter for o in ids), cache)
            for oid in ids:
                _extend(out, self.estimate_maskfree(frame, oid, scene, cache))
        out.timings["total"] = time.perf_counter() - t0
        return out


def masked_confidence(ds: DepthScore, fit_power: float = 2.0) -> float:
    """The score reported in masked mode: ``fit ** fit_power`` x the coverage of the rendered pixels that are not
    hidden behind a nearer observed surface (at least 30 % of them count), so that a correct pose of an occluded
    part is not reported as poor while free-space violations and unexplained mask pixels (``fit``) are punished.
    Selection among hypotheses still uses ``ds.score``. Synthetic benchmark: see docs/registration.md."""
    if ds.n_rendered <= 0:
        return 0.0
    cov = ds.n_inliers / max(ds.n_rendered - ds.n_occluded, 0.3 * ds.n_rendered)
    return float(np.clip(ds.fit**fit_power * cov, 0.0, 1.0))


def observed_normals(depth: np.ndarray, camera: Camera, box: int = 5) -> np.ndarray:
    """Camera-frame normals (H, W, 3) of a (noisy) depth image: depth box-filtered over valid pixels (``box`` px)
    first; 0 where undefined."""
    import cv2

    d = depth.astype(np.float32)
    valid = (d > 0).astype(np.float32)
    num = cv2.boxFilter(d * valid, -1, (box, box), normalize=False)
    den = cv2.boxFilter(valid, -1, (box, box), normalize=False)
    sm = np.where((den > 0.5 * box * box) & (d > 0), num / np.maximum(den, 1), 0.0)
    sm = np.where(np.abs(sm - d) < 20.0, sm, 0.0)  # no smoothing across depth jumps
    return normal_map(sm, camera.K).astype(np.float32)


def _flips(pose: Pose, model) -> list[Pose]:
    """``pose`` turned by 180 degrees about each object axis through the model's bounding-box centre (the
    usual wrong ICP basins of elongated or flat parts)."""
    v = np.asarray(model.vertices, np.float64)
    c = (v.min(axis=0) + v.max(axis=0)) / 2
    out = []
    for F in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        R = pose.R @ F
        out.append(Pose(R, pose.t + pose.R @ c - R @ c))
    return out


def as_depth_frame(obs) -> DepthFrame:
    """A ``DepthFrame``, or a ``base.Observation`` with depth (mm) -> validated ``DepthFrame``."""
    if isinstance(obs, DepthFrame):
        return obs
    if isinstance(obs, Observation):
        if obs.depth is None:
            raise InputError("the registration estimator needs depth: the observation has none")
        return DepthFrame(obs.depth, obs.camera, obs.image)
    raise InputError(f"expected a DepthFrame or an Observation with depth, got {type(obs).__name__}")


def _one(obj_id: int, pose: Pose, ds, seconds: float, source: str = "") -> PoseEstimates:
    """One estimate; ``ds`` a DepthScore (or None: score 0)."""
    score, fit, cov = (0.0, 0.0, 0.0) if ds is None else (ds.score, ds.fit, ds.coverage)
    ex = dict(fit=float(fit), coverage=float(cov), time=float(seconds), source=source)
    if ds is not None and ds.colour is not None:
        ex["colour"] = float(ds.colour)
    if ds is not None and ds.continuation:
        ex["continuation"] = float(ds.continuation)
    if ds is not None and ds.support is not None:
        ex["support"] = float(ds.support)
    if ds is not None and ds.n_rendered:
        ex["occluded"] = ds.n_occluded / ds.n_rendered  # rendered pixels with a nearer observed surface
    return PoseEstimates([pose], [int(obj_id)], [float(score)], [ex])


def _extend(out: PoseEstimates, more: PoseEstimates) -> None:
    out.poses += more.poses
    out.obj_ids += more.obj_ids
    out.scores += more.scores
    out.extras += more.extras


def _remove_outliers(pts: np.ndarray, diameter: float) -> np.ndarray:
    """Drop mask points far from the mask's median (bleeding background through the mask edge)."""
    if len(pts) < 10:
        return pts
    med = np.median(pts, axis=0)
    keep = np.linalg.norm(pts - med, axis=1) < 0.75 * diameter
    return pts[keep] if keep.sum() >= 10 else pts




# =============================================================================================== CLI entry points
def predict_dataset(dataset_dir, out_csv, split: str = "test", config: RegistrationConfig = RegistrationConfig(),
                    log=print) -> int:
    """``partpose predict --method registration --dataset DIR --out results.csv``: every target image that has a
    depth file, mask-free (objects from the BOP targets), BOP results CSV written atomically. Returns rows."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import write_results_csv

    ds = BopDataset(dataset_dir, split)
    est = RegistrationEstimator(Catalog.from_dir(ds.models_dir), config)
    by_image: dict = {}
    for t in ds.targets():
        by_image.setdefault((t.scene_id, t.im_id), []).append(t.obj_id)
    rows = []
    for (sid, im), oids in sorted(by_image.items()):
        if not ds.has_depth(sid, im):
            continue
        rgb = ds.rgb(sid, im) if ds.image_path(sid, im, "rgb").exists() else None
        frame = DepthFrame(ds.depth(sid, im), ds.camera(sid, im), rgb)
        res = est.estimate(frame, obj_ids=sorted(set(oids)))
        rows += res.to_results(sid, im, res.timings["total"])
        log(f"scene {sid} image {im}: {len(res)} poses in {res.timings['total']:.1f} s")
    if not rows:
        raise InputError(f"{dataset_dir}: no target image has a depth file")
    write_results_csv(out_csv, rows)
    return len(rows)


def predict_frame(depth_path, camera_path, models_dir, obj_ids=None, rgb_path=None, mask_path=None,
                  depth_scale: float | None = None, config: RegistrationConfig = RegistrationConfig()) -> PoseEstimates:
    """``--image RGB --depth DEPTH --camera CAM.json`` for one frame; ``mask_path`` (optional): a label image
    whose non-zero values are instances (one object id in ``obj_ids`` per label, in sorted label order)."""
    from partpose.data.catalog import Catalog
    from partpose.data.io import read_image

    frame = DepthFrame.from_files(depth_path, camera_path, rgb_path, depth_scale)
    est = RegistrationEstimator(Catalog.from_dir(models_dir), config)
    if mask_path is None:
        return est.estimate(frame, obj_ids=obj_ids)
    lab = read_image(mask_path, "unchanged")
    lab = lab[..., 0] if lab.ndim == 3 else lab
    labels = [v for v in np.unique(lab) if v != 0]
    if not labels:
        raise InputError(f"{mask_path}: mask image is empty")
    if obj_ids is None or len(obj_ids) != len(labels):
        raise InputError(f"{mask_path}: {len(labels)} mask labels need as many obj_ids, got {obj_ids}")
    return est.estimate(frame, masks=[lab == v for v in labels], mask_obj_ids=list(obj_ids))
