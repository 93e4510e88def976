"""Pose verification: a calibrated confidence in [0, 1] for each pose, from the image (and depth), and the poses
that cannot be right refused with a reason.

Terms (``extras['verify']``), all from the pose's projected contour (a sparse viewpoint model,
``partpose.render.viewpoints``) and visible surface points:

- ``contour``: fraction of correspondence lines whose most likely contour (region posteriors from colour
  histograms, as in "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World", Stoiber et al.,
  IJCV 2022) lies within 1.5 px of the projected contour with a confident distribution;
- ``separation``: mean foreground posterior inside minus outside the contour (how well colour separates the part
  from its surroundings at this pose);
- ``edge``: oriented-gradient agreement along the contour, the similarity measure of shape-based matching
  ("Recognition and pose estimation of 3D objects", Ulrich, Wiedemann & Steger, the HALCON method): mean
  ``|n . g| / |g|`` of image gradients above a threshold within 2 px of the contour;
- ``colour`` (models with vertex colours): fraction of the visible model points whose image chromaticity is within
  ``colour_tol`` (L1 of r, g) of the model's own colour there -- the one term that tells this part from another
  part or the background that the contour happens to fit;
- ``shading``: R^2 of a Lambertian fit of the image intensities at the visible points under one unknown light
  (``estimators/verify/shading.py``; "Lambertian reflectance and linear subspaces", Basri & Jacobs): the one term that
  tells a part from its contour-alike twin seen from the other side; used by the confidence where the calibration
  has it (an older calibration without it: the terms without it, as before);
- ``depth_fit``, ``depth_close``, ``depth_violation`` (with depth): visible model points whose observed depth
  agrees within ``depth_tau_frac_d`` / ``depth_close_frac_d`` x the diameter, and those with the observed surface
  behind the model (free space).

With depth the terms are occlusion-aware (``occlusion_aware``): contour lines and surface points behind a nearer
observed surface are left out of every term's denominator and ``visible`` (the unhidden fraction of the measured
visible points) is reported -- a part half hidden behind another is judged on what the camera sees of it (the
egg box of the real LM-O frame, 50 % visible: 0.26 -> 0.98). And poses explain away (``explain_away``,
``explained.py``): taken by confidence, a pose loses the fraction of its depth-agreeing points that lie in pixels a
more confident pose covers (a mostly hidden ape put on the egg box's surface there: 0.66 -> 0.34).

The confidence is a logistic model of these terms fitted on synthetic renders (``benchmarks/calibrate_verifier.py``
writes ``assets/verifier.json``); ``threshold`` is the default below which nothing counts as confident. Poses behind
or too near/far from the camera (``min_depth_mm`` .. ``max_depth_mm``), or whose contour misses the image, are
dropped (``PoseEstimates.dropped``, ``extras['reason']``), and so are poses, with depth, whose visible points
mostly disagree with the measured depth (``min_depth_fit``). Hypotheses of one ``extras['group']`` (the refiner's
multi-hypothesis) are reduced to the best one (by confidence + ``pick_shading_weight`` x the ``shading`` term),
whose confidence is then lowered by the confidence of the group's best *distinct* hypothesis (``rival_frac_d``,
``rival_rule``, ``rivals.py``): a pose with an equally plausible rival is not confident. With ``flip_rivals`` the
best pose's half-turns about the model axes (its near-symmetric flips, verified unrefined) are rivals too.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.estimators.base import Observation, PoseEstimates, PoseHypothesis
from partpose.estimators.common.contour import LineConfig, measure_lines, pixels_of, projected_contour
from partpose.estimators.verify.explained import explain_away
from partpose.estimators.verify.rivals import best_distinct, half_turn_rivals, rivalled
from partpose.estimators.verify.shading import blurred_grey, shading_fit
from partpose.render.viewpoints import ViewpointCache, ViewpointConfig

#: The shipped calibration (fitted on renders of the LM-O CAD models; see the file's "command").
DEFAULT_CALIBRATION = Path(__file__).resolve().parents[2] / "assets" / "verifier.json"
RGB_TERMS = ("contour", "separation", "edge")
COLOUR_TERMS = ("colour",)
DEPTH_TERMS = ("depth_fit", "depth_close", "depth_violation")
SHADING_TERMS = ("shading",)
TERM_ORDER = RGB_TERMS + SHADING_TERMS + COLOUR_TERMS + DEPTH_TERMS


@dataclass(frozen=True)
class VerifyConfig:
    min_depth_mm: float = 100.0  # working range of the camera: closer or farther poses are refused
    max_depth_mm: float = 3000.0
    min_in_image: float = 0.3  # fraction of the contour that must project inside the image
    line_step_px: float = 1.0
    contour_tol_px: float = 1.5
    contour_max_sd_px: float = 2.0
    edge_min_grad: float = 12.0  # gradient magnitude (0..255 grey, Sobel / 8) that counts as an edge
    edge_search_px: int = 2
    depth_tau_frac_d: float = 0.05
    depth_close_frac_d: float = 0.015  # the tight agreement that tells a right pose from a nearly right one
    min_depth_fit: float = 0.2  # with depth: a pose whose measured visible points agree less than this is refused
    min_depth_measured: float = 0.1  # ... when at least this fraction of its visible points has a measurement
    colour_tol: float = 0.08
    colour_min_sum: float = 60.0  # pixels darker than this (R + G + B) have no usable chromaticity
    calibration: Path | None = None  # None: the shipped assets/verifier.json
    threshold: float | None = None  # None: the calibration's threshold
    keep_best_per_group: bool = True
    # a group's best pose is only as confident as it is unrivalled: conf x (1 - conf of the best hypothesis of the
    # group that is a different pose, symmetry-aware max surface distance > rival_frac_d x the diameter). Two
    # distinct poses that both look right (contour-alike twins: the part seen from the other side) cannot both be
    # right; None switches it off
    rival_frac_d: float | None = 0.3
    rival_rule: str = "product"  # how a rival lowers the best: "product" p (1 - r) or "exclusive" p (1 - r) /
    # (1 - p r), P(right) given that both cannot be right (``rivals.py``; the RGB-D preset's)
    flip_rivals: bool = False  # the best pose's 3 half-turns about the model axes through its centre, verified
    # unrefined, join its rivals (never picked): a near-symmetric flip that fits as well lowers the confidence.
    # The RGB-D preset's (with "exclusive"): 20 synthetic RGB-D scenes, confident-wrong 10 -> 8 (docs/registration.md).
    # Only for poses confident without them (rivals can only lower a confidence)
    flip_same_add_s_frac_d: float = 0.1  # a symmetric part's half-turn within this ADD-S x d is the same answer
    # within a group the pose kept is the one with the highest conf + pick_shading_weight x shading R^2
    # (``estimators/verify/shading.py``): contour terms cannot tell a part from its contour-alike twin, its shading can
    # (LM-O dev, GT boxes, template hypotheses: picked within 0.1 d 0.18 -> 0.26, docs/refine.md); 0 switches it off.
    # The confidence reported stays the calibrated one
    pick_shading_weight: float = 0.25
    shading_blur_px: float = 1.0
    # with depth: contour lines and surface points hidden behind a nearer observed surface (observed depth more than
    # depth_tau_frac_d x d in front of the model) are left out of every term's denominator -- an occluded part is
    # judged on what the camera sees of it; ``visible`` (the unhidden fraction) joins the terms
    occlusion_aware: bool = True
    occlusion_probe_px: float = 3.0  # a contour line is hidden when the depth this far inside its point is nearer
    # with depth: poses in order of confidence claim the pixels of their visible surface; a later pose loses the
    # fraction of its depth-agreeing points already claimed by a confident one (``explained.py``)
    explain_away: bool = True
    viewpoints: ViewpointConfig = field(default_factory=ViewpointConfig)


def load_calibration(path: Path | None = None) -> dict:
    """``{"rgb": {"w": [...], "b": x}, "rgbd": {...}, "threshold": x}`` (logistic weights per term)."""
    p = Path(path) if path is not None else DEFAULT_CALIBRATION
    if not p.exists():
        from partpose.errors import InputError

        raise InputError(f"{p}: verifier calibration missing (run benchmarks/calibrate_verifier.py)")
    return json.loads(p.read_text())


def observation_kind(terms: dict) -> str:
    """``rgb``, ``rgbd`` or ``depth``: which terms a pose was verified with."""
    has_d = any(k in terms for k in DEPTH_TERMS)
    has_rgb = any(k in terms for k in RGB_TERMS)
    return "rgbd" if (has_d and has_rgb) else ("depth" if has_d else "rgb")


def term_names(terms: dict) -> tuple[str, ...]:
    """The terms present, in the calibration's order (``"+".join`` of them keys a calibrated model)."""
    return tuple(k for k in TERM_ORDER if k in terms)


