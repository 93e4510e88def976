"""Training-free pose refinement: a CAD model aligned to one image (and its depth when present).

``RegionRefiner`` is the refine stage (``Refiner`` protocol): per estimate, a few hypotheses (the estimate and,
optionally, its 180-degree flips about the model axes or starts tilted out of plane) are optimised by Gauss-Newton on

- the region term of "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World" (Stoiber et
  al., IJCV 2022): correspondence lines across the projected contour of a sparse viewpoint model
  (``partpose.render.viewpoints``), colour histograms from the lines, a distribution over the contour position per
  line; coarse to fine (line step 8 -> 1 px);
- the depth term of "Iterative Corresponding Geometry" (Stoiber et al., CVPR 2022) when the observation has
  depth: point-to-plane distances of the visible model points, occluded points left out;
- optionally (``edge_weight`` > 0) an edge term on the same lines (``partpose.estimators.refine.edges``): the strongest
  image gradient along each line that agrees with its normal, RAPID / shape-based-matching style.

Hypotheses of one input estimate share ``extras['group']``; the verifier keeps the best of each group.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from partpose.estimators.base import Observation, PoseEstimates, PoseHypothesis
from partpose.estimators.common.contour import (
    LineConfig,
    depth_system,
    measure_lines,
    projected_contour,
    region_system,
)
from partpose.estimators.refine.edges import EdgeConfig, ImageGradients, edge_system, measure_edges, projected_interior
from partpose.geometry.pose import Pose, half_turns_about
from partpose.geometry.rotations import axis_angle_to_rotmat
from partpose.render.viewpoints import SparseViewpointModel, ViewpointCache, ViewpointConfig


@dataclass(frozen=True)
class RefineConfig:
    """Coarse to fine: ``iterations[k]`` Gauss-Newton steps with line step ``scales_px[k]``. Each step is damped
    Levenberg-Marquardt style (``damping`` x diag(H)) plus small Tikhonov terms ``reg_rot`` (per rad^2),
    ``reg_trans_mm`` (per mm^2, across the viewing ray) and ``reg_ray_mm`` (along it). The depth term's correspondence
    radius shrinks with the scale: ``depth_radius_frac_d[k]`` x the diameter."""

    scales_px: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0)
    iterations: tuple[int, ...] = (4, 4, 4, 10)  # the distance converges slowly: more steps at the finest scale
    lines: LineConfig = field(default_factory=lambda: LineConfig(alpha=0.36))  # SRT3D's amplitude: less confident
    # per-line distributions (0.45: basin 15 deg / 20 mm / 3 % ADD(-S) 0.1 d 0.31 vs 0.37 on 10 LM-O images)
    damping: float | tuple[float, ...] = 0.5  # Levenberg-Marquardt: H + damping diag(H), each direction damped by
    # its own information; a tuple: one value per scale (the last for later scales), as ``reg_rot``
    reg_rot: float | tuple[float, ...] = 1e4  # per rad^2; weaker at the coarse scales drifts more on LM-O
    reg_trans_mm: float = 1.0
    reg_ray_mm: float | None = 0.1  # Tikhonov along the viewing ray (None: reg_trans_mm); weaker: the contour
    # hardly measures the distance, 1 / mm^2 froze it (LM-O, 3 % start: 7 % corrected). LM-O basin ADD(-S) 0.1 d at
    # 5 deg/5 mm/1 % and 15 deg/20 mm/3 %, 10 images: 1.0: 0.79 / 0.19, 0.3: 0.76 / 0.32, 0.1: 0.69 / 0.43
    # (docs/refine.md)
    local_stages: tuple[bool, ...] = ()  # per scale: colour histograms local to each line (``local_window`` lines
    # either side) instead of one global pair. Off by default: a trade, not a gain. LM-O 40 images, ADD(-S) 0.1 d
    # with (False, False, False, True): 5 deg 0.645 -> 0.686, 10 deg 0.505 -> 0.471, 15 deg 0.392 -> 0.382; from the
    # GT itself (20 images) 0.68 -> 0.79; on a clean render the distance is recovered less (docs/refine.md)
    local_window: int = 10
    local_with_depth: bool = False  # local histograms also when the depth term is on (real RGB-D frame, 15 deg /
    # 20 mm / 3 %: 5 of 8 within 0.1 d with them, 6 of 8 without: the depth term fixes the distance already)
    min_var_px2: float = 1.0  # floor of a line's variance: min_var_px2 x (step / 2)^2
    huber_px: float = 1.5  # robust region residual x the scale (occluders, clutter; 4: 0.25 vs 0.31 on 10 images)
    use_depth: bool = True
    depth_sigma_mm: float = 2.0  # weight of the depth term relative to the region term (1 px^2 variance)
    depth_radius_frac_d: tuple[float, ...] = (0.15, 0.08, 0.04, 0.03)
    keep_start: bool = True  # the unrefined pose stays a hypothesis: the verifier can prefer it to a diverged one
    flips: bool = False  # also refine the 180-degree flips about the three model axes
    tilt_starts_deg: tuple[float, ...] = ()  # also refine the start tilted by each angle about the two axes
    # across the viewing ray, both ways (4 more hypotheses per angle; the verifier picks)
    max_step_mm: float = 50.0  # larger steps are clipped (a diverging hypothesis)
    contour_outset_px: float = 0.0  # the model's contour points moved outwards by this many pixels of its
    # renders (0.5: to the silhouette's edge from the centres of its boundary pixels)
    region_weight: float = 1.0  # the region term's weight (0: off, e.g. the edge term alone)
    edge_weight: float | tuple[float, ...] = 0.0  # the edge term's weight (per scale as a tuple) relative to the
    # region term; 0: off (the refiner as before the edge term, bit for bit). ``EDGE_OPTION`` below: measured
    # settings, a trade (LM-O: better from 10-20 deg, worse at 5 deg and from the GT)
    edges: EdgeConfig = field(default_factory=EdgeConfig)
    interior_weight: float | tuple[float, ...] = 0.0  # the interior model edges' term (creases, inner occluding
    # contours, vertex-colour edges of the CAD model matched to image gradients like the silhouette's); 0: off
    interior: EdgeConfig = field(default_factory=lambda: EdgeConfig(search_frac=0.25))
    interior_views: ViewpointConfig = field(default_factory=lambda: ViewpointConfig(n_views=500, n_interior=200))
    # a second, coarser viewpoint model holds the interior edges (their 3D points, except inner occluding
    # contours, do not depend on the view: 500 views suffice, and the 2000-view model stays as it is)
    viewpoints: ViewpointConfig = field(default_factory=ViewpointConfig)


#: The edge term as an option (``RefineConfig(**EDGE_OPTION)``; ``make_pipeline(..., refine=RefineConfig(
#: **EDGE_OPTION))``): edges at every scale, candidates with the part's colours inside and the background's
#: outside, Tukey 4 px x the scale at 8 and 4 px and 2 px x at 2 and 1 px. LM-O, 40 dev images, ADD(-S) 0.1 d at
#: 5 / 10 / 15 / 20 deg: 0.628 / 0.546 / 0.420 / 0.157 (defaults 0.645 / 0.505 / 0.392 / 0.082), from the GT
#: 0.642 (0.696); verifier precision at 0.5: 0.96 (0.87). Not RefineConfig's default: it loses at 5 deg and
#: from the GT (docs/refine.md, "Edge term (session 6)"); the RGB-only refined presets use it (``presets.refined``).
EDGE_OPTION = {"edge_weight": 1.0, "edges": EdgeConfig(min_contrast=0.4, colour=True, tukey_px=(4.0, 4.0, 2.0, 2.0))}
#: The edge term at the 2 and 1 px scales only (Tukey 2 px x the scale): keeps near poses better, converges no
#: further. LM-O 40 images: 0.666 / 0.546 / 0.369 / 0.082; from the GT 0.693 (defaults 0.696).
EDGE_FINE_OPTION = {"edge_weight": (0.0, 0.0, 1.0, 1.0), "edges": EdgeConfig(min_contrast=0.4, colour=True, tukey_px=2.0)}


def per_scale(value, k: int) -> float:
    """``value`` itself, or its ``k``-th entry (the last for later scales) when it is a tuple."""
    return float(value[min(k, len(value) - 1)]) if isinstance(value, tuple) else float(value)


def ray_basis(centre_c: np.ndarray) -> np.ndarray:
    """(3, 3) orthonormal columns: two directions perpendicular to the viewing ray through ``centre_c``, then the
    ray itself."""
    r = centre_c / max(np.linalg.norm(centre_c), 1e-9)
    a = np.array([1.0, 0.0, 0.0]) if abs(r[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(r, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(r, e1), r], axis=1)


def tilted(pose: Pose, centre_obj: np.ndarray, angles_deg) -> list[Pose]:
    """``pose`` rotated about its centre (object frame ``centre_obj``) by each angle about the two camera-frame
    axes across the viewing ray, both ways: the out-of-plane rotations a contour constrains least."""
    c = pose.apply(np.asarray(centre_obj, np.float64)[None])[0]
    B = ray_basis(c)
    out = []
    for a in angles_deg:
        for axis in (B[:, 0], -B[:, 0], B[:, 1], -B[:, 1]):
            dR = axis_angle_to_rotmat(axis * np.radians(a))
            out.append(Pose(dR @ pose.R, dR @ (pose.t - c) + c))
    return out


class RegionRefiner:
    """The refine stage. Viewpoint models are built on first use per object and cached on disk
    (``partpose.render.viewpoints.load_or_build``)."""

    name = "region"

    def __init__(self, config: RefineConfig = RefineConfig(), log=None, views: ViewpointCache | None = None):
        """``views``: a viewpoint-model cache to share with the verifier (default: a new one)."""
        self.config = config
        self.views = views if views is not None else ViewpointCache(config.viewpoints, log=log)
        self._grads: ImageGradients | None = None
        self._interior_views: ViewpointCache | None = None

    def prepare(self, catalog) -> None:
        """The viewpoint model of every part of ``catalog`` loaded (or built in full and cached) now, not in the
        first refinement."""
        if catalog is not None:
            for oid in catalog.obj_ids:
                self.views.get(catalog[int(oid)], full=True)

    def viewpoint_model(self, catalog, obj_id: int) -> SparseViewpointModel:
        return self.views.get(catalog[obj_id])

    # ---- one hypothesis ------------------------------------------------------------------------------------
    def gradients(self, image: np.ndarray) -> ImageGradients:
        """The edge term's image gradients, kept for the last image seen (the same array object: one image's
        estimates come one ``refine`` call at a time in a benchmark loop; an image changed in place is not seen)."""
        if self._grads is None or self._grads.image is not image:
            self._grads = ImageGradients(image, self.config.edges)
        return self._grads

    def interior_model(self, catalog, obj_id: int) -> SparseViewpointModel:
        """The viewpoint model with interior edges (``RefineConfig.interior_views``), built on first use."""
        if self._interior_views is None:
            self._interior_views = ViewpointCache(self.config.interior_views, log=self.views.log)
        return self._interior_views.get(catalog[obj_id])

    def uses_interior(self) -> bool:
        e = self.config.interior_weight
        return any(x > 0 for x in (e if isinstance(e, tuple) else (e,)))

    def uses_edges(self) -> bool:
        return any(x > 0 for e in (self.config.edge_weight, self.config.interior_weight)
                   for x in (e if isinstance(e, tuple) else (e,)))

    def refine_pose(self, observation: Observation, vm: SparseViewpointModel, pose: Pose,
                    trace: list | None = None, gradients: ImageGradients | None = None,
                    vm_interior: SparseViewpointModel | None = None) -> tuple[Pose, dict]:
        """Gauss-Newton from ``pose``; -> refined pose and details (``iterations``, ``lines``, ``edges``,
        ``depth_inliers``, ``reason`` when it had to stop). ``trace``: a list that gets ``(scale, pose)`` after
        every step; ``gradients``: the image's, shared between hypotheses (default: computed here when needed);
        ``vm_interior``: the model with interior edges (``interior_model``), needed when ``interior_weight`` > 0."""
        c = self.config
        image = observation.image
        if image is not None and gradients is None and self.uses_edges():
            gradients = ImageGradients(image, c.edges)
        depth = observation.depth if (c.use_depth and observation.has_depth) else None
        K = observation.camera.K
        h, w = observation.camera.height, observation.camera.width
        info: dict = {"iterations": 0}
        # one pixel of the viewpoint model's renders, in mm near the part's centre (the part spans 80 % of them)
        outset_mm = c.contour_outset_px * vm.diameter_mm / (0.8 * c.viewpoints.image_px)
        for k, (scale, iters) in enumerate(zip(c.scales_px, c.iterations)):
            for _ in range(iters):
                if pose.t[2] <= 0:
                    info["reason"] = "behind the camera"
                    return pose, info
                centre_c = pose.apply(vm.centre[None].astype(np.float64))[0]
                H = np.zeros((6, 6))
                b = np.zeros(6)
                n_lines = n_edges = 0
                if image is not None:
                    X, uv, n2, fg_len, bg_len, _ = projected_contour(vm, pose, K, outset_mm)
                    inimg = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (X[:, 2] > 0)
                    if inimg.sum() >= 10:
                        meas = None
                        if c.region_weight > 0:
                            local = (c.local_stages[k] if k < len(c.local_stages) else False) and (
                                depth is None or c.local_with_depth)
                            lc = replace(c.lines, local_window=c.local_window) if local else c.lines
                            meas = measure_lines(image, uv[inimg], n2[inimg], scale, lc, fg_len_px=fg_len[inimg],
                                                 bg_len_px=bg_len[inimg])
                            Hr, br, n_lines = region_system(X[inimg], n2[inimg], meas, centre_c, K[0, 0], K[1, 1],
                                                            scale, min_var_px2=c.min_var_px2,
                                                            huber_px=c.huber_px * scale)
                            if c.region_weight != 1.0:
                                Hr, br = Hr * c.region_weight, br * c.region_weight
                            H += Hr
                            b += br
                        we = per_scale(c.edge_weight, k)
                        if we > 0:
                            He, be, n_edges = self._edge_block(gradients, k, scale, X[inimg], uv[inimg], n2[inimg],
                                                               fg_len[inimg], bg_len[inimg], meas, centre_c, K, we)
                            H += He
                            b += be
                    wi = per_scale(c.interior_weight, k)
                    if wi > 0 and vm_interior is not None:
                        Xi, uvi, n2i = projected_interior(vm_interior, pose, K)
                        ini = (uvi[:, 0] >= 0) & (uvi[:, 0] < w) & (uvi[:, 1] >= 0) & (uvi[:, 1] < h) & (Xi[:, 2] > 0)
                        em = measure_edges(gradients.at(scale), uvi[ini], n2i[ini], scale, c.lines.half_steps,
                                           c.interior)
                        Hi, bi, n_int = edge_system(Xi[ini], n2i[ini], em, centre_c, K[0, 0], K[1, 1],
                                                    tukey_px=per_scale(c.interior.tukey_px, k) * max(1.0, scale),
                                                    weight=wi)
                        H += Hi
                        b += bi
                        n_edges += n_int
                        info["interior"] = n_int
                n_depth = 0
                if depth is not None:
                    v = vm.closest_view(pose)
                    Xs = pose.apply(vm.surface_pts[v].astype(np.float64))
                    ns = vm.surface_normals[v].astype(np.float64) @ pose.R.T
                    radius = c.depth_radius_frac_d[min(k, len(c.depth_radius_frac_d) - 1)] * vm.diameter_mm
                    Hd, bd, n_depth, frac = depth_system(Xs, ns, depth, K, centre_c, radius, c.depth_sigma_mm)
                    H += Hd
                    b += bd
                    info["depth_inliers"] = frac
                if n_lines == 0 and n_edges == 0 and n_depth == 0:
                    info["reason"] = "no contour or depth measurement (the projection misses the image)"
                    return pose, info
                # damp in a ray-aligned translation basis: the weak direction (along the viewing ray) is then one
                # coordinate, not a mix of x, y, z that diagonal damping would freeze
                T = np.eye(6)
                T[3:, 3:] = ray_basis(centre_c)
                H, b = T.T @ H @ T, T.T @ b
                H += np.diag(np.diag(H)) * per_scale(c.damping, k)
                H[:3, :3] += np.eye(3) * per_scale(c.reg_rot, k)
                H[3:, 3:] += np.diag([c.reg_trans_mm, c.reg_trans_mm,
                                      c.reg_trans_mm if c.reg_ray_mm is None else c.reg_ray_mm])
                try:
                    delta = T @ np.linalg.solve(H, b)
                except np.linalg.LinAlgError:
                    info["reason"] = "singular system"
                    return pose, info
                step = np.linalg.norm(delta[3:])
                if step > c.max_step_mm:
                    delta *= c.max_step_mm / step
                dR = axis_angle_to_rotmat(delta[:3])
                pose = Pose(dR @ pose.R, dR @ (pose.t - centre_c) + centre_c + delta[3:])
                info["iterations"] += 1
                info["lines"] = n_lines
                if n_edges:
                    info["edges"] = n_edges
                if trace is not None:
                    trace.append((scale, pose))
        return pose, info

    def _edge_block(self, gradients, k, scale, X, uv, n2, fg_len, bg_len, meas, centre_c, K, weight):
        """The edge term's Gauss-Newton blocks on the lines in the image (``meas``: the region term's
        measurements of the same lines, the search's centre with ``edges.anchor="region"``)."""
        ec = self.config.edges
        anchor = None
        if ec.anchor == "region" and meas is not None:
            anchor = np.where(meas.valid & np.isfinite(meas.var_px2), meas.mean_px, np.nan)
        em = measure_edges(gradients.at(scale), uv, n2, scale, self.config.lines.half_steps, ec, fg_len_px=fg_len,
                           bg_len_px=bg_len, anchor_px=anchor, region_pf=None if meas is None else meas.pf,
                           region_step_px=scale)
        return edge_system(X, n2, em, centre_c, K[0, 0], K[1, 1],
                           tukey_px=per_scale(ec.tukey_px, k) * max(1.0, scale), weight=weight)

    # ---- the stage ----------------------------------------------------------------------------------------
    def refine(self, observation: Observation, catalog, estimates: PoseEstimates) -> PoseEstimates:
        t0 = time.perf_counter()
        if not observation.has_rgb and not (self.config.use_depth and observation.has_depth):
            from partpose.errors import InputError

            raise InputError("the region refiner needs an RGB image or depth")
        out = PoseEstimates(timings=dict(estimates.timings))
        out.dropped = list(estimates.dropped)
        grads = self.gradients(observation.image) if (observation.has_rgb and self.uses_edges()) else None
        for g, (oid, pose, score, ex) in enumerate(estimates):
            if oid not in catalog:
                out.dropped.append(PoseHypothesis(oid, pose, score, self.name, {**ex, "reason": "not in the catalog"}))
                continue
            vm = self.viewpoint_model(catalog, oid)
            vmi = self.interior_model(catalog, oid) if self.uses_interior() else None
            starts = [("refined", pose)]
            if self.config.flips:
                starts += [(f"flip{i}", p) for i, p in enumerate(half_turns_about(pose, vm.centre))]
            if self.config.tilt_starts_deg:
                starts += [(f"tilt{i}", p) for i, p in enumerate(tilted(pose, vm.centre, self.config.tilt_starts_deg))]
            if self.config.keep_start:
                out.append(oid, pose, score, {**ex, "group": int(ex.get("group", g)), "coarse_score": float(score),
                                              "hypothesis": "start"})
            for tag, p0 in starts:
                p, info = self.refine_pose(observation, vm, p0, gradients=grads, vm_interior=vmi)
                extras = {**ex, "group": int(ex.get("group", g)), "coarse_score": float(score),
                          "hypothesis": tag, "refine": info}
                if "reason" in info and info["iterations"] == 0:
                    out.dropped.append(PoseHypothesis(oid, p, 0.0, self.name, {**extras, "reason": info["reason"]}))
                    continue
                out.append(oid, p, score, extras)
        out.timings["refine"] = out.timings.get("refine", 0.0) + time.perf_counter() - t0
        return out
