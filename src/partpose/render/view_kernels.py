"""Compiled (numba) per-view loops of a viewpoint-model build (``view_build.ViewBuilder``): the SRT3D
line lengths (``march``), the visible surface samples (``visible_samples``) and the contour resampling
(``resample_closed``, 14x the numpy version's speed, the same floats). They give the answers of the numpy
they replace (``view_batch._march``, the per-view projection of before) without building (views x samples) or
(lines x steps) arrays: 1.6-2.0 s and 2.3-2.5 s of a 2000-view LM-O build became ~0.2 s each (issue 24).
``cache=True``: compiled once per machine, then loaded.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

# OpenMP before TBB, as in the registration kernels (whichever parallel kernel runs first picks the layer)
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@njit(cache=True, nogil=True)
def _march_kernel(mask, pix, nrm2, sign, want, lo, hi, out):
    B, S = mask.shape[0], mask.shape[1]
    N = pix.shape[1]
    for b in range(B):
        for i in range(N):
            px, py, nx, ny = pix[b, i, 0], pix[b, i, 1], nrm2[b, i, 0], nrm2[b, i, 1]
            dx, dy = sign * nx, sign * ny
            x0, y0, x1, y1 = lo[b, 0], lo[b, 1], hi[b, 0], hi[b, 1]
            first = S
            for k in range(1, S):
                t = sign * k
                qx = np.rint(px + t * nx)
                qy = np.rint(py + t * ny)
                # the rounded position moves monotonically along each axis: once outside the box the wanted
                # pixels are in and moving away, it never comes back
                if (qx < x0 and dx <= 0) or (qx > x1 and dx >= 0) or (qy < y0 and dy <= 0) or (qy > y1 and dy >= 0):
                    break
                if 0 <= qx < S and 0 <= qy < S and mask[b, int(qy), int(qx)] == want:
                    first = k
                    break
            out[b, i] = first


def march(mask: np.ndarray, pix: np.ndarray, nrm2: np.ndarray, sign: float, want: int) -> np.ndarray:
    """SRT3D's line lengths in pixels: for each line (its view ``b`` of ``mask`` (B, S, S) uint8, start ``pix``
    (B, N, 2) px and unit direction ``sign`` x ``nrm2`` (B, N, 2)), the first step k = 1..S-1 whose rounded
    position ``round(pix + sign k nrm2)`` (half to even) is in the image and has ``mask == want`` -> (B, N) int64,
    S where there is none. Each line stops once it has left, moving away, the box of its view's wanted pixels
    (want = 1) or the image (want = 0)."""
    mask = np.ascontiguousarray(mask, np.uint8)
    B, S = mask.shape[0], mask.shape[1]
    lo, hi = np.zeros((B, 2)), np.full((B, 2), S - 1.0)
    if want:
        lo[:], hi[:] = S, -1.0  # no wanted pixel: an empty box, every line stops at once
        rows, cols = mask.any(axis=2), mask.any(axis=1)  # (B, S): the box from them, not from every pixel's index
        has = rows.any(axis=1)
        first_r, first_c = rows.argmax(axis=1), cols.argmax(axis=1)
        last_r, last_c = S - 1 - rows[:, ::-1].argmax(axis=1), S - 1 - cols[:, ::-1].argmax(axis=1)
        lo[has] = np.stack([first_c, first_r], axis=1)[has]
        hi[has] = np.stack([last_c, last_r], axis=1)[has]
    out = np.empty(pix.shape[:2], np.int64)
    _march_kernel(mask, np.ascontiguousarray(pix, np.float64), np.ascontiguousarray(nrm2, np.float64),
                  float(sign), np.uint8(want), lo, hi, out)
    return out


@njit(cache=True, nogil=True, parallel=True)
def visible_samples(pts, nrm, n_dot_p, eye, R_co, depth, f, c, tol, idx, count):
    """Per view ``b``: the samples ``pts`` (P, 3) mm (unit normals ``nrm`` (P, 3), ``n_dot_p`` (P,) = n . p) that
    face the camera at ``eye[b]`` (n . eye > n . p), project into ``depth[b]`` (S, S) mm (pinhole ``f`` px, centre
    ``c`` px both axes; camera point ``R_co[b] @ (p - eye[b])``, rounded half to even) on a rendered pixel and lie
    within ``tol`` mm of its depth -> their indices, ascending, in ``idx[b, :count[b]]`` (``idx`` (B, P) int64)."""
    B, S = depth.shape[0], depth.shape[1]
    P = pts.shape[0]
    for b in prange(B):  # the views in parallel threads: each writes its own row of idx and count
        ex, ey, ez = eye[b, 0], eye[b, 1], eye[b, 2]
        # the rotation in scalars: the stores into idx could alias it, so read from the array it would be reloaded
        r00, r01, r02 = R_co[b, 0, 0], R_co[b, 0, 1], R_co[b, 0, 2]
        r10, r11, r12 = R_co[b, 1, 0], R_co[b, 1, 1], R_co[b, 1, 2]
        r20, r21, r22 = R_co[b, 2, 0], R_co[b, 2, 1], R_co[b, 2, 2]
        tx = -(r00 * ex + r01 * ey + r02 * ez)
        ty = -(r10 * ex + r11 * ey + r12 * ez)
        tz = -(r20 * ex + r21 * ey + r22 * ez)
        n = 0
        for p in range(P):
            if not (ex * nrm[p, 0] + ey * nrm[p, 1] + ez * nrm[p, 2] > n_dot_p[p]):
                continue
            x, y, z = pts[p, 0], pts[p, 1], pts[p, 2]
            zc = r20 * x + r21 * y + r22 * z + tz
            u = np.rint((r00 * x + r01 * y + r02 * z + tx) / zc * f + c)
            v = np.rint((r10 * x + r11 * y + r12 * z + ty) / zc * f + c)
            if not (0 <= u < S and 0 <= v < S):
                continue
            zr = depth[b, int(v), int(u)]
            if zr > 0 and abs(zc - zr) < tol:
                idx[b, n] = p
                n += 1
        count[b] = n


@njit(cache=True, nogil=True)
def _right_index(cum, x):
    """``np.searchsorted(cum, x, side="right") - 1`` clipped to [0, len(cum) - 2]: the segment of the arc length x."""
    lo, hi = 0, cum.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if cum[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return min(max(lo - 1, 0), cum.shape[0] - 2)


@njit(cache=True, nogil=True)
def resample_closed(poly, n):
    """A closed pixel polyline (K, 2) -> ``n`` points equally spaced by arc length (at (i + 0.5) / n of it) and their
    unit tangents, each from the polyline points 1.5 spacings (at least 1.5 px) before and after it (pixel contours
    are jagged). Returns (n, 2), (n, 2); the same floats as the numpy version it replaced."""
    K = poly.shape[0]
    seg = np.empty((K, 2))
    L = np.empty(K)
    cum = np.empty(K + 1)
    cum[0] = 0.0
    for k in range(K):
        j = k + 1 if k + 1 < K else 0
        seg[k, 0] = poly[j, 0] - poly[k, 0]
        seg[k, 1] = poly[j, 1] - poly[k, 1]
        L[k] = np.sqrt(seg[k, 0] * seg[k, 0] + seg[k, 1] * seg[k, 1])
        cum[k + 1] = cum[k] + L[k]
    total = cum[K]
    pts = np.empty((n, 2))
    tan = np.empty((n, 2))
    step = max(total / n, 1.0) * 1.5
    for i in range(n):
        s = (i + 0.5) * total / n
        k = _right_index(cum, s)
        a = (s - cum[k]) / max(L[k], 1e-9)
        pts[i, 0] = poly[k, 0] + a * seg[k, 0]
        pts[i, 1] = poly[k, 1] + a * seg[k, 1]
        f = _right_index(cum, (s + step) % total)
        b = _right_index(cum, (s - step) % total)
        tx, ty = poly[f, 0] - poly[b, 0], poly[f, 1] - poly[b, 1]
        nn = max(np.sqrt(tx * tx + ty * ty), 1e-9)
        tan[i, 0] = tx / nn
        tan[i, 1] = ty / nn
    return pts, tan
