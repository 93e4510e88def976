"""Shading consistency of a pose: how well a Lambertian part under one unknown low-frequency light explains the
image intensities at the pose's visible surface points.

A Lambertian surface under distant light is well described by the first four spherical harmonics of its normal
("Lambertian reflectance and linear subspaces", Basri & Jacobs, TPAMI 2003): ``I(p) ~ albedo(p) (l0 + l . n(p))``.
For a pose hypothesis the visible surface points of the sparse viewpoint model (``render/viewpoints.py``) give
``n(p)`` in the camera frame and, from the CAD model's vertex colours, ``albedo(p)``; the four light coefficients
are solved by least squares (trimmed: occluders and highlights). The score is the fit's R^2: at the right pose
the normals explain the shading, at a contour-alike twin (the part seen from the other side, whose silhouette is
the same) they mostly do not. The verifier uses it as a term of its calibrated confidence and to choose within a
hypothesis group (docs/refine.md, "Verifier").
"""

from __future__ import annotations

import numpy as np

from partpose.estimators.common.contour import pixels_of


def blurred_grey(image: np.ndarray, sigma_px: float = 1.0) -> np.ndarray:
    """(H, W) float32 grey (mean of R, G, B) of an (H, W, 3) uint8 image, Gaussian-blurred by ``sigma_px``
    (JPEG blocks and sensor noise would otherwise dominate single-pixel samples)."""
    import cv2

    grey = np.asarray(image, np.float32).mean(axis=2)
    return cv2.GaussianBlur(grey, (0, 0), sigma_px) if sigma_px > 0 else grey


def shading_fit(grey: np.ndarray, K: np.ndarray, vm, pose, albedo: np.ndarray | None = None, trim: float = 0.8,
                min_points: int = 30) -> float:
    """R^2, clipped to [0, 1], of ``I ~ albedo (l0 + l . n)`` at the visible surface points of ``vm``'s view
    closest to ``pose`` (``cam_from_obj``, mm) that face the camera and project inside ``grey`` (H, W;
    ``blurred_grey``). ``albedo``: (V, M) grey or (V, M, 3) RGB 0..255 per surface point (the verifier's
    ``surface_colours``; None: uniform). Points darker than 8 or saturated (> 250), and points of albedo < 10, are
    left out. Two least-squares passes, each followed by keeping the ``trim`` fraction of the kept points with the
    smallest residuals; R^2 over the points kept last. 0.0 when fewer than ``min_points`` points are usable."""
    v = vm.closest_view(pose)
    X = pose.apply(vm.surface_pts[v].astype(np.float64))
    n = vm.surface_normals[v].astype(np.float64) @ pose.R.T
    u, w, ok = pixels_of(X, K, grey.shape[:2])
    ok &= np.einsum("ij,ij->i", n, X) < 0  # facing the camera at this pose
    if ok.sum() < min_points:
        return 0.0
    intensity = grey[w[ok], u[ok]].astype(np.float64)
    if albedo is None:
        alb = np.full(len(intensity), 128.0)
    else:
        alb = albedo[v][ok].astype(np.float64)
        alb = alb.mean(axis=1) if alb.ndim == 2 else alb
    use = (intensity > 8) & (intensity < 250) & (alb > 10)
    if use.sum() < min_points:
        return 0.0
    y = intensity[use]
    A = np.c_[np.ones(int(use.sum())), n[ok][use]] * alb[use, None]
    keep = np.ones(len(y), bool)
    for _ in range(2):  # fit, then keep the best-fitting ``trim`` of the points (R^2 is taken over those)
        coef, *_ = np.linalg.lstsq(A[keep], y[keep], rcond=None)
        r = np.abs(y - A @ coef)
        if trim < 1:
            keep = r <= np.quantile(r[keep], trim)
    yk = y[keep]
    r2 = 1.0 - np.sum(r[keep] ** 2) / max(float(np.sum((yk - yk.mean()) ** 2)), 1e-9)
    # below 0 the fit explains nothing; unclipped, a nearly uniform patch gives R^2 of -1e3 (seen on renders)
    return float(np.clip(r2, 0.0, 1.0))
