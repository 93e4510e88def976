"""Mask-free registration's second hypothesis source (PPF per image segment) and multi-hypothesis output."""

from dataclasses import replace

import numpy as np
import pytest
from reg_helpers import DictCatalog, add_error, l_part

from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.coarse.registration import MaskFreeConfig, RegistrationConfig, RegistrationEstimator
from partpose.estimators.coarse.registration.estimator import _number_groups
from partpose.estimators.coarse.registration.segments import (
    SegmentConfig,
    above_table_mask,
    candidate_segments,
    point_labels,
    segment_image,
)
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.synth.depth_scenes import LMO_K, NoiseConfig, make_scene


@pytest.fixture(scope="module")
def part_est():
    part = l_part(rgb=(200, 60, 40))
    cfg = RegistrationConfig(maskfree=MaskFreeConfig(refs=250, clusters=6))
    return part, RegistrationEstimator(DictCatalog({1: part}), cfg)


def _frame(part, seed=11):
    sc = make_scene([part], np.random.default_rng(seed), n_objects=1, distance_mm=600, spread_mm=40,
                    noise=NoiseConfig(sigma_mm=1.0))
    rgb = np.zeros(sc.depth.shape + (3,), np.uint8)
    rgb[...] = (40, 60, 200)  # blue table
    rgb[sc.masks[0]] = (200, 60, 40)  # the part in its own colour
    return sc, Observation(rgb, sc.camera, sc.depth)


def test_segment_image_cuts_at_depth_and_colour_edges():
    depth = np.full((120, 160), 600.0, np.float32)
    depth[20:60, 20:60] = 560.0  # a box 40 mm nearer: depth edge
    rgb = np.full((120, 160, 3), 128, np.uint8)
    rgb[70:110, 90:150] = (200, 40, 40)  # a red patch on the same surface: colour edge only
    cam = Camera(LMO_K, 160, 120)
    region = np.ones(depth.shape, bool)
    region[:, 155:] = False  # outside the region: no segment
    lab = segment_image(Observation(rgb, cam, depth), region)
    box, patch, rest = lab[40, 40], lab[90, 120], lab[10, 100]
    assert min(box, patch, rest) > 0 and len({box, patch, rest}) == 3
    assert np.all(lab[25:55, 25:55] == box) and np.all(lab[75:105, 95:145] == patch)
    assert np.all(lab[:, 155:] == 0)
    # depth only: the colour patch is part of the surrounding surface, the box is still cut out
    lab_d = segment_image(Observation(None, cam, depth), region)
    assert lab_d[90, 120] == lab_d[10, 100] and lab_d[40, 40] != lab_d[10, 100]


def test_segment_candidates_recover_the_part_from_its_segment(part_est):
    part, est = part_est
    sc, frame = _frame(part)
    mf = est.maskfree
    scene = mf.scene(frame, 1.2 * part.diameter)
    labels = segment_image(frame, above_table_mask(scene.points, frame.camera, frame.depth.shape))
    on_part = labels[sc.masks[0]]
    main = np.bincount(on_part[on_part > 0]).argmax()
    assert np.mean(on_part == main) > 0.6  # the part is (mostly) one segment
    cands = mf.segment_candidates(frame, 1, scene, labels)
    assert cands and all(tag == "segment" for _, _, tag in cands)
    pose, ds, _ = max(cands, key=lambda q: q[1].score)
    assert add_error(pose, sc.poses[0], part.vertices) < 0.1 * part.diameter and ds.score > 0.4
    # the same segment explained by a found object, or larger than the part allows: nothing to search
    sv = scene.voxelised(mf.config.ppf.model_voxel_frac_d * part.diameter)
    lab = point_labels(sv.points, labels, frame.camera)
    def searched(explained, diameter):
        return {int(lab[idx[0]]) for idx in candidate_segments(sv.points, lab, labels, explained, diameter)}

    assert main in searched(None, part.diameter)
    assert main not in searched(sc.masks[0], part.diameter)
    assert main not in searched(None, 0.3 * part.diameter)


def test_segment_pass_replaces_a_weak_global_result(part_est, monkeypatch):
    part, est = part_est
    sc, frame = _frame(part)
    e = RegistrationEstimator(est.catalog, est.config)
    # the global PPF search stands in for one that missed: its only candidate lies 1.2 diameters aside
    off = Pose(sc.poses[0].R, sc.poses[0].t + np.array([1.2 * part.diameter, 0.0, 0.0]))

    def missed(observation, obj_id, scene):
        return [(off, e.maskfree.score(obj_id, off, observation, scene.normals, scene.plane), "ppf")]

    monkeypatch.setattr(e.maskfree, "candidates", missed)
    res = e.estimate(frame)
    off_score = e.maskfree.score(1, off, frame).score
    assert off_score < SegmentConfig().below_score
    assert res.extras[0]["hypothesis"] == "segment" and res.scores[0] > max(off_score, 0.4)
    assert add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    # disabled, the weak result stays
    e2 = RegistrationEstimator(est.catalog, replace(est.config, maskfree=replace(
        est.config.maskfree, segments=SegmentConfig(enabled=False))))
    monkeypatch.setattr(e2.maskfree, "candidates", missed)
    kept = e2.estimate(frame)
    assert kept.extras[0]["hypothesis"] == "ppf" and np.allclose(kept.poses[0].matrix, off.matrix)
    # a well-found object gets no segment pass (its estimate is the global one)
    full = RegistrationEstimator(est.catalog, est.config).estimate(frame)
    assert full.extras[0]["hypothesis"] == "ppf" and full.scores[0] >= SegmentConfig().below_score
    assert add_error(full.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter


def test_runners_up_share_the_group_and_are_distinct(part_est):
    part, est = part_est
    sc, frame = _frame(part)
    cfg = replace(est.config, maskfree=replace(est.config.maskfree, hypotheses=3, hypotheses_min_ratio=0.0))
    res = RegistrationEstimator(est.catalog, cfg).estimate(frame)
    assert 2 <= len(res) <= 3 and set(res.obj_ids) == {1}
    assert {ex["group"] for ex in res.extras} == {0} and not res.extras[0].get("runner_up")
    assert all(ex["runner_up"] for ex in res.extras[1:]) and res.scores == sorted(res.scores, reverse=True)
    assert add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    for i in range(len(res)):
        for j in range(i):
            dt = np.linalg.norm(res.poses[i].t - res.poses[j].t)
            cos = (np.trace(res.poses[i].R.T @ res.poses[j].R) - 1) / 2
            assert dt >= 0.1 * part.diameter or cos <= np.cos(np.radians(20.0))
    one = RegistrationEstimator(est.catalog, est.config).estimate(frame)  # default: one estimate, no group
    assert len(one) == 1 and "group" not in one.extras[0]


def test_groups_are_renumbered_unique_across_pipelines():
    est = PoseEstimates()
    for oid, ex in ((5, {}), (1, {"group": 0}), (1, {"group": 0}), (2, {"group": 1}), (7, {})):
        est.append(oid, Pose.identity(), 0.5, ex)
    _number_groups(est)
    assert [ex["group"] for ex in est.extras] == [0, 1, 1, 2, 3]
    plain = PoseEstimates()
    plain.append(5, Pose.identity(), 0.5, {})
    _number_groups(plain)
    assert "group" not in plain.extras[0]
