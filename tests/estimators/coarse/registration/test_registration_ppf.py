"""Mask-free registration: PPF voting + pose clustering, colour agreement, Observation input."""

import numpy as np
import pytest
from reg_helpers import DictCatalog, add_error, l_part

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.coarse.registration import (
    MaskedConfig,
    MaskFreeConfig,
    RegistrationConfig,
    RegistrationEstimator,
    ViewSelectionConfig,
    mask_detections,
)
from partpose.estimators.coarse.registration.ppf import PpfConfig, PpfModel, cluster_poses
from partpose.geometry.pose import Pose
from partpose.synth.depth_scenes import NoiseConfig, make_scene
from partpose.synth.sampling import random_rotation


@pytest.fixture(scope="module")
def part_est():
    part = l_part(rgb=(200, 60, 40))
    cfg = RegistrationConfig(masked=MaskedConfig(views=ViewSelectionConfig(n_views=30, n_inplane=6)),
                             maskfree=MaskFreeConfig(refs=250, clusters=6))
    return part, RegistrationEstimator(DictCatalog({1: part}), cfg)


def test_ppf_votes_recover_a_transformed_model(part_est):
    part, est = part_est
    ps = est.models.get(1).point_set
    P, N = ps.points, ps.normals
    pm = PpfModel(P, N, part.diameter, PpfConfig(dist_step_frac_d=0.07))
    rng = np.random.default_rng(0)
    gt = Pose(random_rotation(rng), np.array([20.0, -10.0, 600.0]))
    hyps = pm.match(gt.apply(P), N @ gt.R.T, max_refs=60)
    best = cluster_poses(hyps, part.diameter)[0][0]
    assert add_error(best, gt, part.vertices) < 0.1 * part.diameter


def test_maskfree_finds_the_part_on_a_table_and_scores_a_wrong_pose_low(part_est):
    part, est = part_est
    rng = np.random.default_rng(11)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    rgb = np.zeros(sc.depth.shape + (3,), np.uint8)
    rgb[...] = (40, 60, 200)  # blue table
    rgb[sc.masks[0]] = (200, 60, 40)  # the part in its own colour
    frame = Observation(rgb, sc.camera, sc.depth)
    res = est.estimate(frame)  # no detections: every catalog object, mask-free
    assert isinstance(res, PoseEstimates) and res.obj_ids == [1]
    assert add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    ex = res.extras[0]
    assert res.scores[0] > 0.4 and (ex["source"], ex["mode"], ex["hypothesis"]) == ("registration", "maskfree", "ppf")
    # detections without masks: mask-free restricted to their obj_ids, same answer
    again = est.estimate(frame, detections=[Detection2D(1, (0, 0, 10, 10), 0.5)])
    assert again.obj_ids == [1] and np.allclose(again.poses[0].matrix, res.poses[0].matrix)
    # the same pose, 1.2 diameters aside on the table: colour and depth disagree -> low score
    off = Pose(sc.poses[0].R, sc.poses[0].t + np.array([1.2 * part.diameter, 0, 0]))
    s_off = est.maskfree.score(1, off, frame)
    assert s_off.score < 0.3 * res.scores[0]
    assert est.maskfree.colour.score(1, part, sc.poses[0], rgb, sc.depth, sc.camera) > 0.8
    assert est.maskfree.colour.score(1, part, sc.poses[0], None, sc.depth, sc.camera) is None


def test_observation_input_and_missing_depth(part_est):
    part, est = part_est
    rng = np.random.default_rng(4)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40)
    img = np.zeros(sc.depth.shape + (3,), np.uint8)
    res = est.estimate(Observation(img, sc.camera, sc.depth), detections=mask_detections(sc.masks, [1]))
    assert len(res) == 1 and add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    with pytest.raises(InputError, match="needs depth"):
        est.estimate(Observation(img, sc.camera), detections=mask_detections(sc.masks, [1]))


