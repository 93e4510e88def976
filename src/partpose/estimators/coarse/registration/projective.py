"""Projective point-to-plane ICP against the organised depth image, and the per-view visibility of a model's ICP
points -- the mask-free pipeline's fast refinement.

Correspondences are searched in the image, not in a 3-D tree: a model point projects to a pixel and is paired with
the nearest observed point in a window around it, as the depth modality of "Iterative Corresponding Geometry"
(Stoiber, Elsayed, Reichert, Steidle, Lee and Triebel, CVPR 2022) does; the pose update is Gauss-Newton on the
point-to-plane residual (Chen and Medioni, "Object Modelling by Registration of Multiple Range Images") with a Tukey
kernel. Which model points the camera sees comes from a z-buffer of the points themselves (``visible``) instead of
a visibility render per round. All mm, camera frame; poses are ``cam_from_obj``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def _rodrigues(w):
    th = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    R = np.eye(3)
    if th < 1e-12:
        return R
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return R + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)


@njit(cache=True, nogil=True)
def icp(P, Nm, R0, t0, X, Nx, fx, fy, cx, cy, centre_mm, radius_mm, dists_mm, iters, tukey_factor, window_px,
        stride_px):
    """Point-to-plane ICP of the model points ``P`` (n, 3) mm, object frame, with normals ``Nm`` from the pose
    (``R0``, ``t0``) against the organised observed points ``X`` (H, W, 3) mm (z = 0: none) with normals ``Nx``.

    Per stage ``s``: ``iters[s]`` Gauss-Newton steps, pairs farther than ``dists_mm[s]`` dropped, Tukey width
    ``tukey_factor`` x that. A model point is paired with the nearest observed point among the pixels within
    ``window_px[s]`` (every ``stride_px[s]``-th) of its projection and within ``radius_mm`` of ``centre_mm``; it is left
    out when its normal turns away from the camera (``P`` holds the points ``visible`` found: occluders are left
    out there). Returns (R, t, pairs of the last step)."""
    H, W = X.shape[0], X.shape[1]
    R = R0.copy()
    t = t0.copy()
    n = P.shape[0]
    r2max = radius_mm * radius_mm
    pairs = 0
    for s in range(dists_mm.shape[0]):
        dmax = dists_mm[s]
        c = tukey_factor * dmax
        win, step = window_px[s], stride_px[s]
        for _ in range(iters[s]):
            A = np.zeros((6, 6))
            b = np.zeros(6)
            pairs = 0
            for i in range(n):
                qx = R[0, 0] * P[i, 0] + R[0, 1] * P[i, 1] + R[0, 2] * P[i, 2] + t[0]
                qy = R[1, 0] * P[i, 0] + R[1, 1] * P[i, 1] + R[1, 2] * P[i, 2] + t[1]
                qz = R[2, 0] * P[i, 0] + R[2, 1] * P[i, 1] + R[2, 2] * P[i, 2] + t[2]
                if qz <= 1.0:
                    continue
                mx = R[0, 0] * Nm[i, 0] + R[0, 1] * Nm[i, 1] + R[0, 2] * Nm[i, 2]
                my = R[1, 0] * Nm[i, 0] + R[1, 1] * Nm[i, 1] + R[1, 2] * Nm[i, 2]
                mz = R[2, 0] * Nm[i, 0] + R[2, 1] * Nm[i, 1] + R[2, 2] * Nm[i, 2]
                if mx * qx + my * qy + mz * qz > 0:  # faces away from the camera at this pose
                    continue
                u = int(fx * qx / qz + cx + 0.5)
                v = int(fy * qy / qz + cy + 0.5)
                if u < 0 or v < 0 or u >= W or v >= H:
                    continue
                best = dmax * dmax
                bu = -1
                bv = -1
                for dv in range(-win, win + 1, step):
                    vv = v + dv
                    if vv < 0 or vv >= H:
                        continue
                    for du in range(-win, win + 1, step):
                        uu = u + du
                        if uu < 0 or uu >= W or X[vv, uu, 2] <= 0:
                            continue
                        ex, ey, ez = X[vv, uu, 0] - qx, X[vv, uu, 1] - qy, X[vv, uu, 2] - qz
                        e2 = ex * ex + ey * ey + ez * ez
                        if e2 < best:
                            best = e2
                            bu = uu
                            bv = vv
                if bu < 0:
                    continue
                ox, oy, oz = X[bv, bu, 0], X[bv, bu, 1], X[bv, bu, 2]
                gx, gy, gz = ox - centre_mm[0], oy - centre_mm[1], oz - centre_mm[2]
                if gx * gx + gy * gy + gz * gz > r2max:
                    continue
                nx, ny, nz = Nx[bv, bu, 0], Nx[bv, bu, 1], Nx[bv, bu, 2]
                if nx == 0.0 and ny == 0.0 and nz == 0.0:
                    continue
                r = nx * (qx - ox) + ny * (qy - oy) + nz * (qz - oz)
                w = 1.0
                if c > 0:
                    if abs(r) >= c:
                        continue
                    w = (1.0 - (r / c) ** 2) ** 2
                # d r / d(omega, v) for q' = q + omega x q + v: [q x n, n]
                J0, J1, J2 = qy * nz - qz * ny, qz * nx - qx * nz, qx * ny - qy * nx
                J = (J0, J1, J2, nx, ny, nz)
                for a in range(6):
                    b[a] -= w * J[a] * r
                    for e in range(a, 6):
                        A[a, e] += w * J[a] * J[e]
                pairs += 1
            if pairs < 6:
                return R, t, pairs
            for a in range(6):
                for e in range(a):
                    A[a, e] = A[e, a]
                A[a, a] += 1e-6
            x = np.linalg.solve(A, b)
            dR = _rodrigues(x[:3])
            R = dR @ R
            t = dR @ t + x[3:]
            # converged: the step turns by < 0.01 degrees and moves by < 0.01 mm
            if x[0] * x[0] + x[1] * x[1] + x[2] * x[2] < 3e-8 and x[3] * x[3] + x[4] * x[4] + x[5] * x[5] < 1e-4:
                break
    return R, t, pairs


@njit(cache=True, nogil=True)
def point_score(P, Nm, R, t, depth, Nx, fx, fy, cx, cy, tau_mm, cos_normal):
    """Render-free agreement of the model points ``P`` (n, 3) with normals ``Nm`` seen at (R, t) with the observed
    ``depth`` (H, W) mm and its normals ``Nx`` (H, W, 3): (inliers -- within ``tau_mm`` and, where the observed
    normal is defined, turned by less than arccos(``cos_normal``) --, free-space violations (observed farther by
    more than ``tau_mm``), points with a measurement) -- the pre-score before the rendered score."""
    H, W = depth.shape
    inl = 0
    viol = 0
    meas = 0
    for i in range(P.shape[0]):
        qx = R[0, 0] * P[i, 0] + R[0, 1] * P[i, 1] + R[0, 2] * P[i, 2] + t[0]
        qy = R[1, 0] * P[i, 0] + R[1, 1] * P[i, 1] + R[1, 2] * P[i, 2] + t[1]
        qz = R[2, 0] * P[i, 0] + R[2, 1] * P[i, 1] + R[2, 2] * P[i, 2] + t[2]
        if qz <= 1.0:
            continue
        u = int(fx * qx / qz + cx + 0.5)
        v = int(fy * qy / qz + cy + 0.5)
        if u < 0 or v < 0 or u >= W or v >= H:
            continue
        z = depth[v, u]
        if z <= 0:
            continue
        meas += 1
        if abs(z - qz) < tau_mm:
            nx, ny, nz = Nx[v, u, 0], Nx[v, u, 1], Nx[v, u, 2]
            if nx == 0.0 and ny == 0.0 and nz == 0.0:
                inl += 1
            else:
                mx = R[0, 0] * Nm[i, 0] + R[0, 1] * Nm[i, 1] + R[0, 2] * Nm[i, 2]
                my = R[1, 0] * Nm[i, 0] + R[1, 1] * Nm[i, 1] + R[1, 2] * Nm[i, 2]
                mz = R[2, 0] * Nm[i, 0] + R[2, 1] * Nm[i, 1] + R[2, 2] * Nm[i, 2]
                if mx * nx + my * ny + mz * nz > cos_normal:
                    inl += 1
        elif z > qz + tau_mm:
            viol += 1
    return inl, viol, meas



@njit(cache=True, nogil=True, parallel=True)
def icp_batch(P, Nm, start, R0, t0, X, Nx, fx, fy, cx, cy, centres_mm, radius_mm, dists_mm, iters, tukey_factor,
              window_px, stride_px):
    """``icp`` of K hypotheses in parallel threads: hypothesis ``k`` with the model points ``P[start[k]:start[k +
    1]]`` (and ``Nm``), its start pose ``R0[k]`` (K, 3, 3), ``t0[k]`` (K, 3), its ``centres_mm[k]`` and windows
    ``window_px[k]`` / ``stride_px[k]`` (K, S). Returns R (K, 3, 3), t (K, 3), pairs (K,) -- each what ``icp`` returns
    for that hypothesis alone."""
    K = R0.shape[0]
    R = np.empty((K, 3, 3))
    t = np.empty((K, 3))
    pairs = np.zeros(K, np.int64)
    for k in prange(K):
        a, b = start[k], start[k + 1]
        Rk, tk, nk = icp(P[a:b], Nm[a:b], R0[k], t0[k], X, Nx, fx, fy, cx, cy, centres_mm[k], radius_mm, dists_mm,
                         iters, tukey_factor, window_px[k], stride_px[k])
        R[k] = Rk
        t[k] = tk
        pairs[k] = nk
    return R, t, pairs


@njit(cache=True, nogil=True)
def visible(P, Nm, R, t, depth, fx, fy, cx, cy, cell_px, self_tol_mm, occl_tau_mm):
    """(n,) bool: the model points ``P`` (n, 3) with normals ``Nm`` that the camera sees at (R, t) -- facing it and
    not behind the model's own nearer points in a z-buffer of ``cell_px`` cells (the points splatted; a point is
    hidden more than ``self_tol_mm`` behind the nearest) -- the render-free stand-in for a visibility render. With
    ``occl_tau_mm`` > 0, the points behind a nearer observed surface of ``depth`` (H, W) mm (an occluder) are left
    out too, unless that would leave fewer than max(6, 20 %) of them (then the occluder is more likely the model
    itself being wrong)."""
    H, W = depth.shape
    n = P.shape[0]
    gw = int(W / cell_px) + 1
    gh = int(H / cell_px) + 1
    zbuf = np.full((gh, gw), np.inf)
    q = np.empty((n, 3))
    cell = np.full(n, -1, np.int64)
    pix = np.full(n, -1, np.int64)
    for i in range(n):
        qx = R[0, 0] * P[i, 0] + R[0, 1] * P[i, 1] + R[0, 2] * P[i, 2] + t[0]
        qy = R[1, 0] * P[i, 0] + R[1, 1] * P[i, 1] + R[1, 2] * P[i, 2] + t[1]
        qz = R[2, 0] * P[i, 0] + R[2, 1] * P[i, 1] + R[2, 2] * P[i, 2] + t[2]
        q[i, 0], q[i, 1], q[i, 2] = qx, qy, qz
        if qz <= 1.0:
            continue
        fu = fx * qx / qz + cx
        fv = fy * qy / qz + cy
        if fu < 0 or fv < 0 or fu >= W or fv >= H:
            continue
        gu, gv = int(fu / cell_px), int(fv / cell_px)
        cell[i] = gv * gw + gu
        pix[i] = int(fv + 0.5 if fv + 0.5 < H else fv) * W + int(fu + 0.5 if fu + 0.5 < W else fu)
        if qz < zbuf[gv, gu]:
            zbuf[gv, gu] = qz
    vis = np.zeros(n, np.bool_)
    n_vis = 0
    for i in range(n):
        if cell[i] < 0:
            continue
        mx = R[0, 0] * Nm[i, 0] + R[0, 1] * Nm[i, 1] + R[0, 2] * Nm[i, 2]
        my = R[1, 0] * Nm[i, 0] + R[1, 1] * Nm[i, 1] + R[1, 2] * Nm[i, 2]
        mz = R[2, 0] * Nm[i, 0] + R[2, 1] * Nm[i, 1] + R[2, 2] * Nm[i, 2]
        if mx * q[i, 0] + my * q[i, 1] + mz * q[i, 2] >= 0:
            continue
        if q[i, 2] > zbuf[cell[i] // gw, cell[i] % gw] + self_tol_mm:
            continue
        vis[i] = True
        n_vis += 1
    if occl_tau_mm > 0:
        occ = np.zeros(n, np.bool_)
        n_occ = 0
        for i in range(n):
            if vis[i]:
                z = depth[pix[i] // W, pix[i] % W]
                if z > 0 and z < q[i, 2] - occl_tau_mm:
                    occ[i] = True
                    n_occ += 1
        if n_vis - n_occ >= max(6, 0.2 * n_vis):
            for i in range(n):
                if occ[i]:
                    vis[i] = False
    return vis


@njit(cache=True, nogil=True)
def point_scores(P, Nm, Rs, ts, depth, Nx, fx, fy, cx, cy, cells_px, self_tol_mm, tau_mm, cos_normal):
    """``point_score`` of the points ``visible`` at each of K poses (``Rs`` (K, 3, 3), ``ts`` (K, 3); z-buffer cell
    ``cells_px[k]``, no occluder test) in one call: (K, 3) int64 rows (inliers, violations, points seen) -- the same
    numbers as the two kernels called pose by pose from Python."""
    K = Rs.shape[0]
    out = np.zeros((K, 3), np.int64)
    for k in range(K):
        vis = visible(P, Nm, Rs[k], ts[k], depth, fx, fy, cx, cy, cells_px[k], self_tol_mm, 0.0)
        idx = np.flatnonzero(vis)
        if len(idx) == 0:
            continue
        inl, viol, _ = point_score(P[idx], Nm[idx], Rs[k], ts[k], depth, Nx, fx, fy, cx, cy, tau_mm, cos_normal)
        out[k, 0] = inl
        out[k, 1] = viol
        out[k, 2] = len(idx)
    return out


def compile_kernels() -> None:
    """Run every compiled loop of the mask-free path once on tiny inputs, so that numba compiles them into its
    on-disk cache now (``scripts/setup.sh``) rather than in a user's first estimate (~10 s)."""
    from partpose.estimators.coarse.registration.ppf import PpfConfig, PpfModel, cluster_poses
    from partpose.estimators.coarse.registration.scene_kernels import depth_normals, pca_normals, tukey_plane_moments
    from partpose.estimators.common.contour_kernels import contour_moments

    rng = np.random.default_rng(0)
    P = rng.normal(size=(40, 3)) * 20.0
    N = P / np.linalg.norm(P, axis=1, keepdims=True)
    pm = PpfModel(P, N, 80.0, PpfConfig())
    cluster_poses(pm.match_arrays(P + [0.0, 0.0, 500.0], N), 80.0)
    depth = np.full((8, 8), 500.0)
    X = np.zeros((8, 8, 3))
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    icp(P, N, R, t, X, X, 10.0, 10.0, 4.0, 4.0, t, 100.0, np.array([5.0]), np.array([2]), 1.0, np.array([2]),
        np.array([1]))
    icp_batch(P, N, np.array([0, 20, 40]), np.stack([R, R]), np.stack([t, t]), X, X, 10.0, 10.0, 4.0, 4.0,
              np.stack([t, t]), 100.0, np.array([5.0]), np.array([2]), 1.0, np.array([[2], [2]]), np.array([[1], [1]]))
    point_score(P, N, R, t, depth, X, 10.0, 10.0, 4.0, 4.0, 5.0, 0.5)
    point_scores(P, N, np.stack([R, R]), np.stack([t, t]), depth, X, 10.0, 10.0, 4.0, 4.0, np.array([2.0, 2.0]), 5.0, 5.0, 0.5)
    visible(P, N, R, t, depth, 10.0, 10.0, 4.0, 4.0, 2.0, 5.0, 5.0)
    tukey_plane_moments(P, np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.0, 10.0)
    X[..., 2] = 500.0
    pca_normals(X, np.ones((8, 8), np.bool_), np.array([4]), np.array([4]), 10.0, 6.0, 3.1, 10.0, 15)
    depth_normals(depth, 10.0, 10.0, 4.0, 4.0, 0.0, 0.0)
    contour_moments(np.full((2, 4), 0.5), np.full((3, 4), 0.5), np.arange(3.0))  # the refine stage's line model
