"""Mask-free registration: PPF voting + pose clustering, colour agreement, Observation input."""

import numpy as np
import pytest
from reg_helpers import DictCatalog, add_error, l_part

from partpose.errors import InputError
from partpose.estimators.base import Observation, PoseEstimates
from partpose.estimators.depth import DepthFrame
from partpose.estimators.registration import RegistrationConfig, RegistrationEstimator, ViewSelectionConfig
from partpose.estimators.registration_ppf import PpfConfig, PpfModel, cluster_poses
from partpose.estimators.registration_synth import NoiseConfig, make_scene
from partpose.geometry.pose import Pose


@pytest.fixture(scope="module")
def part_est():
    part = l_part(rgb=(200, 60, 40))
    cfg = RegistrationConfig(views=ViewSelectionConfig(n_views=30, n_inplane=6), ppf_refs=250, ppf_clusters=6)
    return part, RegistrationEstimator(DictCatalog({1: part}), cfg)


def test_ppf_votes_recover_a_transformed_model(part_est):
    part, est = part_est
    _, _, ps, _ = est._model(1)
    P, N = ps.points, np.asarray(ps.pcd.normals)
    pm = PpfModel(P, N, part.diameter, PpfConfig(dist_step=0.07))
    rng = np.random.default_rng(0)
    from partpose.estimators.registration_synth import random_rotation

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
    frame = DepthFrame(sc.depth, sc.camera, rgb)
    res = est.estimate(frame, obj_ids=[1])
    assert isinstance(res, PoseEstimates) and res.obj_ids == [1]
    assert add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    assert res.scores[0] > 0.4 and res.extras[0]["source"] == "ppf"
    # the same pose, 1.2 diameters aside on the table: colour and depth disagree -> low score
    off = Pose(sc.poses[0].R, sc.poses[0].t + np.array([1.2 * part.diameter, 0, 0]))
    s_off = est._maskfree_score(1, off, frame, part.diameter, None)
    assert s_off.score < 0.3 * res.scores[0]
    assert est.colour_agreement(1, sc.poses[0], frame) > 0.8


def test_observation_input_and_missing_depth(part_est):
    part, est = part_est
    rng = np.random.default_rng(4)
    sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40)
    img = np.zeros(sc.depth.shape + (3,), np.uint8)
    res = est.estimate(Observation(img, sc.camera, sc.depth), masks=sc.masks, mask_obj_ids=[1])
    assert len(res) == 1 and add_error(res.poses[0], sc.poses[0], part.vertices) < 0.1 * part.diameter
    with pytest.raises(InputError, match="needs depth"):
        est.estimate(Observation(img, sc.camera), masks=sc.masks, mask_obj_ids=[1])