def test_cluster_poses_merges_symmetric_equivalents():
    from partpose.geometry.rotations import axis_angle_to_rotmat

    a = Pose(axis_angle_to_rotmat([0.3, -0.2, 0.5]), np.array([10.0, 0.0, 600.0]))
    flip = Pose(axis_angle_to_rotmat([0, 0, np.pi]), np.zeros(3))  # a 180-degree symmetry about z
    b = a @ flip  # the symmetric equivalent: far from a in rotation
    hyps = [(a, 5), (b, 4)]
    assert [w for _, w in cluster_poses(hyps, 100.0)] == [5, 4]
    merged = cluster_poses(hyps, 100.0, symmetries=[Pose.identity(), flip])
    assert len(merged) == 1 and merged[0][1] == 9


def test_support_plausibility_resting_sunk_floating(part_est):
    part, est = part_est
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    pts = est.models.get(1).eval_points
    n = np.array([0.0, -1.0, 0.0])  # "up" is -y in the camera frame
    low = float((pose.apply(pts) @ n).min())
    d = part.diameter
    rest = est.maskfree.support_plausibility(1, pose, (n, -low))  # lowest point exactly on the plane
    sunk = est.maskfree.support_plausibility(1, pose, (n, -low + 0.25 * d))  # 0.25 d below: 0.1 d past the 0.15 d limit
    floating = est.maskfree.support_plausibility(1, pose, (n, -low - 0.25 * d))
    assert rest == pytest.approx(1.0)
    assert sunk == pytest.approx(np.exp(-1.0), rel=1e-3) and floating == pytest.approx(np.exp(-1.0), rel=1e-3)


def test_maskfree_score_is_fit_squared_times_coverage_terms(part_est):
    part, est = part_est
    rng = np.random.default_rng(11)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    frame = Observation(None, sc.camera, sc.depth)
    off = Pose(sc.poses[0].R, sc.poses[0].t + np.array([20.0, 0.0, 0.0]))  # half off the part: violations
    s = est.maskfree.score(1, off, frame)
    assert 0.0 < s.fit < 0.99 and s.n_inliers > 0
    assert s.score == pytest.approx(s.fit**2 * s.coverage * (1 - s.continuation), rel=1e-6)


def test_in_image_fraction_and_occlusion_aware_visible_points(part_est):
    from partpose.geometry.camera import Camera

    part, est = part_est
    est.models.get(1)
    cam = Camera(np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]]), 320, 240)
    centre = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    edge = Pose(np.eye(3), np.array([-159.5 / 500 * 600, 0.0, 600.0]))  # part centre on the left image border
    assert est.renderer.in_image_fraction(1, centre, cam) == pytest.approx(1.0)
    assert 0.3 < est.renderer.in_image_fraction(1, edge, cam) < 0.7
    assert est.renderer.in_image_fraction(1, Pose(np.eye(3), np.array([0.0, 0.0, -600.0])), cam) == 0.0
    # an occluder 100 mm in front of the part over the left half of the image hides those model points
    vis = est.models.visible_points(1, centre, cam, 4.0)
    depth = est.renderer.render_depth(1, centre, cam)
    depth[:, :160] = np.where(depth[:, :160] > 0, 480.0, 0.0)
    occl = est.models.visible_points(1, centre, cam, 4.0, depth, tau_mm=10.0)
    assert len(occl) < 0.75 * len(vis)
    x = centre.apply(occl.points)[:, 0]
    assert np.mean(x > -2.0) > 0.95  # what is left lies in the right half (x >= 0 mm, 1 px slack)


def test_outline_touching_the_table_is_contact_not_continuation(part_est):
    part, est = part_est
    rng = np.random.default_rng(11)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    frame = Observation(None, sc.camera, sc.depth)
    scene = est.maskfree.scene(frame, 200.0)
    n, d = scene.plane
    assert abs(n @ np.array([0.0, -0.5, -0.866]) - 1) < 1e-3  # the synthetic table, normal towards the camera
    plain = est.maskfree.score(1, sc.poses[0], frame)
    contact = est.maskfree.score(1, sc.poses[0], frame, None, scene.plane)
    assert plain.continuation > 0.1 and contact.continuation == 0.0  # the part rests on the table there
    assert contact.support == pytest.approx(1.0) and contact.score > plain.score


