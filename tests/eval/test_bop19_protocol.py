"""BOP19 protocol: target selection, greedy matching, visibility, normalisations, seeds' metrics."""

import numpy as np
import pytest
from tiny_bop_data import gt_poses, make_dataset

from partpose.data.bop import BopDataset
from partpose.data.catalog import Catalog
from partpose.data.results import PoseResult
from partpose.eval import pose_error as pe
from partpose.eval.bop19 import EvalOptions, evaluate, match_poses, vocap
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

FLIP = Pose(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))


def gt_results(skip=()):
    out = []
    for im, insts in gt_poses().items():
        for k, (o, p, v) in enumerate(insts):
            if v >= 0.1 and (im, k) not in skip:
                out.append(PoseResult(1, im, o, 1.0, p))
    return out


def run(root, results, **kw):
    ds = BopDataset(root)
    return evaluate(ds, results, Catalog.from_dir(ds.models_eval_dir), EvalOptions(**kw)).scores


def test_gt_scores_one_without_depth(tiny_bop):
    s = run(tiny_bop, gt_results())
    assert s["n_targets"] == 4  # the instance with visib_fract 0.05 is not a target
    assert s["ar_vsd"] is None
    assert s["ar"] == s["ar_mssd"] == s["ar_mspd"] == 1.0
    for k in ("recall_add_s_0.02d", "recall_add_s_0.05d", "recall_add_s_0.1d", "recall_proj2d_5px",
              "recall_5cm_5deg", "recall_2cm_2deg"):
        assert s[k] == 1.0
    assert s["auc_add_s"] == pytest.approx(1.0)
    assert any("depth" in n for n in s["notes"])
    assert set(s["per_object"]) == {"1", "2"}
    assert s["per_object"]["1"]["n_targets"] == 2


def test_missing_estimate_is_a_miss(tiny_bop):
    s = run(tiny_bop, gt_results(skip={(3, 0)}))  # obj 2 in image 3 has no estimate
    assert s["per_object"]["2"]["recall_add_s_0.1d"] == 0.5
    assert s["per_object"]["1"]["recall_add_s_0.1d"] == 1.0
    assert s["recall_add_s_0.1d"] == 0.75  # mean over objects
    assert s["ar_mssd"] == 0.75  # BOP19: over instances


def test_greedy_matching_by_score(tiny_bop):
    gt = gt_poses()[1][0][1]
    bad = Pose(gt.R, gt.t + [100.0, 0, 0])
    base = [r for r in gt_results() if not (r.im_id == 1 and r.obj_id == 1)]
    # inst_count 1: only the best-scored estimate is kept; here it is the bad one
    s = run(tiny_bop, base + [PoseResult(1, 1, 1, 0.9, bad), PoseResult(1, 1, 1, 0.5, gt)])
    assert s["per_object"]["1"]["recall_add_s_0.1d"] == 0.5
    s = run(tiny_bop, base + [PoseResult(1, 1, 1, 0.4, bad), PoseResult(1, 1, 1, 0.5, gt)])
    assert s["per_object"]["1"]["recall_add_s_0.1d"] == 1.0


def test_match_poses_greedy_not_optimal():
    # est 0 (higher score) takes GT 0 (its lowest error); est 1 is then left with GT 1 above the threshold
    errs = np.array([[0.1, 0.2], [0.15, 0.5]])
    assert match_poses(errs, [0.3], [True, True]).tolist() == [0, -1]
    # lowest error wins, invalid GTs are skipped
    assert match_poses(np.array([[0.2, 0.1]]), [0.3], [True, True]).tolist() == [-1, 0]
    assert match_poses(np.array([[0.2, 0.1]]), [0.3], [True, False]).tolist() == [0, -1]
    # two-element errors (re, te): all elements must be below
    e2 = np.array([[[4.0, 60.0], [4.0, 40.0]]])
    assert match_poses(e2, [5.0, 50.0], [True, True]).tolist() == [-1, 0]


