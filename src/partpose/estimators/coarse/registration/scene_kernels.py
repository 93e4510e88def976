"""Compiled (numba) loops of the per-frame scene preparation (``scene.py``): the robust table-plane refinement's
weighted moments and the search region's point normals. ``cache=True``: compiled once per machine (``projective.compile_kernels``),
then loaded."""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

# OpenMP before TBB, as in ppf_kernels (whichever parallel kernel runs first picks the layer)
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@njit(cache=True, nogil=True)
def tukey_plane_moments(P, origin, n, d, c_mm):
    """Tukey-biweight moments of the points' distances to the plane ``n . p + d = 0``: weights
    w = (1 - (r / c)^2)^2 for |r| < ``c_mm``, else 0. ``P`` (N, 3) mm, sums taken about ``origin`` (3,) (no
    cancellation at 1 m). Returns (sum w, sum w (p - o) (3,), sum w (p - o)(p - o)^T (3, 3))."""
    sw = 0.0
    s = np.zeros(3)
    S = np.zeros((3, 3))
    inv = 1.0 / c_mm
    for i in range(P.shape[0]):
        x, y, z = P[i, 0], P[i, 1], P[i, 2]
        r = (n[0] * x + n[1] * y + n[2] * z + d) * inv
        if -1.0 < r < 1.0:
            u = 1.0 - r * r
            w = u * u
            x -= origin[0]
            y -= origin[1]
            z -= origin[2]
            sw += w
            s[0] += w * x
            s[1] += w * y
            s[2] += w * z
            S[0, 0] += w * x * x
            S[0, 1] += w * x * y
            S[0, 2] += w * x * z
            S[1, 1] += w * y * y
            S[1, 2] += w * y * z
            S[2, 2] += w * z * z
    S[1, 0] = S[0, 1]
    S[2, 0] = S[0, 2]
    S[2, 1] = S[1, 2]
    return sw, s, S