def test_support_plausibility_never_below_its_floor(part_est):
    part, est = part_est
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    n = np.array([0.0, -1.0, 0.0])
    far = est.maskfree.support_plausibility(1, pose, (n, 5000.0))  # a "table" 5 m below: the part floats far above
    assert far == pytest.approx(est.config.maskfree.support_floor) and est.config.maskfree.support_floor == 0.1


def test_maskfree_refines_the_heaviest_clusters_plus_the_best_prescored(part_est, monkeypatch):
    from dataclasses import replace

    part, est = part_est
    rng = np.random.default_rng(11)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
    frame = Observation(None, sc.camera, sc.depth)
    for fast in (False, True):
        for top, expected in ((0, 6), (3, 9)):
            mf = replace(est.config.maskfree, clusters=6, prescore=20, prescore_top=top, fast=fast)
            e = RegistrationEstimator(est.catalog, replace(est.config, maskfree=mf))
            calls: list = []
            if fast:  # every hypothesis goes through the projective ICP
                def counting(obs, oid, scene, poses, _orig=e.maskfree.refine_fast, _calls=calls):
                    _calls.extend(poses)
                    return _orig(obs, oid, scene, poses)

                monkeypatch.setattr(e.maskfree, "refine_fast", counting)
            else:
                def counting(*a, _orig=e.models.refine, _calls=calls, **k):
                    _calls.append(1)
                    return _orig(*a, **k)

                monkeypatch.setattr(e.models, "refine", counting)
            cands = e.maskfree.candidates(frame, 1, e.maskfree.scene(frame, 200.0))
            assert len(calls) == expected
            # fast: only the rescored best (rendered) come back; the Open3D path scores every hypothesis
            assert len(cands) == (min(expected, mf.rescore) if fast else expected)