def test_invalid_gt_not_matched_nor_counted(tiny_bop):
    # image 2 has a second obj 1 instance with visib_fract 0.05: an estimate exactly on it matches nothing
    hidden = gt_poses()[2][1][1]
    base = [r for r in gt_results() if not (r.im_id == 2 and r.obj_id == 1)]
    s = run(tiny_bop, base + [PoseResult(1, 2, 1, 1.0, hidden)])
    assert s["n_targets"] == 4
    assert s["per_object"]["1"]["recall_add_s_0.1d"] == 0.5


def test_symmetric_object_add_s_and_mssd(tiny_bop):
    res = []
    for r in gt_results():
        p = r.cam_from_obj @ FLIP  # 180 deg about z: a symmetry of obj 2 (models_info), not declared for obj 1
        res.append(PoseResult(r.scene_id, r.im_id, r.obj_id, r.score, p))
    s = run(tiny_bop, res)
    assert s["per_object"]["2"]["recall_add_s_0.02d"] == 1.0  # ADD-S
    assert s["per_object"]["2"]["ar_mssd"] == 1.0
    assert s["per_object"]["1"]["recall_add_s_0.1d"] == 0.0  # ADD
    assert s["per_object"]["1"]["ar_mssd"] == 0.0
    assert s["per_object"]["2"]["recall_5cm_5deg"] == 0.0  # re/te are not symmetry-aware


def test_n_cm_n_deg(tiny_bop):
    rot = axis_angle_to_rotmat(np.array([0, 0, np.radians(3.0)]))
    res = [PoseResult(r.scene_id, r.im_id, r.obj_id, 1.0, Pose(rot @ r.cam_from_obj.R, r.cam_from_obj.t + [30, 0, 0]))
           for r in gt_results()]
    s = run(tiny_bop, res)
    assert s["recall_5cm_5deg"] == 1.0
    assert s["recall_2cm_2deg"] == 0.0


@pytest.mark.parametrize("width", [640, 1280])
def test_mspd_normalised_by_image_width(tmp_path, width):
    root = make_dataset(tmp_path / f"w{width}", width=width, height=width * 3 // 4)
    gt = gt_poses()[3][0][1]
    est = Pose(gt.R, gt.t + [18.0, 0, 0])
    res = [r for r in gt_results() if r.im_id != 3] + [PoseResult(1, 3, 2, 1.0, est)]
    s = run(root, res)
    ds = BopDataset(root)
    cat = Catalog.from_dir(ds.models_dir)
    m = cat[2]
    e = pe.mspd(est.R, est.t, gt.R, gt.t, ds.camera(1, 3).K, m.vertices, m.symmetries)
    assert 9.0 < e < 14.0
    e_norm = e * 640.0 / width
    expect = np.mean([(3 + (e_norm < th)) / 4 for th in range(5, 51, 5)])
    assert s["ar_mspd"] == pytest.approx(expect)
    assert s["ar_mspd"] == pytest.approx(0.95 if width == 640 else 0.975)


def test_vocap():
    assert vocap([0.0, 0.0]) == pytest.approx(1.0)
    assert vocap([np.inf, np.inf]) == 0.0
    # one hit at 50 mm, one miss: the accuracy curve reaches 0.5 at 50 mm (VOCap counts from that point on)
    assert vocap([50.0, np.inf]) == pytest.approx(0.5 * 1.0)
    assert 0.0 < vocap([20.0, 60.0]) < 1.0


def test_lmo_targets_visibility(lmo_root):
    ds = BopDataset(lmo_root)
    n_valid = 0
    for t in ds.targets():
        n_valid += sum(1 for g in ds.gt(t.scene_id, t.im_id) if g.obj_id == t.obj_id and g.info["visib_fract"] >= 0.1)
    s = evaluate(ds, [], Catalog.from_dir(ds.models_eval_dir), EvalOptions(vsd=False, max_points=200)).scores
    assert s["n_targets"] == n_valid == 282
    assert s["ar"] == 0.0 and s["recall_add_s_0.1d"] == 0.0
