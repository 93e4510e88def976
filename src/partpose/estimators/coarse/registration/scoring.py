"""Hypothesis scoring: how well the CAD model rendered at a pose explains the observed depth (and colour).

``DepthScorer``: ``fit`` = inliers / (inliers + free-space violations [+ unexplained mask pixels]), ``coverage`` =
inliers / rendered pixels, ``score = fit ** fit_power * coverage * (1 - outline continuation)`` -- the
render-and-compare verification of "CAD-guided 6D pose estimation with deep learning in digital twin for
industrial collaborative robot manipulation" made explicit (free space seen behind a model is hard evidence).
``ColourScorer``: CAD vertex colours against the observed RGB chromaticity. ``masked_confidence``: the score
reported in masked mode. All mm, camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.estimators.coarse.registration.views import normal_map
from partpose.geometry.camera import Camera, project
from partpose.geometry.pose import Pose
from partpose.render.raycast import RaycastRenderer


@dataclass(frozen=True)
class DepthScoreConfig:
    """Rendered-vs-observed depth agreement."""

    tau_mm: float = 10.0  # |observed - rendered| below this is an inlier (mm)
    tau_frac_d: float = 0.05  # ... or below this fraction of the diameter, whichever is larger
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

    def tau(self, diameter: float) -> float:
        """The inlier tolerance (mm) for a model of ``diameter`` mm."""
        return max(self.tau_mm, self.tau_frac_d * diameter)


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
        tau = self.config.tau(diameter)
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


class ColourScorer:
    """Fraction of the CAD model's visible, depth-confirmed surface samples whose colour (chromaticity r, g over
    r + g + b, brightness > 40; a sample carries its face's mean vertex colour) matches the observed RGB within
    ``tol`` (L1); None without RGB or model colours, or with fewer than 20 comparable samples."""

    def __init__(self, renderer: RaycastRenderer, config: DepthScoreConfig = DepthScoreConfig(), tol: float = 0.08,
                 n_points: int = 2000):
        self.renderer = renderer
        self.config = config
        self.tol = tol
        self.n_points = n_points
        self._samples: dict = {}

    def samples(self, model, key=None):
        """The ``n_points`` coloured surface samples of ``model`` ((n, 3) mm, (n, 3) RGB; ``sample_surface_colors``),
        kept by ``key`` (default: its obj_id); None without vertex colours."""
        key = int(model.obj_id) if key is None else key
        if key not in self._samples:
            self._samples[key] = model.sample_surface_colors(self.n_points, seed=1)
        return self._samples[key]

    def score(self, key, model, pose: Pose, image: np.ndarray | None, depth: np.ndarray, camera: Camera) -> float | None:
        """``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) mm of the same frame; ``model`` an ObjectModel."""
        if image is None or model.colors is None:
            return None
        st = self.config.stride
        rd, roi = self.renderer.render_depth_roi(key, pose, camera, stride=st)
        if rd is None:
            return None
        V, C = self.samples(model, key)
        pc = pose.apply(V)
        ok = pc[:, 2] > 1e-3
        uv = project(np.where(ok[:, None], pc, (0.0, 0.0, 1.0)), camera.K)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok &= (u >= 0) & (v >= 0) & (u < camera.width) & (v < camera.height)
        u0, v0, w, h = roi
        iu, iv = np.clip((u - u0) // st, 0, rd.shape[1] - 1), np.clip((v - v0) // st, 0, rd.shape[0] - 1)
        z_obs = depth[np.clip(v, 0, camera.height - 1), np.clip(u, 0, camera.width - 1)]
        ok &= ((rd[iv, iu] > 0) & (pc[:, 2] < rd[iv, iu] + 0.02 * model.diameter)
               & (np.abs(z_obs - pc[:, 2]) < self.config.tau(model.diameter)))
        if ok.sum() < 20:
            return None
        Ob = image[v[ok], u[ok]].astype(np.float64)
        Cm = C[ok]
        bright = (Ob.sum(1) > 40) & (Cm.sum(1) > 40)
        if bright.sum() < 20:
            return None
        co = Ob[bright, :2] / Ob[bright].sum(1, keepdims=True)
        cm = Cm[bright, :2] / Cm[bright].sum(1, keepdims=True)
        return float(np.mean(np.abs(co - cm).sum(1) < self.tol))


def masked_confidence(ds: DepthScore, fit_power: float = 2.0) -> float:
    """The score reported in masked mode: ``fit ** fit_power`` x the coverage of the rendered pixels that are not
    hidden behind a nearer observed surface (at least 30 % of them count), so that a correct pose of an occluded
    part is not reported as poor while free-space violations and unexplained mask pixels (``fit``) are punished.
    Selection among hypotheses still uses ``ds.score``; measured on the synthetic benchmark in docs/registration.md."""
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


def score_extras(ds: DepthScore | None) -> dict:
    """The per-estimate extras of a DepthScore: ``fit``, ``coverage`` and, when known, ``colour``,
    ``continuation``, ``support`` and ``occluded`` (fraction of rendered pixels behind a nearer observed surface)."""
    if ds is None:
        return dict(fit=0.0, coverage=0.0)
    ex = dict(fit=float(ds.fit), coverage=float(ds.coverage))
    if ds.colour is not None:
        ex["colour"] = float(ds.colour)
    if ds.continuation:
        ex["continuation"] = float(ds.continuation)
    if ds.support is not None:
        ex["support"] = float(ds.support)
    if ds.n_rendered:
        ex["occluded"] = ds.n_occluded / ds.n_rendered
    return ex
