"""Dev evaluation: oracle detections are Detection2D, ADD(-S) recall from eval.pose_error on known poses."""

from pathlib import Path

import numpy as np
import pytest

from partpose.data.bop import BopDataset
from partpose.data.results import PoseResult
from partpose.estimators.base import Detection2D
from partpose.geometry.pose import Pose
from partpose.train.deveval import add_recall, gt_detections, pose_error

MINI = Path(__file__).resolve().parents[2] / "examples" / "lmo_mini"


def _gt_rows(ds, shift_frac_d=0.0):
    from partpose.data.catalog import Catalog

    cat = Catalog.from_dir(ds.models_eval_dir)
    rows = []
    for t in ds.targets():
        for g in ds.gt(t.scene_id, t.im_id):
            if g.obj_id == t.obj_id:
                p = g.cam_from_obj
                rows.append(PoseResult(t.scene_id, t.im_id, t.obj_id, 1.0, Pose(p.R, p.t + [shift_frac_d * cat.info(t.obj_id)['diameter'], 0, 0]), 0.1))
    return rows


def test_gt_detections_are_visible_boxes():
    ds = BopDataset(MINI, "test")
    dets = gt_detections(ds, 2, 3)
    assert dets and all(isinstance(d, Detection2D) and d.score == 1.0 for d in dets)
    info = {g.obj_id: g.info for g in ds.gt(2, 3)}
    d = dets[0]
    x, y, w, h = info[d.obj_id]["bbox_visib"]
    assert d.box_xywh == (x - 0.5, y - 0.5, w, h)  # pixel-centre convention: the box edges are at half pixels


def test_add_recall_on_known_poses():
    ds = BopDataset(MINI, "test")
    exact = add_recall(_gt_rows(ds), MINI)
    assert exact["mean"] == 1.0 and exact["n_targets"] == len(ds.targets())
    assert exact["proj2d_5px"] == 1.0 and exact["detected"] == 1.0
    # 0.15 d off in x: ADD 0.15 d -> recall 0 at 0.1 d for the asymmetric parts, 1 at 0.3 d; the symmetric egg box
    # (10) and glue (11) use ADD-S, whose nearest-point distance stays below 0.1 d for this shift
    off = add_recall(_gt_rows(ds, 0.15), MINI)
    assert off["per_object"] == {o: (1.0 if o in (10, 11) else 0.0) for o in off["per_object"]}
    assert off["add_0.3d"] == 1.0 and len(off["per_object"]) == 8
    assert add_recall([], MINI)["mean"] == 0.0


def test_pose_error_is_add_or_adi():
    pts = np.array([[10.0, 0, 0], [-10.0, 0, 0], [0, 5.0, 0]])
    a = Pose(np.eye(3), [0.0, 0, 500])
    flip = Pose(np.diag([-1.0, -1.0, 1.0]), [0.0, 0, 500])  # 180 deg about z
    assert pose_error(Pose(np.eye(3), [3.0, 0, 500]), a, pts, symmetric=False) == pytest.approx(3.0)
    assert pose_error(flip, a, pts, symmetric=False) == pytest.approx((20 + 20 + 10) / 3)
    assert pose_error(flip, a, pts, symmetric=True) == pytest.approx(10 / 3)  # only the y point has no twin