def edge_agreement(gray_grad: tuple[np.ndarray, np.ndarray], uv: np.ndarray, n2: np.ndarray, min_grad: float,
                   search_px: int) -> float:
    """Mean over contour points of the best ``|n . g| / |g|`` (gradients above ``min_grad``, else 0) within
    ``search_px`` along the normal; ``gray_grad`` the (gx, gy) Sobel images."""
    gx, gy = gray_grad
    h, w = gx.shape
    best = np.zeros(len(uv))
    for s in range(-search_px, search_px + 1):
        p = np.round(uv + s * n2).astype(np.int64)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        px, py = np.clip(p[:, 0], 0, w - 1), np.clip(p[:, 1], 0, h - 1)
        ex, ey = gx[py, px], gy[py, px]
        mag = np.hypot(ex, ey)
        score = np.where(ok & (mag > min_grad), np.abs(ex * n2[:, 0] + ey * n2[:, 1]) / np.maximum(mag, 1e-9), 0.0)
        best = np.maximum(best, score)
    return float(best.mean()) if len(best) else 0.0


class PoseVerifier:
    """The verify stage (``Verifier`` protocol)."""

    name = "verify"

    def __init__(self, config: VerifyConfig = VerifyConfig(), log=None, calibration: dict | None = None,
                 views: ViewpointCache | None = None):
        """``calibration``: the logistic models as a dict (default: read ``config.calibration``); ``views``: a
        viewpoint-model cache shared with the refiner (default: a new one)."""
        self.config = config
        self.calibration = calibration if calibration is not None else load_calibration(config.calibration)
        self.threshold = float(config.threshold if config.threshold is not None else self.calibration["threshold"])
        self.views = views if views is not None else ViewpointCache(config.viewpoints, log=log)
        self._colours: dict = {}
        self._rival_pts: dict = {}

    def surface_colours(self, model, vm) -> np.ndarray | None:
        """Model colours (V, M, 3) 0..255 of the viewpoint model's surface points (nearest vertex), None without
        vertex colours."""
        key = (int(model.obj_id), id(model))
        if key not in self._colours:
            if model.colors is None:
                self._colours[key] = None
            else:
                from scipy.spatial import cKDTree

                _, idx = cKDTree(np.asarray(model.vertices, np.float64)).query(vm.surface_pts.reshape(-1, 3))
                col = np.asarray(model.colors, np.float64)[:, :3][idx]
                if col.max() <= 1.0:
                    col = col * 255.0
                self._colours[key] = col.reshape(vm.surface_pts.shape).astype(np.float32)
        return self._colours[key]

    def view_colours(self, model, vm) -> _ViewColours | None:
        """``surface_colours`` computed per view on first use (``[v]`` -> (M, 3)): a pose needs one view's 200
        points, not the 400,000 of all views (2 s per cold start for the 8 LM-O parts). None without vertex
        colours."""
        key = ("lazy", int(model.obj_id), id(model))
        if key not in self._colours:
            self._colours[key] = None if model.colors is None else _ViewColours(model, vm)
        return self._colours[key]

    def terms(self, observation: Observation, vm, pose, grad=None, colours=None, grey=None) -> tuple[dict, str | None]:
        """The verification terms of one pose, or a reason why it cannot be right. ``colours``: the model's
        ``surface_colours`` (the colour term, the shading's albedo); ``grey``: ``shading.blurred_grey`` of the
        image (the shading term; None: no shading term)."""
        c = self.config
        cam = observation.camera
        centre_c = pose.apply(vm.centre[None].astype(np.float64))[0]
        if not (c.min_depth_mm <= centre_c[2] <= c.max_depth_mm):
            return {}, (f"distance {centre_c[2]:.0f} mm outside the working range "
                        f"{c.min_depth_mm:g}-{c.max_depth_mm:g} mm")
        X, uv, n2, fg_len, bg_len, v = projected_contour(vm, pose, cam.K)
        inimg = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height) & (X[:, 2] > 0)
        if inimg.mean() < c.min_in_image:
            return {}, f"projection misses the image ({100 * inimg.mean():.0f} % of the contour inside)"
        t: dict = {}
        in_image = float(inimg.mean())
        hidden_c = None
        if c.occlusion_aware and observation.has_depth:
            hidden_c = self._hidden_contour(observation, X, uv, n2, c.depth_tau_frac_d * vm.diameter_mm,
                                            c.occlusion_probe_px)
        if observation.has_rgb:
            sel = inimg if hidden_c is None else inimg & ~hidden_c  # the lines measured: the unhidden ones
            if not sel.any():
                return {}, "contour hidden: every contour point is behind a nearer observed surface"
            meas = measure_lines(observation.image, uv[sel], n2[sel], c.line_step_px, LineConfig(),
                                 fg_len_px=fg_len[sel], bg_len_px=bg_len[sel])
            if not meas.valid.any():
                return {}, "empty contour: no correspondence line can be measured"
            good = meas.valid & (np.abs(meas.mean_px) < c.contour_tol_px) & (np.sqrt(meas.var_px2) < c.contour_max_sd_px)
            n_lines = len(uv) if hidden_c is None else int((~hidden_c).sum())
            t["contour"] = float(good.sum() / n_lines)
            t["edge"] = edge_agreement(grad, uv[sel], n2[sel], c.edge_min_grad, c.edge_search_px) * in_image
            t["separation"] = float(meas.sep)
            if grey is not None:
                t["shading"] = shading_fit(grey, cam.K, vm, pose, colours)
        Xs = pose.apply(vm.surface_pts[v].astype(np.float64))
        z = Xs[:, 2]
        u, w_, ok = pixels_of(Xs, cam.K, (cam.height, cam.width))
        if observation.has_rgb and colours is not None:
            img = observation.image[w_[ok], u[ok]].astype(np.float64)
            mod = colours[v][ok].astype(np.float64)
            si, sm = img.sum(axis=1), mod.sum(axis=1)
            use = (si > c.colour_min_sum) & (sm > c.colour_min_sum)
            chroma = np.abs(img[:, :2] / np.maximum(si, 1)[:, None] - mod[:, :2] / np.maximum(sm, 1)[:, None]).sum(axis=1)
            n_col = len(z)
            if c.occlusion_aware and observation.has_depth:
                dd = observation.depth[w_[ok], u[ok]]
                shown = ~((dd > 0) & (dd < z[ok] - c.depth_tau_frac_d * vm.diameter_mm))
                use &= shown
                n_col = int(shown.sum()) + int((~ok).sum())
            t["colour"] = float(np.sum(use & (chroma < c.colour_tol)) / max(n_col, 1))
        if observation.has_depth:
            d = np.zeros(len(z))
            d[ok] = observation.depth[w_[ok], u[ok]]
            tau = c.depth_tau_frac_d * vm.diameter_mm
            meas_ok = d > 0
            if c.occlusion_aware:
                hidden = meas_ok & (d < z - tau)
                t["visible"] = float(1.0 - hidden.sum() / max(int(meas_ok.sum()), 1))
                meas_ok &= ~hidden
            n = max(int(meas_ok.sum()), 1)
            t["depth_fit"] = float(np.sum(meas_ok & (np.abs(d - z) < tau)) / n)
            t["depth_close"] = float(np.sum(meas_ok & (np.abs(d - z) < c.depth_close_frac_d * vm.diameter_mm)) / n)
            t["depth_violation"] = float(np.sum(meas_ok & (d > z + tau)) / n)
            # the part is not where the depth image says a surface is (right poses on the real LM-O frame: 0.67-0.84;
            # an RGB-confident egg-box pose there: 0.0)
            measured = float(meas_ok.mean()) if len(meas_ok) else 0.0
            if measured >= c.min_depth_measured and t["depth_fit"] < c.min_depth_fit:
                return t, (f"disagrees with the depth image ({100 * t['depth_fit']:.0f} % of its measured visible "
                           f"points within {tau:.1f} mm)")
        return t, None

    @staticmethod
    def _hidden_contour(observation: Observation, X: np.ndarray, uv: np.ndarray, n2: np.ndarray, tau_mm: float,
                        probe_px: float = 3.0) -> np.ndarray:
        """(N,) bool: contour points whose observed depth ``probe_px`` inside the contour (against the outward
        image normal ``n2``) is more than ``tau_mm`` nearer than the model there -- the outline is hidden by an
        occluder, not missing."""
        h, w = observation.depth.shape
        p = np.round(uv - probe_px * n2).astype(np.int64)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        d = np.zeros(len(uv))
        d[ok] = observation.depth[p[ok, 1], p[ok, 0]]
        return (d > 0) & (d < X[:, 2] - tau_mm)

    def _probability(self, terms: dict, names: tuple[str, ...], models: dict | None = None) -> float:
        models = self.calibration["models"] if models is None else models
        model = models.get("+".join(names))
        if model is None:  # e.g. a CAD model without colours: the largest calibrated subset of the terms present
            fits = [m for m in models.values() if set(m["terms"]) <= set(names)]
            if not fits:
                from partpose.errors import InputError

                raise InputError(f"verifier calibration has no model for the terms {'+'.join(names)}")
            model = max(fits, key=lambda m: len(m["terms"]))
        x = np.array([terms[k] for k in model["terms"]])
        return float(1.0 / (1.0 + np.exp(-(np.dot(model["w"], x) + model["b"]))))

    def _mapped(self, p: float, kind: str) -> float:
        """``p`` with the calibration's threshold of ``kind`` moved to the common threshold T:
        ``sigmoid(logit(p) - logit(t) + logit(T))``, monotone in p."""
        t = self.calibration.get("kind_thresholds", {}).get(kind)
        if t is None:
            return p
        T = float(self.calibration["threshold"])
        p = float(np.clip(p, 1e-9, 1 - 1e-9))
        z = np.log(p / (1 - p)) - np.log(t / (1 - t)) + np.log(T / (1 - T))
        return float(1.0 / (1.0 + np.exp(-z)))

    def confidence(self, terms: dict) -> float:
        """The calibrated confidence: the logistic model fitted for the terms present, its kind's threshold (the
        precision target on renders) mapped to the common threshold; with RGB and depth, the smaller of that and
        the image-only confidence: a pose must also look right in the image by the image-only standard (depth
        alone cannot tell the part from another surface where it would fit: measured on the real LM-O frame). The
        image check is the calibration's ``rgbd_image_models`` when it has them (fitted on the RGB-D pipeline's own
        hypotheses in cluttered scenes, ``benchmarks/calibrate_rgbd_check.py``), else the RGB-only model at the
        ``rgb_in_rgbd`` threshold."""
        names = term_names(terms)
        kind = observation_kind(terms)
        p = self._mapped(self._probability(terms, names), kind)
        rgb = tuple(k for k in names if k not in DEPTH_TERMS)
        if kind == "rgbd":  # the image check at its own (looser) threshold: depth already vouches for the geometry
            image = self.calibration.get("rgbd_image_models")
            if image:
                p = min(p, self._mapped(self._probability(terms, rgb, image), "rgbd_image"))
            else:
                p = min(p, self._mapped(self._probability(terms, rgb), "rgb_in_rgbd"))
        return p

    def _rivalled(self, model, pose, conf: float, extras: dict, group: list, flips: list = ()) -> tuple[float, dict]:
        """``conf`` lowered (``rival_rule``) by the best confidence among the group's poses and the half-turns
        ``flips`` [(pose, conf)] farther than ``rival_frac_d`` x d. ``extras["located_confidence"]``: ``conf``
        lowered by the group's rivals alone -- a half-turn covers the same pixels, so it does not make it less
        likely that the part is there (what explaining away asks)."""
        c = self.config
        pts, tol = self._rival_points(model), c.rival_frac_d * model.diameter
        r_group = best_distinct(pose, group, pts, model.symmetries, tol)
        same = c.flip_same_add_s_frac_d * model.diameter if model.symmetric else None
        r_flip = best_distinct(pose, flips, pts, model.symmetries, tol, same) if flips else 0.0
        ex = {**extras, "unrivalled_confidence": conf, "rival_confidence": max(r_group, r_flip),
              "located_confidence": rivalled(conf, r_group, c.rival_rule)}
        if flips:
            ex["flip_rival_confidence"] = r_flip
        return rivalled(conf, max(r_group, r_flip), c.rival_rule), ex

    def _rival_points(self, model) -> np.ndarray:
        key = (model.obj_id, len(model.vertices), model.diameter)  # one verifier may see several catalogs
        if key not in self._rival_pts:  # 200 surface points are plenty for a max distance at 0.3 d
            self._rival_pts[key] = model.sample_surface(200, seed=0)[0].astype(np.float64)
        return self._rival_pts[key]

    def prepare(self, catalog) -> None:
        """Each part's viewpoint model, colour lookup and rival points made now, not in the first verification."""
        if catalog is not None:
            for oid in catalog.obj_ids:
                m = catalog[int(oid)]
                self.view_colours(m, self.views.get(m, full=True))
                self._rival_points(m)

    def verify(self, observation: Observation, catalog, estimates: PoseEstimates) -> PoseEstimates:
        import cv2

        t0 = time.perf_counter()
        grad = grey = None
        pick_w = self.config.pick_shading_weight
        if observation.has_rgb:
            grey = blurred_grey(observation.image, self.config.shading_blur_px)
            gray = cv2.cvtColor(observation.image, cv2.COLOR_RGB2GRAY).astype(np.float32)
            grad = (cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0)
        out = PoseEstimates(timings=dict(estimates.timings), dropped=list(estimates.dropped))
        best: dict = {}
        scored: dict = {}  # group key -> [(pose, conf)] of every scored hypothesis (the rival rule)
        for i, (oid, pose, score, ex) in enumerate(estimates):
            if oid not in catalog:
                out.dropped.append(PoseHypothesis(oid, pose, score, self.name, {**ex, "reason": "not in the catalog"}))
                continue
            vm = self.views.get(catalog[oid])
            terms, reason = self.terms(observation, vm, pose, grad, self.view_colours(catalog[oid], vm), grey)
            if reason is not None:
                out.dropped.append(PoseHypothesis(oid, pose, 0.0, self.name, {**ex, "reason": reason}))
                continue
            conf = self.confidence(terms)
            extras = {**ex, "verify": terms, "prior_score": float(score)}
            key = ("g", ex["group"]) if (self.config.keep_best_per_group and "group" in ex) else ("i", i)
            rank = conf + pick_w * terms.get("shading", 0.0)
            scored.setdefault(key, []).append((pose, conf))
            if key not in best or rank > best[key][4]:
                if key in best:
                    o, p, s, e, _ = best[key]
                    out.dropped.append(PoseHypothesis(o, p, s, self.name, {**e, "reason": "a better hypothesis"}))
                best[key] = (oid, pose, conf, extras, rank)
            else:
                out.dropped.append(PoseHypothesis(oid, pose, conf, self.name, {**extras, "reason": "a better hypothesis"}))
        kept = []
        for key, (oid, pose, conf, extras, _) in best.items():
            flips = []
            if self.config.flip_rivals and self.config.rival_frac_d is not None and conf >= self.threshold:
                m = catalog[oid]
                vm = self.views.get(m)
                col = self.view_colours(m, vm)

                def score(q, vm=vm, col=col):
                    t, why = self.terms(observation, vm, q, grad, col, grey)
                    return 0.0 if why is not None else self.confidence(t)

                flips = half_turn_rivals(score, vm, pose)
            if self.config.rival_frac_d is not None and (len(scored[key]) > 1 or flips):
                conf, extras = self._rivalled(catalog[oid], pose, conf, extras, scored[key], flips)
            kept.append((oid, pose, conf, extras))
        if self.config.explain_away and observation.has_depth:
            kept = explain_away(observation, catalog, kept, self.views, self.config.depth_tau_frac_d,
                                self.threshold)
        for oid, pose, conf, extras in kept:
            out.append(oid, pose, conf, {**extras, "confident": bool(conf >= self.threshold)})
        out.timings["verify"] = out.timings.get("verify", 0.0) + time.perf_counter() - t0
        return out


class _ViewColours:
    """``PoseVerifier.surface_colours`` of one model, view by view: ``[v]`` -> (M, 3) float32 0..255 colours of
    the nearest CAD vertex of each of view ``v``'s surface points (the same values as the full array)."""

    def __init__(self, model, vm):
        from scipy.spatial import cKDTree

        self._tree = cKDTree(np.asarray(model.vertices, np.float64))
        col = np.asarray(model.colors, np.float64)[:, :3]
        self._col = col * 255.0 if col.max() <= 1.0 else col
        self._pts = vm.surface_pts
        self._views: dict[int, np.ndarray] = {}

    def __getitem__(self, v) -> np.ndarray:
        v = int(v)
        if v not in self._views:
            _, idx = self._tree.query(self._pts[v].astype(np.float64))
            self._views[v] = self._col[idx].astype(np.float32)
        return self._views[v]