@njit(cache=True, nogil=True)
def _smallest_eigvec(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of the symmetric 3x3 matrix (a00 .. a22): the eigenvalues in
    closed form (the trigonometric solution of the characteristic cubic), the vector as the longest cross product of
    two rows of A - lambda I (the approach of Eberly, "A Robust Eigensolver for 3x3 Symmetric Matrices"; Open3D's
    normal estimation does the same). Returns (nx, ny, nz), (0, 0, 0) when undefined."""
    scale = max(abs(a00), abs(a01), abs(a02), abs(a11), abs(a12), abs(a22))
    if scale <= 0.0:
        return 0.0, 0.0, 0.0
    a00 /= scale
    a01 /= scale
    a02 /= scale
    a11 /= scale
    a12 /= scale
    a22 /= scale
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 1e-30:  # A = q I: every direction is an eigenvector
        return 0.0, 0.0, 0.0
    p = np.sqrt(p2)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p2 * p)
    r = min(max(r, -1.0), 1.0)
    phi = np.arccos(r) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest of the three roots
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    d0 = c0x * c0x + c0y * c0y + c0z * c0z
    d1 = c1x * c1x + c1y * c1y + c1z * c1z
    d2 = c2x * c2x + c2y * c2y + c2z * c2z
    if d0 >= d1 and d0 >= d2:
        x, y, z, dd = c0x, c0y, c0z, d0
    elif d1 >= d2:
        x, y, z, dd = c1x, c1y, c1z, d1
    else:
        x, y, z, dd = c2x, c2y, c2z, d2
    if dd <= 1e-30:
        return 0.0, 0.0, 0.0
    inv = 1.0 / np.sqrt(dd)
    return x * inv, y * inv, z * inv


@njit(cache=True, nogil=True)
def _disk_moments(X, region, v, u, rpx, r2):
    """Count and covariance (about the mean) of the ``region`` pixels within ``rpx`` px of (v, u) whose points lie
    within sqrt(``r2``) mm of its point: (count, c00, c01, c02, c11, c12, c22)."""
    H, W = region.shape
    px, py, pz = X[v, u, 0], X[v, u, 1], X[v, u, 2]
    w = int(rpx)
    rr = rpx * rpx
    cnt = 0
    sx = sy = sz = 0.0
    sxx = sxy = sxz = syy = syz = szz = 0.0
    for dv in range(-w, w + 1):
        vv = v + dv
        if vv < 0 or vv >= H:
            continue
        for du in range(-w, w + 1):
            if dv * dv + du * du > rr:
                continue
            uu = u + du
            if uu < 0 or uu >= W or not region[vv, uu]:
                continue
            x, y, z = X[vv, uu, 0] - px, X[vv, uu, 1] - py, X[vv, uu, 2] - pz
            if x * x + y * y + z * z > r2:
                continue
            cnt += 1
            sx += x
            sy += y
            sz += z
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
    if cnt == 0:
        return 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    mx, my, mz = sx / cnt, sy / cnt, sz / cnt
    return (cnt, sxx / cnt - mx * mx, sxy / cnt - mx * my, sxz / cnt - mx * mz, syy / cnt - my * my,
            syz / cnt - my * mz, szz / cnt - mz * mz)


@njit(cache=True, nogil=True, parallel=True)
def pca_normals(X, region, pv, pu, fx, reach_mm, min_px, radius_mm, min_count):
    """Unit normals (N, 3), towards the camera, of the organised points ``X`` (H, W, 3) mm at the pixels (``pv``,
    ``pu``) (N,): the least-variance direction of the covariance of the ``region`` (H, W) pixels in a disk around
    the pixel -- of the radius that spans ``reach_mm`` at the pixel's depth, at least ``min_px`` -- that lie within
    ``radius_mm`` of it in 3-D; where that holds fewer than ``min_count`` of them (holes, sparse far depth), the disk
    that spans ``radius_mm``. A point-cloud normal from its neighbourhood (as a hybrid k-d tree search: the nearest
    few, farther out up to the radius where there are few), found in the image; ``min_px`` 3.1 holds 29 pixels.
    (0, 0, 0) with fewer than 3 neighbours."""
    n = pv.shape[0]
    out = np.zeros((n, 3))
    r2 = radius_mm * radius_mm
    for i in prange(n):
        v, u = pv[i], pu[i]
        px, py, pz = X[v, u, 0], X[v, u, 1], X[v, u, 2]
        rpx = max(reach_mm * fx / pz, min_px)
        m = _disk_moments(X, region, v, u, rpx, r2)
        wide = radius_mm * fx / pz
        if m[0] < min_count and wide > rpx:
            m = _disk_moments(X, region, v, u, wide, r2)
        if m[0] < 3:
            continue
        nx, ny, nz = _smallest_eigvec(m[1], m[2], m[3], m[4], m[5], m[6])
        if nx * px + ny * py + nz * pz > 0:  # towards the camera at the origin
            nx, ny, nz = -nx, -ny, -nz
        out[i, 0] = nx
        out[i, 1] = ny
        out[i, 2] = nz
    return out


@njit(cache=True, nogil=True)
def depth_normals(z, fx, fy, cx, cy, u0, v0):
    """``views.normal_map`` compiled: camera-frame unit normals (H, W, 3) of the depth ``z`` (H, W) float64 mm, whose
    top-left pixel is (``u0``, ``v0``) of the camera (fx, fy, cx, cy): the cross product of the central differences
    of the back-projected points along u and v, towards the camera; 0 on the border and wherever the pixel or one of
    its four neighbours has no depth (or the cross product vanishes)."""
    h, w = z.shape
    out = np.zeros((h, w, 3))
    for v in range(1, h - 1):
        for u in range(1, w - 1):
            if z[v, u] <= 0 or z[v, u + 1] <= 0 or z[v, u - 1] <= 0 or z[v + 1, u] <= 0 or z[v - 1, u] <= 0:
                continue
            # the back-projected neighbours, in numpy's order of operations (the same floats as normal_map)
            xr, yr, zr = (u + 1 + u0 - cx) * z[v, u + 1] / fx, (v + v0 - cy) * z[v, u + 1] / fy, z[v, u + 1]
            xl, yl, zl = (u - 1 + u0 - cx) * z[v, u - 1] / fx, (v + v0 - cy) * z[v, u - 1] / fy, z[v, u - 1]
            xd, yd, zd = (u + u0 - cx) * z[v + 1, u] / fx, (v + 1 + v0 - cy) * z[v + 1, u] / fy, z[v + 1, u]
            xu, yu, zu = (u + u0 - cx) * z[v - 1, u] / fx, (v - 1 + v0 - cy) * z[v - 1, u] / fy, z[v - 1, u]
            ax, ay, az = xr - xl, yr - yl, zr - zl
            bx, by, bz = xd - xu, yd - yu, zd - zu
            nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
            nn = np.sqrt(nx * nx + ny * ny + nz * nz)
            if nn <= 0:
                continue
            nx, ny, nz = nx / nn, ny / nn, nz / nn
            if nz > 0:  # towards the camera
                nx, ny, nz = -nx, -ny, -nz
            out[v, u, 0] = nx
            out[v, u, 1] = ny
            out[v, u, 2] = nz
    return out
