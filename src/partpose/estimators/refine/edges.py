"""Edge term of the refiner: per correspondence line, the sub-pixel position of the strongest image gradient along
the line whose direction agrees with the line's normal, as a point-to-line residual with a robust weight.

After RAPID-style trackers ("RAPID -- a video rate object tracker", Harris & Stennett, BMVC 1990; "Real-time
visual tracking of complex structures", Drummond & Cipolla, TPAMI 2002: search along the normal of each model edge
point for the image edge) and the least-squares edge refinement of shape-based matching ("Recognition and pose
estimation of 3D objects", Ulrich, Wiedemann & Steger; the HALCON method, whose similarity measure is the
oriented-gradient agreement ``|n . g| / |g|`` the verifier also uses). The residual ``n . (u(delta) - u_edge)``
shares the region term's Jacobian rows (``contour.line_rows``); the polarity of
the edge is not used (a part may be darker or brighter than what is behind it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.estimators.common.contour import line_rows, normal_equations


@dataclass(frozen=True)
class EdgeConfig:
    """Search ``search_frac`` x the region line's half-length (``half_steps`` x the scale) either side of the
    projected contour, at least ``min_search_px``, in 1 px samples; an edge needs ``|n . g| >= min_grad`` (grey
    0..255, Sobel / 8, as the verifier) and ``|n . g| / |g| >= min_cos``. The image is blurred with a Gaussian of
    ``blur_frac`` x the scale (px) at scales > 1 (coarse scales see coarse edges). A measurement's standard
    deviation is ``sigma_px`` x max(1, scale); Tukey's biweight with ``tukey_px`` x max(1, scale) rejects the
    residuals beyond (another edge than the part's)."""

    search_frac: float = 0.5
    min_search_px: float = 3.0
    min_grad: float = 12.0
    min_cos: float = 0.8
    blur_frac: float = 0.5
    sigma_px: float = 0.7
    tukey_px: float | tuple[float, ...] = 4.0  # a tuple: one value per scale (the last for later scales)
    colour: bool = False  # per pixel the gradient of the colour channel with the largest one (edges between
    # colours of equal brightness); False: the grey image's
    anchor: str = "contour"  # where the search is centred: "contour" (the projected one) or "region" (the region
    # term's measured contour position of the same line, when it has one)
    prior_sd_frac: float = 0.0  # > 0: candidates are weighted by a Gaussian of this x the search range around the
    # anchor (the nearest strong edge wins over a stronger far one); 0: the strongest in the range
    min_contrast: float = 0.0  # > 0 (needs the region term's posteriors): a candidate must have the part's colours
    # inside it and the background's outside, mean foreground posterior within ``contrast_px`` inside minus outside
    # at least this; candidates are weighted by it (shading and texture edges inside the part have the part's
    # colours on both sides; the edge-candidate choice of Seo et al., "Optimal local searching for fast and robust
    # textureless 3D object tracking in highly cluttered backgrounds", TVCG 2014)
    contrast_px: float = 3.0


class ImageGradients:
    """Sobel gradients (gx, gy) (H, W) float32 of one image, per scale (blurred for coarse scales), computed on
    first use and kept."""

    def __init__(self, image: np.ndarray, config: EdgeConfig = EdgeConfig()):
        self.image = image
        self.config = config
        self._by_scale: dict = {}

    def at(self, scale: float) -> tuple[np.ndarray, np.ndarray]:
        key = float(scale)
        if key not in self._by_scale:
            self._by_scale[key] = image_gradients(self.image, self.config.blur_frac * key if key > 1 else 0.0,
                                                  self.config.colour)
        return self._by_scale[key]


def image_gradients(image: np.ndarray, blur_px: float = 0.0, colour: bool = False):
    """(gx, gy) float32 (H, W) of an RGB uint8 image (grey, or per pixel the channel of largest gradient), Sobel
    3x3 / 8 (units: grey levels per px), after a Gaussian blur of ``blur_px`` (0: none). Blurred gradients are
    scale-normalised (x ``sqrt(blur^2 + 0.64) / 0.8``): a step edge reads about the same at every blur, so one
    ``min_grad`` serves all scales (a step of height h peaks at h / (sqrt(2 pi) sigma) after the blur)."""
    import cv2

    img = image.astype(np.float32)
    if not colour:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    if blur_px > 0:
        f = np.float32(np.sqrt(blur_px**2 + 0.64) / 0.8)
        gx, gy = gx * f, gy * f
    if colour:  # the dominant channel per pixel
        c = np.argmax(gx * gx + gy * gy, axis=2)[..., None]
        gx = np.take_along_axis(gx, c, 2)[..., 0]
        gy = np.take_along_axis(gy, c, 2)[..., 0]
    return gx, gy


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img`` (H, W) at sub-pixel positions (pixel centres at integers), clamped at the border."""
    h, w = img.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    ax, ay = x - x0, y - y0
    return ((img[y0, x0] * (1 - ax) + img[y0, x0 + 1] * ax) * (1 - ay)
            + (img[y0 + 1, x0] * (1 - ax) + img[y0 + 1, x0 + 1] * ax) * ay)


@dataclass
class EdgeMeasurements:
    """Per line: ``offset_px`` of the edge along the (outward) normal from the projected contour point,
    ``var_px2`` its variance, ``valid`` whether an edge was found, ``strength`` ``|n . g|`` at it."""

    offset_px: np.ndarray
    var_px2: np.ndarray
    valid: np.ndarray
    strength: np.ndarray


def measure_edges(grad: tuple[np.ndarray, np.ndarray], centres: np.ndarray, normals: np.ndarray, scale: float,
                  half_steps: int = 8, config: EdgeConfig = EdgeConfig(), fg_len_px=None, bg_len_px=None,
                  anchor_px=None, region_pf=None, region_step_px: float = 1.0) -> EdgeMeasurements:
    """Edge positions along lines through ``centres`` (N, 2) px with unit ``normals`` (N, 2); the search stops
    where the model's silhouette / the background ends (``fg_len_px`` / ``bg_len_px`` (N,), SRT3D's continuous
    distances: beyond them lies another contour of the part). ``anchor_px`` (N,): per line the offset the search
    is centred on (NaN: 0). The peak of ``|n . g|`` is located to sub-pixel by a parabola through it and its
    neighbours. ``region_pf`` (N, 2L): the region term's foreground posteriors on the same lines (samples
    ``region_step_px`` apart, as ``contour.measure_lines``), used with ``min_contrast``."""
    c = config
    n = len(centres)
    R = int(np.ceil(max(c.min_search_px, c.search_frac * half_steps * scale)))
    x = np.arange(-R, R + 1, dtype=np.float64)  # (S,) offsets along the normal, px
    a = np.zeros(n) if anchor_px is None else np.where(np.isfinite(anchor_px), anchor_px, 0.0)
    xs = a[:, None] + x[None, :]  # (N, S)
    px = centres[:, None, 0] + xs * normals[:, None, 0]
    py = centres[:, None, 1] + xs * normals[:, None, 1]
    h, w = grad[0].shape
    inimg = (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
    gx, gy = bilinear(grad[0], px, py), bilinear(grad[1], px, py)
    gn = np.abs(gx * normals[:, None, 0] + gy * normals[:, None, 1])
    mag = np.hypot(gx, gy)
    ok = inimg & (gn >= c.min_grad) & (gn >= c.min_cos * mag)
    if fg_len_px is not None:
        ok &= xs >= -np.asarray(fg_len_px, np.float64)[:, None]
    if bg_len_px is not None:
        ok &= xs <= np.asarray(bg_len_px, np.float64)[:, None]
    # a peak: a local maximum of |n . g| along the line (the parabola needs both neighbours)
    peak = np.zeros_like(ok)
    peak[:, 1:-1] = ok[:, 1:-1] & (gn[:, 1:-1] >= gn[:, :-2]) & (gn[:, 1:-1] >= gn[:, 2:])
    score = np.where(peak, gn, -1.0)
    if c.prior_sd_frac > 0:
        score = np.where(peak, score * np.exp(-0.5 * (x[None, :] / (c.prior_sd_frac * R)) ** 2), -1.0)
    if c.min_contrast > 0 and region_pf is not None:
        con = side_contrast(region_pf, xs, region_step_px, c.contrast_px)
        score = np.where(peak & (con >= c.min_contrast), score * con, -1.0)
    j = np.argmax(score, axis=1)
    valid = score[np.arange(n), j] > 0
    jj = np.clip(j, 1, len(x) - 2)
    r = np.arange(n)
    s_m, s_0, s_p = gn[r, jj - 1], gn[r, jj], gn[r, jj + 1]
    den = s_m - 2 * s_0 + s_p
    sub = np.where(den < -1e-9, 0.5 * (s_m - s_p) / np.where(den < -1e-9, den, -1.0), 0.0)
    offset = xs[r, jj] + np.clip(sub, -0.5, 0.5)
    sd = c.sigma_px * max(1.0, float(scale))
    return EdgeMeasurements(np.where(valid, offset, 0.0), np.full(n, sd * sd), valid, np.where(valid, s_0, 0.0))


def side_contrast(pf: np.ndarray, xs: np.ndarray, step_px: float, width_px: float) -> np.ndarray:
    """Mean of ``pf`` (N, 2L; samples at ``(s - L + 0.5) step_px``) over the samples within ``width_px`` (at least
    one sample) before each position ``xs`` (N, S) px minus the mean over those after it; 0 where a side has none."""
    n, twoL = pf.shape
    L = twoL // 2
    cs = np.concatenate([np.zeros((n, 1)), np.cumsum(pf, axis=1)], axis=1)  # (N, 2L + 1)
    k = np.clip(np.ceil(xs / step_px + L - 0.5), 0, twoL).astype(np.int64)  # samples before each position
    kw = max(1, int(round(width_px / step_px)))
    lo, hi = np.maximum(k - kw, 0), np.minimum(k + kw, twoL)
    r = np.arange(n)[:, None]
    n_in, n_out = k - lo, hi - k
    m_in = (cs[r, k] - cs[r, lo]) / np.maximum(n_in, 1)
    m_out = (cs[r, hi] - cs[r, k]) / np.maximum(n_out, 1)
    return np.where((n_in > 0) & (n_out > 0), m_in - m_out, 0.0)


def edge_system(X_c: np.ndarray, n_c2: np.ndarray, meas: EdgeMeasurements, centre_c: np.ndarray, fx: float,
                fy: float, tukey_px: float | None = None, weight: float = 1.0):
    """Gauss-Newton blocks ``(H (6, 6), b (6,), n_used)`` (``H delta = b``) of the edge term: residual per line
    ``r = n . (u(delta) - u0) - offset_px`` (the projected contour point to the edge's line), weight
    ``weight / var`` x Tukey's biweight of ``r`` with threshold ``tukey_px``."""
    ok = meas.valid & np.isfinite(meas.var_px2)
    if not ok.any():
        return np.zeros((6, 6)), np.zeros(6), 0
    J = line_rows(X_c[ok], n_c2[ok], centre_c, fx, fy)
    r = -meas.offset_px[ok]
    wt = weight / meas.var_px2[ok]
    if tukey_px is not None:
        u = r / tukey_px
        wt = wt * np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    keep = wt > 0
    if not keep.any():
        return np.zeros((6, 6)), np.zeros(6), 0
    H, b = normal_equations(J, r, wt)
    return H, b, int(keep.sum())


def projected_interior(vm, pose, K: np.ndarray):
    """Interior edge points of ``vm`` (a ``render.viewpoints.SparseViewpointModel`` built with ``n_interior`` > 0)
    from its view closest to ``pose`` (cam_from_obj): camera-frame points (E, 3), pixels (E, 2) and unit image
    directions across the edges (E, 2); empty when the view has none."""
    v = vm.closest_view(pose)
    k = int(vm.interior_count[v])
    X = pose.apply(vm.interior_pts[v, :k].astype(np.float64))
    n3 = vm.interior_normals[v, :k].astype(np.float64) @ pose.R.T
    z = np.maximum(X[:, 2], 1e-6)
    fx, fy = K[0, 0], K[1, 1]
    uv = np.stack([X[:, 0] / z * fx + K[0, 2], X[:, 1] / z * fy + K[1, 2]], axis=1)
    dn = np.stack([fx * (n3[:, 0] * z - X[:, 0] * n3[:, 2]), fy * (n3[:, 1] * z - X[:, 1] * n3[:, 2])], axis=1)
    dn /= np.maximum(np.linalg.norm(dn, axis=1, keepdims=True), 1e-9)
    return X, uv, dn
