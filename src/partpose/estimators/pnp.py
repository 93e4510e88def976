"""PnP from voted keypoints: OpenCV EPnP / SQPnP inside RANSAC, then a refinement that weights each keypoint by
the inverse of its voting covariance (whitened reprojection residuals), as clean-pvnet's uncertainty PnP does."""

from __future__ import annotations

import numpy as np

from partpose.geometry.pose import Pose


def _project(rt: np.ndarray, pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    from partpose.geometry.rotations import axis_angle_to_rotmat

    R = axis_angle_to_rotmat(rt[:3])
    pc = pts @ R.T + rt[3:]
    z = np.maximum(pc[:, 2:3], 1e-3)
    uv = pc[:, :2] / z
    return uv @ K[:2, :2].T + K[:2, 2]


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
                                             iterationsCount=100, confidence=0.999)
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
        from scipy.optimize import least_squares

        W = whitening(cov[inl], min_var) if cov is not None else np.broadcast_to(np.eye(2), (len(inl), 2, 2))
        P, U = kp3d[inl], kp2d[inl]

        def resid(x):
            r = _project(x, P, K) - U
            return np.einsum("nij,nj->ni", W, r).reshape(-1)

        try:
            sol = least_squares(resid, rt, method="lm" if 2 * len(inl) >= 6 else "trf", max_nfev=200)
            if np.all(np.isfinite(sol.x)) and sol.x[5] > 0:
                rt = sol.x
        except (ValueError, np.linalg.LinAlgError):
            pass
    err = np.linalg.norm(_project(rt, kp3d, K) - kp2d, axis=1)
    pose = Pose.from_rvec_tvec(rt[:3], rt[3:])
    return pose, {"inliers": inl, "reproj_px": float(err[inl].mean()), "reproj_all_px": err}
