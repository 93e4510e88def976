"""Explaining away between parts: pixels that one confident pose already accounts for are no evidence for another.

A wrong pose of a small, mostly hidden part often lies on a neighbour's surface: its few visible points fit the
measured depth there, and judged only on what it shows (occlusion-aware terms) it can look right. Poses taken in
order of confidence claim the pixels their visible surface covers; a later pose whose depth-agreeing points fall in
pixels already claimed loses that fraction of its confidence -- the interpretation of a scene as one set of
non-overlapping surfaces, as in the hypothesis verification of "A Global Hypotheses Verification Method for 3D
Object Recognition" (Aldoma et al., ECCV 2012). Depth images only; pixels (u right, v down), mm, camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.estimators.common.contour import pixels_of


@dataclass(frozen=True)
class Footprint:
    """Where a pose's visible surface lands in the image: ``u``, ``v`` (M,) int pixels of its visible model points
    inside the image, ``agree`` (M,) bool where the observed depth agrees within the tolerance, ``radius_px`` the
    splat radius that closes the gaps between neighbouring points (their median spacing x 1.5)."""

    u: np.ndarray
    v: np.ndarray
    agree: np.ndarray
    radius_px: int


def footprint(depth: np.ndarray, K: np.ndarray, surface_pts_obj: np.ndarray, cam_from_obj, tau_mm: float) -> Footprint:
    """``surface_pts_obj`` (M, 3) mm: the visible surface points of the viewpoint model's view closest to the pose;
    ``depth`` (H, W) mm, 0 where unmeasured; ``K`` (3, 3)."""
    from scipy.spatial import cKDTree

    X = cam_from_obj.apply(np.asarray(surface_pts_obj, np.float64))
    u, v, ok = pixels_of(X, K, depth.shape)
    u, v, z = u[ok], v[ok], X[ok, 2]
    d = depth[v, u].astype(np.float64)
    agree = (d > 0) & (np.abs(d - z) < tau_mm)
    radius = 1
    if len(u) > 1:
        uv = np.stack([u, v], axis=1).astype(np.float64)
        nn = cKDTree(uv).query(uv, k=2)[0][:, 1]
        radius = int(np.clip(np.ceil(1.5 * np.median(nn)), 1, 12))
    return Footprint(u, v, agree, radius)


def claim(mask: np.ndarray, fp: Footprint) -> None:
    """Marks in ``mask`` (H, W) bool the pixels ``fp`` covers: its points splatted as discs of ``radius_px``."""
    import cv2

    if len(fp.u) == 0:
        return
    one = np.zeros(mask.shape, np.uint8)
    one[fp.v, fp.u] = 1
    r = fp.radius_px
    one = cv2.dilate(one, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    mask |= one.astype(bool)


def explained_fraction(mask: np.ndarray, fp: Footprint) -> float:
    """Fraction of ``fp``'s depth-agreeing points that lie in pixels ``mask`` already claims (0 without any)."""
    n = int(fp.agree.sum())
    return float(mask[fp.v[fp.agree], fp.u[fp.agree]].sum() / n) if n else 0.0


def explain_away(observation, catalog, kept: list, views, depth_tau_frac_d: float, threshold: float) -> list:
    """``kept`` [(obj_id, pose, conf, extras)], each conf x (1 - the fraction of its depth-agreeing visible points
    in pixels that a more confident, still confident pose covers), in the order given; "confident" here: that the
    part is there (``extras["located_confidence"]``: a pose rivalled only by its own half-turns still explains its
    pixels). ``views``: the viewpoint models (``render.viewpoints.ViewpointCache``); ``extras["explained"]`` that
    fraction."""
    K, depth = observation.camera.K, observation.depth
    claimed = np.zeros(depth.shape, bool)

    def located(i):  # how sure it is that the part is there (its half-turns not counted as rivals)
        return max(kept[i][2], kept[i][3].get("located_confidence", kept[i][2]))

    out = {}
    for i in sorted(range(len(kept)), key=lambda i: -located(i)):
        oid, pose, conf, extras = kept[i]
        vm = views.get(catalog[oid])
        fp = footprint(depth, K, vm.surface_pts[vm.closest_view(pose)], pose, depth_tau_frac_d * vm.diameter_mm)
        frac = explained_fraction(claimed, fp)
        out[i] = (oid, pose, conf * (1.0 - frac), {**extras, "explained": frac})
        if located(i) * (1.0 - frac) >= threshold:  # the part is there, whichever of its half-turns it is
            claim(claimed, fp)
    return [out[i] for i in range(len(kept))]
