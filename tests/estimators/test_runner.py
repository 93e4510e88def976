"""The one dataset runner (``estimators.runner.predict_dataset``): observations with depth, the targets' catalog,
rows in score order, detections passed through; and a real RGB-D known answer through the registration preset."""

import numpy as np
import pytest
from pipeline_cases import write_depth_dataset

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, PoseEstimates
from partpose.estimators.runner import predict_dataset
from partpose.eval.pose_error import add
from partpose.geometry.pose import Pose


@pytest.fixture(scope="module")
def depth_dataset(tmp_path_factory):
    return write_depth_dataset(tmp_path_factory.mktemp("rgbd"), n_images=2)


class Recorder:
    """A PoseEstimator that returns fixed poses for obj 1 (score 0.3 and 0.9) and obj 7 (not a target), and keeps
    what it was given."""

    def __init__(self):
        self.seen = []

    def estimate(self, observation, catalog, detections=None):
        self.seen.append((observation, catalog, detections))
        out = PoseEstimates(timings={"coarse": 0.5})
        out.append(1, Pose(np.eye(3), [0.0, 0.0, 500.0]), 0.3, {"source": "fixed"})
        out.append(7, Pose(np.eye(3), [0.0, 0.0, 600.0]), 0.99, {"source": "fixed"})
        out.append(1, Pose(np.eye(3), [1.0, 0.0, 500.0]), 0.9, {"source": "fixed"})
        return out


def test_runner_passes_depth_catalog_and_detections_and_orders_rows(depth_dataset):
    from partpose.data.bop import BopDataset

    root, _, _ = depth_dataset
    ds = BopDataset(root, "test")
    rec = Recorder()
    calls = []

    def dets(d, sid, im):
        calls.append((sid, im))
        return [Detection2D(1, (1, 2, 3, 4), 0.5)]

    rows, times = predict_dataset(rec, root, detections=dets, progress=lambda d, t: calls.append(("p", d, t)))
    assert [(r.scene_id, r.im_id, r.obj_id, r.score) for r in rows] == [(0, 0, 1, 0.9), (0, 0, 1, 0.3),
                                                                        (0, 1, 1, 0.9), (0, 1, 1, 0.3)]
    assert rows[0].cam_from_obj.t[0] == 1.0 and rows[0].time > 0
    assert calls == [(0, 0), ("p", 1, 2), (0, 1), ("p", 2, 2)]
    obs, cat, given = rec.seen[1]
    np.testing.assert_allclose(obs.depth, ds.depth(0, 1))  # depth in mm (PNG x depth_scale 0.1)
    assert obs.image.shape == (480, 640, 3) and cat.obj_ids == [1] and given[0].box_xywh == (1, 2, 3, 4)
    assert times[0]["coarse"] == 0.5 and times[0]["image"] > 0
    # targets_only=False: the full catalog and every row
    rows, _ = predict_dataset(Recorder(), root, targets_only=False)
    assert sorted({r.obj_id for r in rows}) == [1, 7]


def test_runner_needs_depth_refuses_an_rgb_only_dataset(tmp_path):
    from partpose.train.fixture import make_fixture

    root = make_fixture(tmp_path, n_images=1, split="test", with_targets=True)
    with pytest.raises(InputError, match="no target image has a depth file"):
        predict_dataset(Recorder(), root, needs_depth=True)
    rec = Recorder()
    rows, _ = predict_dataset(rec, root)  # RGB only: observations without depth
    assert rows and rec.seen[0][0].depth is None and rec.seen[0][0].image is not None


def test_catalog_subset():
    import tempfile

    from partpose.data.catalog import Catalog
    from partpose.train.fixture import make_fixture

    with tempfile.TemporaryDirectory() as d:
        cat = Catalog.from_dir(make_fixture(d, n_images=1) / "models")
        sub = cat.subset([2, 99])
        assert sub.obj_ids == [2] and 2 in sub and 1 not in sub and len(sub) == 1 and list(sub) == [2]
        assert sub[2] is cat[2] and sub.info(2)["diameter"] == cat.info(2)["diameter"]
        with pytest.raises(InputError, match="unknown obj_id 1"):
            sub[1]


def test_registration_preset_over_an_rgbd_dataset_finds_every_part(depth_dataset):
    from partpose.data.catalog import Catalog
    from partpose.estimators.presets import make_pipeline

    root, gts, part = depth_dataset
    cat = Catalog.from_dir(root / "models")
    rows, times = predict_dataset(make_pipeline("rgbd-registration", cat), root, catalog=cat, needs_depth=True)
    assert [(r.im_id, r.obj_id) for r in rows] == [(0, 1), (1, 1)]
    for r, gt in zip(rows, gts):
        err = add(r.cam_from_obj.R, r.cam_from_obj.t, gt.R, gt.t, part.vertices.astype(np.float64))
        assert err < 0.05 * part.diameter, err
        assert 0.3 < r.score <= 1
    assert all(t["coarse"] > 0 and t["total"] >= t["coarse"] for t in times)
