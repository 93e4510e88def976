"""PnP from voted keypoints: OpenCV EPnP / SQPnP inside RANSAC, then a refinement that weights each keypoint by
the inverse of its voting covariance (whitened reprojection residuals), as clean-pvnet's uncertainty PnP does."""

from __future__ import annotations

import numpy as np

from partpose.geometry.pose import Pose


def _rodrigues(r: np.ndarray) -> np.ndarray:
    """(M, 3) rotation vectors -> (M, 3, 3)."""
    th = np.linalg.norm(r, axis=1)
    k = r / np.maximum(th, 1e-12)[:, None]
    Kx = np.zeros((len(r), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - np.swapaxes(Kx, 1, 2)
    s, c = np.sin(th)[:, None, None], (1 - np.cos(th))[:, None, None]
    return np.eye(3) + s * Kx + c * (Kx @ Kx)


def _project_batch(x: np.ndarray, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """x (M, 6) = (rvec, tvec) -> pixels (M, N, 2)."""
    R = _rodrigues(x[:, :3])
    pc = np.einsum("mij,nj->mni", R, pts) + x[:, None, 3:]
    uv = pc[..., :2] / np.maximum(pc[..., 2:3], 1e-3)
    return uv @ K[:2, :2].T + K[:2, 2]


def _project(rt: np.ndarray, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    return _project_batch(np.asarray(rt, dtype=np.float64)[None], pts, K)[0]


def refine_weighted(rt: np.ndarray, pts: np.ndarray, uv: np.ndarray, K: np.ndarray, W: np.ndarray,
                    iters: int = 15) -> np.ndarray:
    """Levenberg-Marquardt on whitened reprojection residuals ``W_i (proj_i(x) - uv_i)``; forward-difference
    Jacobian evaluated for all 6 parameters in one vectorised projection."""
    x = np.asarray(rt, dtype=np.float64).copy()
    eps = np.array([1e-6, 1e-6, 1e-6, 1e-3, 1e-3, 1e-3])

    def res(X):
        r = _project_batch(X, pts, K) - uv  # (M, N, 2)
        return np.einsum("nij,mnj->mni", W, r).reshape(len(X), -1)

    lam = 1e-3
    r0 = res(x[None])[0]
    cost = float(r0 @ r0)
    for _ in range(iters):
        X = np.repeat(x[None], 6, axis=0) + np.diag(eps)
        J = ((res(X) - r0[None]) / eps[:, None]).T  # (2N, 6)
        A = J.T @ J
        g = J.T @ r0
        improved = False
        for _ in range(6):
            try:
                dx = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-9), g)
            except np.linalg.LinAlgError:
                break
            xn = x + dx
            rn = res(xn[None])[0]
            cn = float(rn @ rn)
            if np.isfinite(cn) and cn < cost:
                x, r0, cost, lam = xn, rn, cn, max(lam / 10, 1e-7)
                improved = True
                break
            lam *= 10
        if not improved or np.abs(dx).max() < 1e-8:
            break
    return x


def whitening(cov: np.ndarray, min_var: float = 1.0, max_var: float = 1e8) -> np.ndarray:
    """(N, 2, 2) covariances -> (N, 2, 2) matrices W with W^T W = (cov + min_var I)^-1 (eigenvalues clamped to
    [min_var, max_var]; non-finite covariances count as max_var)."""
    c = np.asarray(cov, dtype=np.float64)
    c = np.where(np.isfinite(c), c, 0.0)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    ev, V = np.linalg.eigh(c)
    ev = np.clip(ev + min_var, min_var, max_var)
    return np.swapaxes(V, 1, 2) / np.sqrt(ev)[..., None]


def solve_pnp(kp3d, kp2d, K, cov=None, dist=None, method: str = "epnp", reproj_px: float = 8.0,
              refine: bool = True, min_var: float = 1.0) -> tuple[Pose | None, dict]:
    """Object keypoints (N, 3) mm and their pixels (N, 2) -> ``cam_from_obj`` Pose (or None) and info
    (``inliers`` indices, ``reproj_px`` mean reprojection error on the inliers)."""
    import cv2

    kp3d = np.ascontiguousarray(np.asarray(kp3d, dtype=np.float64).reshape(-1, 3))
    kp2d = np.ascontiguousarray(np.asarray(kp2d, dtype=np.float64).reshape(-1, 2))
    K = np.asarray(K, dtype=np.float64)
    dist = np.zeros(0) if dist is None else np.asarray(dist, dtype=np.float64)
    if len(kp3d) < 4 or not np.all(np.isfinite(kp2d)):
        return None, {"inliers": np.zeros(0, int), "reproj_px": float("inf")}
    if dist.size and np.any(dist != 0):
        kp2d = cv2.undistortPoints(kp2d.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    flag = {"epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP}[method]
    ok, rvec, tvec, inl = cv2.solvePnPRansac(kp3d, kp2d, K, None, flags=flag, reprojectionError=reproj_px,
                                             iterationsCount=60, confidence=0.999)
    if not ok or inl is None or len(inl) < 4:
        ok, rvec, tvec = cv2.solvePnP(kp3d, kp2d, K, None, flags=cv2.SOLVEPNP_SQPNP)
        inl = np.arange(len(kp3d)).reshape(-1, 1)
        if not ok:
            return None, {"inliers": np.zeros(0, int), "reproj_px": float("inf")}
    inl = inl.reshape(-1)
    rt = np.concatenate([rvec.reshape(3), tvec.reshape(3)])
    if rt[5] <= 0:  # behind the camera: retry on all points with SQPnP
        ok, rvec, tvec = cv2.solvePnP(kp3d, kp2d, K, None, flags=cv2.SOLVEPNP_SQPNP)
        rt = np.concatenate([rvec.reshape(3), tvec.reshape(3)])
        inl = np.arange(len(kp3d))
    if refine and len(inl) >= 4:
        W = whitening(cov[inl], min_var) if cov is not None else np.broadcast_to(np.eye(2), (len(inl), 2, 2))
        sol = refine_weighted(rt, kp3d[inl], kp2d[inl], K, W)
        if np.all(np.isfinite(sol)) and sol[5] > 0:
            rt = sol
    err = np.linalg.norm(_project(rt, kp3d, K) - kp2d, axis=1)
    pose = Pose.from_rvec_tvec(rt[:3], rt[3:])
    return pose, {"inliers": inl, "reproj_px": float(err[inl].mean()), "reproj_all_px": err}
