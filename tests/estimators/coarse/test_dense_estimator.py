"""Dense estimator (seed 003): ray-cast targets, PnP on a perfect XYZ map, the estimator's interface."""

import numpy as np
import pytest
import torch

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    from partpose.train.fixture import make_fixture

    root = tmp_path_factory.mktemp("dense_fx")
    make_fixture(root, n_images=2, split="train_synth")
    return root


@pytest.fixture(scope="module")
def dense_set(fixture_root):
    from partpose.data.catalog import Catalog
    from partpose.models.dense import get_dense_preset
    from partpose.train.data import AugmentConfig
    from partpose.train.dense_data import DenseTrainSet

    cat = Catalog.from_dir(fixture_root / "models")
    cfg = get_dense_preset("dense_lite0").replace(pretrained=False)
    return DenseTrainSet(fixture_root, cat, cfg, augment=AugmentConfig(enabled=False), min_visible_px=1)


K_LMO = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]])


def test_pnp_on_perfect_xyz_map_recovers_pose(dense_set):
    """Ray-cast (perfect) XYZ map of a part at a known pose -> dense EPnP-RANSAC + LM: pose within 0.1 mm ADD."""
    from partpose.estimators.coarse.dense import dense_pnp
    from partpose.eval.pose_error import add

    oid = dense_set.obj_ids[0]
    model = dense_set.catalog[oid]
    gt = Pose(axis_angle_to_rotmat([0.4, -0.9, 0.3]), np.array([30.0, -20.0, 650.0]))
    o = K_LMO @ gt.t
    box = (o[0] / o[2] + 3.0, o[1] / o[2] - 2.0, 1.5 * 572.4 * model.diameter / gt.t[2])
    tg = dense_set.targets(gt, oid, K_LMO, box)
    m = tg["mask_amo"]
    assert m.sum() > 100
    mn, size = dense_set._norm[oid]
    X = tg["xyz"][:, m].T.astype(np.float64) * size + mn
    uv = tg["pix"][:, m].T
    est, inl = dense_pnp(uv, X, K_LMO, reproj_px=1.0)
    assert est is not None and len(inl) == m.sum()
    err = add(est.R, est.t, gt.R, gt.t, model.vertices.astype(np.float64))
    assert err < 0.1


def test_targets_are_exact_and_visible_inside_amodal(fixture_root, dense_set):
    from partpose.geometry.camera import project_points

    s = dense_set[0]
    m = s["mask_amo"] > 0
    assert m.sum() > 20
    assert np.all(s["mask_vis"] <= s["mask_amo"])
    oid = dense_set.obj_ids[int(s["obj_idx"])]
    mn, size = dense_set._norm[oid]
    X = s["xyz"][:, m].T.astype(np.float64) * size + mn
    from partpose.geometry.camera import Camera

    uv = project_points(X, Pose(s["R"].astype(np.float64), s["t"].astype(np.float64)),
                        Camera(s["K"].astype(np.float64), 640, 480))
    from partpose.models.dense import cell_pixels

    pix = cell_pixels(torch.tensor(s["box"][None], dtype=torch.float64), 32)[0].numpy()[:, m].T
    assert np.abs(uv - pix).max() < 0.01  # every XYZ target projects onto its own cell centre (px)


def test_canonical_symmetric_pose_is_unique():
    from partpose.train.dense_data import canonical_symmetric_pose

    syms = [Pose.identity(), Pose(axis_angle_to_rotmat([0, 0, np.pi]), np.zeros(3))]
    gt = Pose(axis_angle_to_rotmat([0.3, 0.2, 2.0]), np.array([10.0, 5.0, 700.0]))
    a = canonical_symmetric_pose(gt, syms)
    b = canonical_symmetric_pose(gt @ syms[1], syms)
    assert np.allclose(a.R, b.R, atol=1e-9) and np.allclose(a.t, b.t)
    assert canonical_symmetric_pose(gt, syms[:1]) is gt


def test_estimator_needs_detections_and_skips_unknown_objects(dense_set):
    from partpose.estimators.base import Observation
    from partpose.estimators.coarse.dense import DensePoseEstimator
    from partpose.geometry.camera import Camera
    from partpose.models.dense import DenseCorrNet, object_table

    cfg = dense_set.cfg
    model = DenseCorrNet(cfg, dense_set.obj_ids, object_table(dense_set.catalog, cfg))
    est = DensePoseEstimator(model)
    obs = Observation(np.zeros((480, 640, 3), np.uint8), Camera(K_LMO, 640, 480))
    with pytest.raises(InputError, match="needs a detector"):
        est.estimate(obs)
    from partpose.estimators.base import Detection2D

    assert len(est.estimate(obs, detections=[Detection2D(999, (0, 0, 50, 50), 1.0)])) == 0
    from partpose.estimators.coarse.dense import DenseConfig

    est = DensePoseEstimator(model, config=DenseConfig(pose="patch"))
    res = est.estimate(obs, detections=[Detection2D.from_xyxy(dense_set.obj_ids[0], (100, 100, 180, 160), 0.5)])
    assert len(res) == 1 and np.isfinite(res.poses[0].t).all() and 0 <= res.scores[0] <= 1


