"""The compiled mask-free path: PPF features and votes against closed forms and a brute-force count, projective
ICP recovering a known pose, no confident pose without the part, and the mesh cache."""

import numpy as np
import pytest
from reg_helpers import DictCatalog, l_part

from partpose.estimators.base import Observation
from partpose.estimators.coarse.registration import MaskFreeConfig, RegistrationConfig, RegistrationEstimator
from partpose.estimators.coarse.registration.ppf import PpfConfig, PpfModel, _align_to_x, _features
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import rotation_angle_deg
from partpose.synth.depth_scenes import NoiseConfig, make_scene
from partpose.synth.sampling import random_rotation


def test_ppf_feature_and_key_closed_form():
    # n1 = +z, d along +x (|d| = 25 mm), n2 = +x: angles 90, 0, 90 degrees
    p1, n1 = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    p2, n2 = np.array([[25.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    key, dn = _features(p1, n1, p2, n2, d_step=10.0, a_bins=15)
    # dist bin 2, angle bins: 90 deg -> 7, 0 deg -> 0, 90 deg -> 7
    assert dn[0] == pytest.approx(25.0) and key[0] == ((2 * 15 + 7) * 15 + 0) * 15 + 7
    R, t = _align_to_x(np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert np.allclose(R[0] @ [0.0, 1.0, 0.0], [1, 0, 0]) and np.allclose(R[0] @ [1.0, 2.0, 3.0] + t[0], 0)


def _brute_votes(pm: PpfModel, S, N, refs):
    """The accumulator peak of each reference by plain Python loops over every scene pair and model pair."""
    c = pm.config
    Rs, ts = _align_to_x(S[refs], N[refs])
    out = []
    for k, s in enumerate(refs):
        acc = np.zeros(len(pm.points) * c.alpha_bins, np.int64)
        for j in range(len(S)):
            if j == s or np.linalg.norm(S[j] - S[s]) > c.max_dist_frac_d * pm.diameter:
                continue
            key, _ = _features(S[s : s + 1], N[s : s + 1], S[j : j + 1], N[j : j + 1], pm.d_step, c.angle_bins)
            u = Rs[k] @ S[j] + ts[k]
            a_s = np.arctan2(-u[2], u[1])
            for b in np.flatnonzero(pm.keys == key[0]):
                ab = int(np.mod(pm.alpha[b] - a_s, 2 * np.pi) / (2 * np.pi) * c.alpha_bins) % c.alpha_bins
                acc[pm.ref[b] * c.alpha_bins + ab] += 1
        out.append(int(acc.max()))
    return out


def test_compiled_votes_equal_a_brute_force_count():
    part = l_part()
    pts, nrm = part.sample_surface(400, seed=1)
    pm = PpfModel(pts[:120], nrm[:120], part.diameter, PpfConfig(dist_step_frac_d=0.1, model_voxel_frac_d=0.1))
    gt = Pose(random_rotation(np.random.default_rng(3)), np.array([5.0, -8.0, 500.0]))
    S, N = gt.apply(pts[120:260]), nrm[120:260] @ gt.R.T
    R, t, votes = pm.match_arrays(S, N)  # ref_step 4: references 0, 4, 8, ...
    brute = _brute_votes(pm, S, N, np.arange(0, len(S), 4))
    assert len(votes) > 0 and sorted(votes.tolist(), reverse=True) == sorted([v for v in brute if v >= 3], reverse=True)


@pytest.fixture(scope="module")
def scene_and_est():
    part = l_part(rgb=(200, 60, 40))
    est = RegistrationEstimator(DictCatalog({1: part}), RegistrationConfig(maskfree=MaskFreeConfig(refs=400)))
    sc = make_scene([part], np.random.default_rng(5), n_objects=1, distance_mm=600, spread_mm=30,
                    noise=NoiseConfig(sigma_mm=0.0, dropout=0.0, edge_dropout=0.0))
    return part, est, sc


def _frame(scene_and_est):
    """(mask-free pipeline, the noise-free frame, its search region, the GT pose) of the fixture."""
    _, est, sc = scene_and_est
    frame = Observation(None, sc.camera, sc.depth)
    return est.maskfree, frame, est.maskfree.scene(frame, 200.0), sc.poses[0]


def test_projective_icp_recovers_a_known_pose_to_1mm_and_half_a_degree(scene_and_est):
    mf, frame, scene, gt = _frame(scene_and_est)
    rng = np.random.default_rng(0)
    starts = []
    for _ in range(4):  # 6 degrees and 8 mm off
        w = rng.normal(size=3)
        w *= np.radians(6.0) / np.linalg.norm(w)
        from scipy.spatial.transform import Rotation

        starts.append(Pose(Rotation.from_rotvec(w).as_matrix() @ gt.R, gt.t + rng.normal(size=3) * 8 / np.sqrt(3)))
    out = mf.refine_fast(frame, 1, scene, starts)
    assert len(out) == 4
    for p, pscore in out:
        assert np.linalg.norm(p.t - gt.t) < 1.0 and rotation_angle_deg(p.R, gt.R) < 0.5
        assert pscore > 0.5
    # the whole mask-free search on the same noise-free frame
    res = scene_and_est[1].estimate(frame)
    assert np.linalg.norm(res.poses[0].t - gt.t) < 1.0 and rotation_angle_deg(res.poses[0].R, gt.R) < 0.5


def test_batched_projective_icp_equals_one_hypothesis_at_a_time(scene_and_est):
    """``icp_batch`` (hypotheses in parallel threads, each with its own point subset and windows) returns for each
    exactly what ``icp`` returns for it alone."""
    from partpose.estimators.coarse.registration.projective import icp, icp_batch

    mf, frame, scene, gt = _frame(scene_and_est)
    md = mf.models.get(1)
    K = frame.camera.K
    rng = np.random.default_rng(1)
    poses, subsets = [], []
    for k in range(5):
        poses.append(Pose(gt.R, gt.t + rng.normal(size=3) * 6.0))
        subsets.append(np.sort(rng.choice(len(md.point_set.points), 50 + 40 * k, replace=False)))
    dists, iters = np.array([8.0, 4.0]), np.array([5, 5])
    win = np.array([[6, 4]] * 5) - np.arange(5)[:, None] % 2
    step = np.array([[2, 1]] * 5)
    P, N = md.point_set.points, md.point_set.normals
    start = np.concatenate([[0], np.cumsum([len(i) for i in subsets])])
    allidx = np.concatenate(subsets)
    R, t, n = icp_batch(P[allidx], N[allidx], start, np.stack([p.R for p in poses]), np.stack([p.t for p in poses]),
                        scene.organised, scene.normals64, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                        np.stack([p.t for p in poses]), 150.0, dists, iters, 1.0, win, step)
    assert R.shape == (5, 3, 3) and (n >= 6).all()
    for k, (p, idx) in enumerate(zip(poses, subsets)):
        Rk, tk, nk = icp(P[idx], N[idx], p.R, p.t, scene.organised, scene.normals64, K[0, 0], K[1, 1], K[0, 2],
                         K[1, 2], p.t, 150.0, dists, iters, 1.0, win[k], step[k])
        assert np.array_equal(R[k], Rk) and np.array_equal(t[k], tk) and n[k] == nk
        assert np.linalg.norm(tk - p.t) > 0.1  # each one moved


def _point_score_one(mf, scene, pose):
    """The pre-score of one pose from Python, kernel by kernel (the reference for the batched call)."""
    from partpose.estimators.coarse.registration.projective import point_score

    md = mf.models.get(1)
    idx = mf.seen(scene, 1, pose)
    if len(idx) == 0:
        return 0.0
    K, c = scene.observation.camera.K, mf.config
    inl, viol, _ = point_score(md.point_set.points[idx], md.point_set.normals[idx], pose.R, pose.t, scene.depth64,
                               scene.normals64, K[0, 0], K[1, 1], K[0, 2], K[1, 2], c.score.tau(md.model.diameter),
                               float(np.cos(np.radians(c.score.normal_deg))))
    s = (inl / max(inl + viol, 1)) ** c.score.fit_power * inl / len(idx)
    return s * mf.support_plausibility(1, pose, scene.plane) if scene.plane is not None else s


def test_batched_point_scores_equal_one_pose_at_a_time(scene_and_est):
    """``MaskFreePipeline.point_scores`` (one compiled call for K poses) gives each pose exactly what the two kernels
    called for it alone give (``seen`` + ``projective.point_score``, the pre-score before session 12); the GT scores
    high, a pose 30 mm off low, one behind the camera 0."""
    mf, frame, scene, gt = _frame(scene_and_est)
    rng = np.random.default_rng(2)
    poses = [gt] + [Pose(gt.R, gt.t + rng.normal(size=3) * 10.0) for _ in range(4)]
    poses += [Pose(gt.R, gt.t + np.array([30.0, 0.0, 0.0])), Pose(gt.R, -gt.t)]
    got = mf.point_scores(scene, 1, poses)
    want = [_point_score_one(mf, scene, p) for p in poses]
    assert len(got) == 7 and got == want
    assert got[0] > 0.5 and got[5] < 0.5 * got[0] and got[6] == 0.0
    assert mf.point_scores(scene, 1, []) == []


def test_a_scene_without_the_part_gives_no_confident_pose(scene_and_est):
    part, est, _ = scene_and_est
    other = l_part(2)
    # a table with balls (90 mm) and nothing of the catalogued part
    import trimesh

    from partpose.data.catalog import ObjectModel, compute_model_info

    ball = trimesh.creation.icosphere(3, radius=45.0)
    v = np.asarray(ball.vertices, np.float32)
    clutter = ObjectModel(9, v, np.asarray(ball.faces, np.int32), np.asarray(ball.vertex_normals, np.float32),
                          info=compute_model_info(v))
    sc = make_scene([clutter], np.random.default_rng(2), n_objects=2, distance_mm=600, spread_mm=60,
                    noise=NoiseConfig(sigma_mm=1.0))
    res = est.estimate(Observation(None, sc.camera, sc.depth))
    assert res.obj_ids == [1] and res.scores[0] < 0.3  # the part's best guess explains little of the scene
    assert other.obj_id == 2


def test_mesh_cache_is_keyed_by_content_and_rebuilt_when_damaged(tmp_path, monkeypatch):
    import trimesh

    from partpose.data.catalog import load_mesh

    monkeypatch.setenv("PARTPOSE_CACHE", str(tmp_path / "cache"))
    f = tmp_path / "obj_000001.ply"
    trimesh.creation.box((40, 30, 20)).export(f)
    a = load_mesh(f, 1)
    cached = list((tmp_path / "cache" / "meshes").glob("obj_000001.mesh-*.npz"))
    assert len(cached) == 1 and a.diameter == pytest.approx(np.sqrt(40**2 + 30**2 + 20**2))
    assert np.array_equal(load_mesh(f, 1).vertices, a.vertices)
    cached[0].write_bytes(b"not an npz")  # damaged: parsed again, and the cache rewritten
    b = load_mesh(f, 1)
    assert np.array_equal(b.vertices, a.vertices) and np.load(cached[0])["vertices"].shape == a.vertices.shape
    trimesh.creation.box((80, 30, 20)).export(f)  # a changed model file: a new key, the new mesh
    c = load_mesh(f, 1)
    assert c.diameter == pytest.approx(np.sqrt(80**2 + 30**2 + 20**2))
    assert len(list((tmp_path / "cache" / "meshes").glob("obj_000001.mesh-*.npz"))) == 2
