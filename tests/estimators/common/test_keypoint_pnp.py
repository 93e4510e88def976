import numpy as np

from partpose.estimators.common.pnp import solve_pnp, whitening
from partpose.geometry.camera import project
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat, rotation_angle_deg

K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    kp3d = rng.uniform(-50, 50, (9, 3))
    kp3d[-1] = 0
    pose = Pose(axis_angle_to_rotmat(rng.normal(0, 1, 3)), np.array([20.0, -30.0, 700.0]))
    return kp3d, pose, project(pose.apply(kp3d), K)


def test_pnp_recovers_known_pose():
    kp3d, pose, uv = _scene()
    for method in ("epnp", "sqpnp"):
        est, info = solve_pnp(kp3d, uv, K, cov=np.broadcast_to(np.eye(2), (9, 2, 2)), method=method)
        assert rotation_angle_deg(est.R, pose.R) < 1e-3
        assert np.allclose(est.t, pose.t, atol=1e-2)
        assert info["reproj_px"] < 1e-3


def test_covariance_weighting_downweights_noisy_keypoints():
    kp3d, pose, uv = _scene(1)
    rng = np.random.default_rng(3)
    noisy = uv.copy()
    cov = np.broadcast_to(0.05 * np.eye(2), (9, 2, 2)).copy()
    bad = [0, 3]
    noisy[bad] += rng.normal(0, 6.0, (2, 2))  # within the RANSAC threshold, so they stay inliers
    cov[bad] = 36.0 * np.eye(2)
    noisy += rng.normal(0, 0.2, noisy.shape)
    w, _ = solve_pnp(kp3d, noisy, K, cov=cov, min_var=0.01)
    u, _ = solve_pnp(kp3d, noisy, K, cov=None)
    ew = np.linalg.norm(w.t - pose.t) + rotation_angle_deg(w.R, pose.R)
    eu = np.linalg.norm(u.t - pose.t) + rotation_angle_deg(u.R, pose.R)
    assert ew < eu


def test_pnp_rejects_outlier_keypoint():
    kp3d, pose, uv = _scene(2)
    uv = uv.copy()
    uv[2] += 80.0
    est, info = solve_pnp(kp3d, uv, K)
    assert 2 not in set(info["inliers"].tolist())
    assert rotation_angle_deg(est.R, pose.R) < 0.05


def test_whitening():
    cov = np.array([[[4.0, 1.0], [1.0, 2.0]]])
    W = whitening(cov, min_var=0.0)
    assert np.allclose(W[0].T @ W[0], np.linalg.inv(cov[0]))