def test_crop_image_and_targets_are_aligned(fixture_root, dense_set):
    """The crop image (crop_affine) and the ray-cast targets (cell_pixels) describe the same pixels: the visible
    mask warped into the crop and pooled to the output cells matches the visible-mask target."""
    import cv2

    from partpose.data.bop import BopDataset
    from partpose.models.dense import crop_affine

    bop = BopDataset(fixture_root, "train_synth")
    for g in bop.gt(0, 0):
        m = cv2.imread(str(bop.mask_path(0, 0, g.gt_index, visib=True)), cv2.IMREAD_GRAYSCALE) > 127
        if m.sum() < 300:
            continue
        ys, xs = np.nonzero(m)
        box = (float(xs.mean()) + 2.3, float(ys.mean()) - 1.7, 1.5 * float(max(np.ptp(xs), np.ptp(ys))))
        tg = dense_set.targets(g.cam_from_obj, g.obj_id, bop.camera(0, 0).K, box, inst_vis=m)
        crop = cv2.warpAffine(m.astype(np.float32), crop_affine(box, 128), (128, 128), flags=cv2.INTER_LINEAR)
        pooled = crop.reshape(32, 4, 32, 4).mean((1, 3)) > 0.5
        vis = tg["mask_vis"]
        iou = (pooled & vis).sum() / (pooled | vis).sum()
        assert iou > 0.9, iou
        shifted = np.roll(pooled, 1, axis=1)  # one cell off must be measurably worse
        assert (shifted & vis).sum() / (shifted | vis).sum() < iou
        return
    pytest.skip("no large visible instance in the fixture")


@pytest.fixture(scope="module")
def lmo_mini_obs():
    from pathlib import Path

    from partpose.data.bop import BopDataset
    from partpose.estimators.base import Observation

    root = Path(__file__).resolve().parents[3] / "examples" / "lmo_mini"
    ds = BopDataset(root, "test")
    return ds, Observation(ds.rgb(2, 3), ds.camera(2, 3))


def test_detect_boxes_are_compact_blobs(lmo_mini_obs):
    """Detections come from one blob of the class map: boxes stay object-sized even with scattered false positives
    (the boxes of all instance pixels covered most of the image)."""
    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

    ds, obs = lmo_mini_obs
    dets = KeypointPoseEstimator.from_weights().detect(obs)
    assert len(dets) >= 4
    areas = [d.box_xywh[2] * d.box_xywh[3] / (640 * 480) for d in dets]
    assert np.median(areas) < 0.1 and all(0 < d.score <= 1 for d in dets)


def test_keypoint_estimator_with_given_boxes(lmo_mini_obs):
    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
    from partpose.train.deveval import gt_detections

    ds, obs = lmo_mini_obs
    est = KeypointPoseEstimator.from_weights()
    dets = gt_detections(ds, 2, 3)
    res = est.estimate(obs, detections=dets)
    assert 0 < len(res) <= len(dets)
    assert set(res.obj_ids) <= {d.obj_id for d in dets}
    for _oid, _pose, _s, extra in res:
        assert extra["n_pixels"] >= est.voting.min_pixels
    # an unknown object or an empty box gives nothing
    from partpose.estimators.base import Detection2D

    assert len(est.estimate(obs, detections=[Detection2D(999, (0, 0, 100, 100)), Detection2D(5, (0, 0, 1, 1))])) == 0


# ------------------------------------------------------------------------- known answer through a fake network
@pytest.fixture(scope="module")
def two_lmo_parts(tmp_path_factory):
    """Ape (1) and cat (6) of the bundled LM-O models: real, non-symmetric meshes."""
    import json
    import shutil
    from pathlib import Path

    from partpose.data.catalog import Catalog

    src = Path(__file__).resolve().parents[3] / "examples" / "lmo_mini" / "models"
    d = tmp_path_factory.mktemp("lmo2")
    info = json.loads((src / "models_info.json").read_text())
    for o in (1, 6):
        shutil.copy(src / f"obj_{o:06d}.ply", d)
    (d / "models_info.json").write_text(json.dumps({k: info[k] for k in ("1", "6")}))
    return Catalog.from_dir(d)


