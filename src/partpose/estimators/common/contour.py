"""Region and depth terms of the refiner: correspondence lines across the projected contour with colour
histograms (region term), projective point-to-plane residuals (depth term), and their Gauss-Newton blocks.

Region term after "SRT3D: A Sparse Region-Based 3D Object Tracking Approach for the Real World" (Stoiber et al.,
IJCV 2022), itself after RBOT ("A Region-Based Gauss-Newton Approach to Real-Time Monocular Multiple Object
Tracking", Tjaden et al., TPAMI 2019): along each line the pixel-wise foreground posterior from colour histograms
gives a discrete distribution over where the contour crosses the line (a smoothed step function as the model of
the silhouette edge); its mean and variance are the measurement and its uncertainty. Depth term after "Iterative
Corresponding Geometry" (Stoiber et al., CVPR 2022): point-to-plane distances to the observed depth, with
correspondences by projection, occluded points left out.

The pose update is ``delta = (omega, v)`` in the camera frame about the object's centre ``c``:
``X' = Exp(omega) (X - c) + c + v`` (rad, mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: colour quantisation: bins per channel
BINS = 16


def quantise(colors: np.ndarray, bins: int = BINS) -> np.ndarray:
    """uint8 RGB (..., 3) -> histogram bin index (...,) of ``bins**3``."""
    q = (colors.astype(np.int32) * bins) >> 8
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def local_posteriors(cols: np.ndarray, inside: np.ndarray, fg_half: np.ndarray, window: int, bins: int,
                     prior: float) -> np.ndarray:
    """Foreground posteriors (N, 2L) from histograms local to each line: the lines within ``window`` places along
    the contour (the contour points are ordered; circular), ``bins**3`` colours, each local histogram smoothed by
    ``prior`` pseudo-counts of the global one. Local statistics separate a part from a cluttered background where
    one global model cannot (the localised histograms of RBOT, Tjaden et al. TPAMI 2019)."""
    n = len(cols)
    nb = bins**3
    q = quantise(cols, bins)
    idx = np.arange(n)[:, None] * nb + q
    cf = np.bincount(idx[inside & fg_half], minlength=n * nb).reshape(n, nb).astype(np.float64)
    cb = np.bincount(idx[inside & ~fg_half], minlength=n * nb).reshape(n, nb).astype(np.float64)

    def windowed(c):
        w = min(window, (n - 1) // 2)
        cs = np.cumsum(np.concatenate([c[n - w:], c, c[:w]]), axis=0)
        cs = np.concatenate([np.zeros((1, nb)), cs])
        return cs[2 * w + 1:] - cs[:n]

    wf, wb = windowed(cf), windowed(cb)
    gf, gb = cf.sum(0), cb.sum(0)
    gf /= max(gf.sum(), 1.0)
    gb /= max(gb.sum(), 1.0)
    pf_y = (np.take_along_axis(wf, q, 1) + prior * gf[q]) / (wf.sum(1, keepdims=True) + prior)
    pb_y = (np.take_along_axis(wb, q, 1) + prior * gb[q]) / (wb.sum(1, keepdims=True) + prior)
    return (pf_y + 1e-6) / (pf_y + pb_y + 2e-6)


def point_jacobian(X_c: np.ndarray, centre_c: np.ndarray) -> np.ndarray:
    """d X_c / d delta (N, 3, 6) for the update about ``centre_c`` (rotation first, then translation)."""
    d = X_c - centre_c
    J = np.zeros((len(X_c), 3, 6))
    # d(omega x d)/d omega = -[d]_x
    J[:, 0, 1], J[:, 0, 2] = d[:, 2], -d[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -d[:, 2], d[:, 0]
    J[:, 2, 0], J[:, 2, 1] = d[:, 1], -d[:, 0]
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    return J


def projection_jacobian(X_c: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """d (u, v) / d X_c (N, 2, 3) of the pinhole projection."""
    x, y, z = X_c[:, 0], X_c[:, 1], X_c[:, 2]
    J = np.zeros((len(X_c), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * x / z**2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * y / z**2
    return J


@dataclass(frozen=True)
class LineConfig:
    """Correspondence lines: ``half_steps`` samples each side of the contour, ``step_px`` pixels apart (the
    scale); the smoothed step ``0.5 - alpha tanh(x / (2 slope))`` (x in steps) models the silhouette edge."""

    half_steps: int = 8
    alpha: float = 0.45
    slope: float = 0.5
    min_fg_bg: int = 30  # lines need this many foreground and background samples in all to build histograms
    local_window: int = 0  # > 0: histograms from the lines within this many places along the contour
    local_bins: int = 8  # colour bins per channel of the local histograms
    local_prior: float = 20.0  # pseudo-counts of the global histogram in each local one


@dataclass
class LineMeasurements:
    """Per line: ``mean_px`` offset of the most likely contour along the outward normal from the projected
    contour point, ``var_px2`` its variance, ``valid`` whether the line is used; ``sep`` the mean foreground
    posterior inside minus outside (region separation, in [-1, 1]); ``pf`` (N, 2L) foreground posteriors."""

    mean_px: np.ndarray
    var_px2: np.ndarray
    valid: np.ndarray
    sep: float
    pf: np.ndarray


def sample_lines(image: np.ndarray, centres: np.ndarray, normals: np.ndarray, step_px: float,
                 half_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Colours along each line (N, 2L, 3) uint8 at positions ``(s - L + 0.5) * step_px`` along the normal and a
    mask (N, 2L) of samples inside the image (nearest-pixel sampling, as SRT3D)."""
    h, w = image.shape[:2]
    s = (np.arange(2 * half_steps) - half_steps + 0.5) * step_px
    p = centres[:, None, :] + s[None, :, None] * normals[:, None, :]
    ui = np.round(p[..., 0]).astype(np.int64)
    vi = np.round(p[..., 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    cols = image[np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)]
    return cols, inside


def measure_lines(image: np.ndarray, centres: np.ndarray, normals: np.ndarray, step_px: float,
                  config: LineConfig = LineConfig(), histograms=None, fg_len_px=None, bg_len_px=None) -> LineMeasurements:
    """Contour measurements along correspondence lines. ``centres`` (N, 2) projected contour points (px),
    ``normals`` (N, 2) outward unit normals; ``fg_len_px``/``bg_len_px`` (N,) where the model's silhouette / the
    background ends along the line (samples beyond are left out: they belong to another contour). Histograms
    come from the lines' own inside/outside halves unless ``histograms`` ``(p_fg, p_bg)`` (each ``BINS**3``,
    normalised) is given."""
    from partpose.estimators.common.contour_kernels import contour_moments

    L = config.half_steps
    cols, inside = sample_lines(image, centres, normals, step_px, L)
    bins = quantise(cols)
    n = len(centres)
    fg_half = np.zeros((n, 2 * L), bool)
    fg_half[:, :L] = True
    x_px = (np.arange(2 * L) - L + 0.5) * step_px
    if fg_len_px is not None:
        inside &= ~((x_px[None, :] < 0) & (-x_px[None, :] > np.asarray(fg_len_px)[:, None]))
    if bg_len_px is not None:
        inside &= ~((x_px[None, :] > 0) & (x_px[None, :] > np.asarray(bg_len_px)[:, None]))
    if histograms is None:
        nb = BINS**3
        hf = np.bincount(bins[inside & fg_half], minlength=nb).astype(np.float64)
        hb = np.bincount(bins[inside & ~fg_half], minlength=nb).astype(np.float64)
        if hf.sum() < config.min_fg_bg or hb.sum() < config.min_fg_bg:
            z = np.zeros(n)
            return LineMeasurements(z, np.full(n, np.inf), np.zeros(n, bool), 0.0, np.full((n, 2 * L), 0.5))
        hf /= hf.sum()
        hb /= hb.sum()
    else:
        hf, hb = histograms
    if config.local_window > 0 and histograms is None:
        pf = local_posteriors(cols, inside, fg_half, config.local_window, config.local_bins, config.local_prior)
    else:
        pf_y, pb_y = hf[bins], hb[bins]
        pf = (pf_y + 1e-6) / (pf_y + pb_y + 2e-6)
    pf = np.where(inside, pf, 0.5)
    # distribution over the contour position d (between samples, in steps) on each line
    x = np.arange(2 * L) - L + 0.5  # sample positions in steps
    d = np.arange(-L + 1, L).astype(np.float64)  # candidate contour positions
    hstep = 0.5 - config.alpha * np.tanh((x[None, :] - d[:, None]) / (2 * config.slope))  # (D, 2L) P(fg | x, d)
    # p(d) ~ prod over the samples of pf h + (1 - pf)(1 - h): compiled (the (N, D, 2L) arrays took 0.1 s per frame)
    mean, var = contour_moments(np.ascontiguousarray(pf, np.float64), hstep, d)
    # a line needs samples on both sides near the contour
    valid = inside[:, L - 1] & inside[:, L] & (inside.mean(axis=1) > 0.25)
    sep = float(pf[:, :L][inside[:, :L]].mean() - pf[:, L:][inside[:, L:]].mean()) if inside.any() else 0.0
    return LineMeasurements(mean * step_px, np.maximum(var, 0.0) * step_px**2, valid, sep, pf)


def line_rows(X_c: np.ndarray, n_c2: np.ndarray, centre_c: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Jacobian rows (N, 6) of the signed distances along the lines' image normals ``n_c2`` (N, 2) of the
    camera-frame points ``X_c`` (N, 3) with respect to the pose update ``(omega, v)`` about ``centre_c``."""
    Jp = projection_jacobian(X_c, fx, fy) @ point_jacobian(X_c, centre_c)  # (N, 2, 6)
    return np.einsum("ni,nij->nj", n_c2, Jp)


def normal_equations(J: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Gauss-Newton blocks ``H = J^T W J`` (6, 6), ``b = -J^T W r`` (6,)."""
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ (-r)


def region_system(X_c: np.ndarray, n_c2: np.ndarray, meas: LineMeasurements, centre_c: np.ndarray, fx: float,
                  fy: float, step_px: float, min_var_px2: float = 1.0, huber_px: float | None = None):
    """Gauss-Newton blocks ``(H (6, 6), b (6,), n_used)`` (``H delta = b``) of the region term: residual per line
    ``r = n . (u(delta) - u0) - mean_px``, weight ``1 / var``."""
    ok = meas.valid & np.isfinite(meas.var_px2)
    if not ok.any():
        return np.zeros((6, 6)), np.zeros(6), 0
    J = line_rows(X_c[ok], n_c2[ok], centre_c, fx, fy)
    r = -meas.mean_px[ok]
    var = np.maximum(meas.var_px2[ok], min_var_px2 * step_px**2 / 4.0)
    w = 1.0 / var
    if huber_px is not None:  # robust to lines whose contour is an occluder's
        a = np.abs(r)
        w = w * np.where(a > huber_px, huber_px / np.maximum(a, 1e-9), 1.0)
    H, b = normal_equations(J, r, w)
    return H, b, int(ok.sum())


def pixels_of(X_c: np.ndarray, K: np.ndarray, shape: tuple[int, int]):
    """Nearest pixels ``(u, v)`` (N,) int of camera-frame points (N, 3) mm and whether each lies in an image of
    ``shape`` (H, W) in front of the camera."""
    z = np.where(X_c[:, 2] > 0, X_c[:, 2], np.inf)
    u = np.round(X_c[:, 0] / z * K[0, 0] + K[0, 2]).astype(np.int64)
    v = np.round(X_c[:, 1] / z * K[1, 1] + K[1, 2]).astype(np.int64)
    h, w = shape
    return u, v, (u >= 0) & (u < w) & (v >= 0) & (v < h) & (X_c[:, 2] > 0)


def depth_system(X_c: np.ndarray, n_c: np.ndarray, depth: np.ndarray, K: np.ndarray, centre_c: np.ndarray,
                 max_dist_mm: float, sigma_mm: float):
    """Gauss-Newton blocks of the depth term ``(H, b, n_used, inlier_frac)``: point-to-plane
    ``r = n . (X(delta) - P)`` with ``P`` the observed point at ``X``'s pixel; points whose observation is more
    than ``max_dist_mm`` nearer (an occluder) or farther, or missing, are left out."""
    z = X_c[:, 2]
    u, v, inside = pixels_of(X_c, K, depth.shape)
    d = np.zeros(len(z))
    d[inside] = depth[v[inside], u[inside]]
    P = np.stack([(u - K[0, 2]) * d / K[0, 0], (v - K[1, 2]) * d / K[1, 1], d], axis=1)
    diff = X_c - P
    ok = inside & (d > 0) & (np.abs(z - d) < max_dist_mm)
    if ok.sum() < 6:
        return np.zeros((6, 6)), np.zeros(6), 0, 0.0
    J = np.einsum("ni,nij->nj", n_c[ok], point_jacobian(X_c[ok], centre_c))
    r = (n_c[ok] * diff[ok]).sum(axis=1)
    wgt = np.full(len(r), 1.0 / sigma_mm**2)
    H = (J * wgt[:, None]).T @ J
    b = -(J * wgt[:, None]).T @ r
    return H, b, int(ok.sum()), float(ok.mean())


def projected_contour(vm, pose, K: np.ndarray, outset_mm: float = 0.0):
    """Contour of ``vm`` (a ``render.viewpoints.SparseViewpointModel``) from its view closest to ``pose``
    (cam_from_obj): camera-frame points (N, 3), pixels (N, 2), outward image normals
    (N, 2), the continuous foreground / background lengths (N,) px and the view index. ``outset_mm``: the points
    moved that far outwards along their normals (the model's contour points are the centres of the silhouette's
    boundary pixels, about half a pixel of the model's rendering inside the silhouette's edge)."""
    v = vm.closest_view(pose)
    P = vm.contour_pts[v].astype(np.float64)
    if outset_mm:
        P = P + outset_mm * vm.contour_normals[v].astype(np.float64)
    X = pose.apply(P)
    n3 = vm.contour_normals[v].astype(np.float64) @ pose.R.T
    z = np.maximum(X[:, 2], 1e-6)
    fx, fy = K[0, 0], K[1, 1]
    uv = np.stack([X[:, 0] / z * fx + K[0, 2], X[:, 1] / z * fy + K[1, 2]], axis=1)
    # image direction of the 3D normal at X (derivative of the projection)
    dn = np.stack([fx * (n3[:, 0] * z - X[:, 0] * n3[:, 2]), fy * (n3[:, 1] * z - X[:, 1] * n3[:, 2])], axis=1)
    dn /= np.maximum(np.linalg.norm(dn, axis=1, keepdims=True), 1e-9)
    px_per_mm = fx / z
    return X, uv, dn, vm.fg_dist_mm[v] * px_per_mm, vm.bg_dist_mm[v] * px_per_mm, v