def test_a_catalog_subset_restricts_the_search_and_keeps_the_caches(part_est):
    part, est = part_est
    sc = make_scene([part], np.random.default_rng(11), n_objects=1, distance_mm=600, spread_mm=40,
                    noise=NoiseConfig(sigma_mm=1.0))
    obs = Observation(None, sc.camera, sc.depth)
    two = RegistrationEstimator(DictCatalog({1: part, 2: l_part(2)}), est.config)
    store = two.models
    res = two.estimate(obs, catalog=DictCatalog({1: part}))
    assert res.obj_ids == [1] and two.models is store and 2 not in store._data
    assert add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    with pytest.raises(InputError, match="unknown obj_id 2"):
        two.estimate(obs, catalog=DictCatalog({1: part}), detections=[Detection2D(2, (0, 0, 1, 1))])
    other = DictCatalog({3: l_part(3)})  # not a subset: replaces the catalog and its caches
    res3 = two.estimate(obs, catalog=other)
    assert res3.obj_ids == [3] and two.catalog is other and two.models is not store
    assert add_error(res3.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter


def _vote_and_numpy_peaks(pm: PpfModel, S, N, refs):
    """(compiled ``vote`` output, per reference the numpy accumulator (model ref x alpha bin) of the same pairs)."""
    from partpose.estimators.coarse.registration.ppf import _align_to_x, _alpha, _features, _grid
    from partpose.estimators.coarse.registration.ppf_kernels import angle_lut, vote

    c = pm.config
    radius = c.max_dist_frac_d * pm.diameter
    cell_of, order, cell_start, dims, lo, cell = _grid(S, radius)
    Rs, ts = _align_to_x(S[refs], N[refs])
    got = vote(S, N, refs, Rs, ts, cell_of, order, cell_start, dims, lo, cell, radius, pm.d_step, c.angle_bins,
               pm.table_start, *pm.vote_arrays(), len(pm.points), c.alpha_bins, 3, angle_lut(c.angle_bins))
    n_keys, accs = len(pm.table_start) - 1, []
    for k, s in enumerate(refs):
        j = np.flatnonzero(np.sum((S - S[s]) ** 2, axis=1) <= radius**2)
        j = j[j != s]
        key, _ = _features(np.repeat(S[s][None], len(j), 0), np.repeat(N[s][None], len(j), 0), S[j], N[j],
                           pm.d_step, c.angle_bins)
        a_s = _alpha(np.repeat(Rs[k][None], len(j), 0), np.repeat(ts[k][None], len(j), 0), S[j])
        cells = [np.zeros(0, np.int64)]
        for kk, aa in zip(key, a_s):
            if kk >= n_keys:
                continue
            b = np.arange(pm.table_start[kk], pm.table_start[kk + 1])
            a = pm.alpha[b] - aa
            a = np.where(a < 0, a + 2 * np.pi, a)
            ab = (a / (2 * np.pi) * c.alpha_bins).astype(np.int64)
            ab = np.where(ab >= c.alpha_bins, ab - c.alpha_bins, ab)
            cells.append(pm.ref[b].astype(np.int64) * c.alpha_bins + ab)
        accs.append(np.bincount(np.concatenate(cells), minlength=len(pm.points) * c.alpha_bins))
    return got, accs


def test_compiled_vote_peaks_equal_a_numpy_accumulator(part_est):
    """The compiled voting loop's per-reference peak (model ref, alpha bin, votes) equals the argmax of the full
    accumulator built with numpy from the same quantised features (Drost et al.), ties to the first bin: on a
    noisy transformed model and on three-point scenes (a handful of votes each, so tied peaks)."""
    part, est = part_est
    ps = est.models.get(1).point_set
    pm = PpfModel(ps.points, ps.normals, part.diameter, PpfConfig(dist_step_frac_d=0.07))
    rng = np.random.default_rng(3)
    gt = Pose(random_rotation(rng), np.array([5.0, 8.0, 500.0]))
    S = gt.apply(ps.points) + rng.normal(0, 0.3, ps.points.shape)
    N = ps.normals @ gt.R.T
    scenes = [(S, N, np.sort(rng.choice(len(S), 40, replace=False)))]
    for _ in range(10):
        pick = rng.choice(len(S), 3, replace=False)
        scenes.append((S[pick], N[pick], np.arange(3)))
    checked = ties = 0
    for S_, N_, refs in scenes:
        (m_idx, a_bin, votes), accs = _vote_and_numpy_peaks(pm, np.ascontiguousarray(S_), np.ascontiguousarray(N_),
                                                            refs.astype(np.int64))
        for k, acc in enumerate(accs):
            assert votes[k] == acc.max()
            if acc.max() > 0:
                assert (m_idx[k], a_bin[k]) == divmod(int(np.argmax(acc)), pm.config.alpha_bins)
                ties += int((acc == acc.max()).sum() > 1)
            checked += 1
    assert checked == 40 + 30 and ties >= 5


def test_angle_bins_from_the_table_equal_arccos():
    """``_quant_lut`` (the voting loop's angle bins from ``angle_lut``) equals ``_quant`` (arccos) on random cosines,
    on the exact bin edges cos(k pi / bins), on the table's cell edges and just beside them, and beyond +-1."""
    from partpose.estimators.coarse.registration.ppf_kernels import _quant, _quant_lut, angle_lut

    for bins in (15, 12, 30):
        lut = angle_lut(bins)
        assert (lut >= 0).mean() > 0.97  # the table answers almost every cosine
        cells = -1.0 + 2.0 * np.arange(len(lut) + 1) / (len(lut) - 1)
        edges = np.cos(np.arange(bins + 1) * np.pi / bins)
        c = np.concatenate([np.random.default_rng(bins).uniform(-1, 1, 20000), edges, cells,
                            np.nextafter(edges, 2), np.nextafter(edges, -2), np.nextafter(cells, 2),
                            np.nextafter(cells, -2), [-1.5, -1.0, 1.0, 1.5]])
        got = np.array([_quant_lut(x, lut, bins) for x in c])
        want = np.array([_quant(x, bins) for x in c])
        assert len(c) > 20000 and np.array_equal(got, want)