def _fake_dense_net(cfg, catalog, targets_of, gt_poses):
    """A DenseCorrNet whose forward pass returns, for each crop it is given, the ray-cast ground truth of the
    object at its GT pose (amodal = visible mask as +-10 logits, XYZ normalised with the network's own object
    table); ``decode_pose`` (the Patch-PnP head) returns the GT pose of the crop's object."""
    from partpose.models.dense import DenseCorrNet, object_table

    class GroundTruthNet(DenseCorrNet):
        def forward(self, x, obj_idx, box, K):
            assert x.shape[1:] == (3, cfg.input_size, cfg.input_size)
            n = cfg.out_size
            logit, xyz = torch.full((len(box), n, n), -10.0), torch.zeros(len(box), 3, n, n)
            for b in range(len(box)):
                oid = self.obj_ids[int(obj_idx[b])]
                tg = targets_of(gt_poses[oid], oid, K[b].double().numpy(), tuple(box[b].double().tolist()))
                mn, size = self.obj_min[obj_idx[b]].double(), self.obj_size[obj_idx[b]].double()
                X = tg["xyz_mm"]  # (3, n, n) object frame, mm
                xyz[b] = ((torch.from_numpy(X) - mn.view(3, 1, 1)) / size.view(3, 1, 1)).float()
                logit[b][torch.from_numpy(tg["mask_amo"])] = 10.0
            return {"mask_vis": logit, "mask_amo": logit.clone(), "xyz_amo": xyz}

        def decode_pose(self, out, obj_idx, box, K):
            poses = [gt_poses[self.obj_ids[int(i)]] for i in obj_idx]
            return (torch.tensor(np.stack([p.R for p in poses]), dtype=torch.float32),
                    torch.tensor(np.stack([p.t for p in poses]), dtype=torch.float32))

    return GroundTruthNet(cfg, catalog.obj_ids, object_table(catalog, cfg)).eval()


def test_fake_network_known_answer(two_lmo_parts, fixture_root):
    """Two LM-O parts at known poses; the network replaced by one that outputs their ray-cast XYZ maps and masks
    for whatever crop the estimator makes from the given boxes: ``pose="pnp"`` recovers each GT pose within
    0.01 mm ADD with every cell an inlier and score = detection score x mask confidence; ``pose="patch"`` returns
    the head's pose of the right object (crop b -> detection b)."""
    from partpose.estimators.base import Detection2D, Observation
    from partpose.estimators.coarse.dense import DenseConfig, DensePoseEstimator
    from partpose.eval.pose_error import add
    from partpose.geometry.camera import Camera, project_points
    from partpose.models.dense import get_dense_preset
    from partpose.train.data import AugmentConfig
    from partpose.train.dense_data import DenseTrainSet

    cat = two_lmo_parts
    cfg = get_dense_preset("dense_lite0").replace(pretrained=False)
    caster = DenseTrainSet(fixture_root, cat, cfg, augment=AugmentConfig(enabled=False), min_visible_px=1)

    def targets_of(pose, oid, K, box):
        tg = caster.targets(pose, oid, K, box)
        mn, size = caster._norm[oid]
        tg["xyz_mm"] = tg["xyz"].astype(np.float64) * size[:, None, None] + mn[:, None, None]
        return tg

    cam = Camera(K_LMO, 640, 480)
    gt = {1: Pose(axis_angle_to_rotmat([0.4, -0.9, 0.3]), np.array([-70.0, -20.0, 650.0])),
          6: Pose(axis_angle_to_rotmat([-1.2, 0.5, 2.0]), np.array([90.0, 35.0, 820.0]))}
    dets = []
    for oid, score in ((1, 0.9), (6, 0.6)):
        uv = project_points(cat[oid].vertices, gt[oid], cam)
        dets.append(Detection2D.from_xyxy(oid, (*uv.min(0), *uv.max(0)), score=score))
    obs = Observation(np.zeros((480, 640, 3), np.uint8), cam)
    net = _fake_dense_net(cfg, cat, targets_of, gt)

    res = DensePoseEstimator(net, config=DenseConfig(pose="pnp", pnp_reproj_px=1.0)).estimate(obs, cat, dets)
    assert sorted(res.obj_ids) == [1, 6]
    for oid, pose, score, extra in res:
        err = add(pose.R, pose.t, gt[oid].R, gt[oid].t, cat[oid].vertices.astype(np.float64))
        assert err < 0.01, (oid, err)  # measured 4e-5 mm (float32 coordinates)
        assert extra["n_cells"] > 50 and extra["pnp_inliers"] == extra["n_cells"]
        assert score == pytest.approx({1: 0.9, 6: 0.6}[oid] * torch.sigmoid(torch.tensor(10.0)).item(), rel=1e-6)

    res = DensePoseEstimator(net, config=DenseConfig(pose="patch")).estimate(obs, cat, dets)
    assert sorted(res.obj_ids) == [1, 6]
    for oid, pose, _score, _extra in res:
        assert np.allclose(pose.R, gt[oid].R, atol=1e-6) and np.allclose(pose.t, gt[oid].t, atol=1e-4)
    # the answer comes from the network output, not from anything else: the part rendered 5 mm off is found there
    shifted = {**gt, 1: Pose(gt[1].R, gt[1].t + [5.0, 0.0, 0.0])}
    res = DensePoseEstimator(_fake_dense_net(cfg, cat, targets_of, shifted),
                             config=DenseConfig(pose="pnp", pnp_reproj_px=1.0)).estimate(obs, cat, dets[:1])
    assert np.allclose(res.poses[0].t, gt[1].t + [5.0, 0.0, 0.0], atol=0.01)
