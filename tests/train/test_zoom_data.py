"""Zoom-in training samples (train/zoom_data.py, preset lite0_zoom): the targets decode to the GT keypoints'
projections, and perfect network outputs through the inference path (estimators/coarse/keypoint_zoom.py) give the GT pose."""

import numpy as np
import pytest
import torch

from partpose.train.fixture import make_fixture


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog

    root = make_fixture(tmp_path_factory.mktemp("zoomfx"), n_images=3, split="train_synth", seed=4)
    cat = Catalog.from_dir(root / "models")
    return root, cat, BopDataset(root, "train_synth")


def _dataset(fx, augment: bool, crop=96):
    from partpose.models.pvnet import get_preset
    from partpose.train.data import AugmentConfig
    from partpose.train.zoom_data import ZoomKeypointTrainSet

    root, cat, _ = fx
    cfg = get_preset("lite0_zoom").replace(pretrained=False, crop_size=(crop, crop))
    return ZoomKeypointTrainSet(root, cat.obj_ids, {o: cat[o].keypoints for o in cat.obj_ids}, cfg,
                                augment=AugmentConfig(enabled=augment)), cfg


def _gt_of(fx, ds, sid, im, sample):
    """The GT instance the sample was cut around (its class) and its keypoints projected (full-res px)."""
    from partpose.geometry.camera import project_points

    _, cat, bop = fx
    oid = ds.obj_ids[int(sample["obj_idx"])]
    g = next(g for g in bop.gt(sid, im) if g.obj_id == oid)
    return oid, g, project_points(np.asarray(cat[oid].keypoints, np.float64), g.cam_from_obj, bop.camera(sid, im))


def test_make_task_picks_the_zoom_dataset(fx):
    from partpose.train.tasks import KeypointTask, ZoomKeypointTask, make_task
    from partpose.train.zoom_data import ZoomKeypointTrainSet

    root, cat, _ = fx
    task = make_task("lite0_zoom", {"crop_size": (64, 64)}, cat)
    assert isinstance(task, ZoomKeypointTask) and task.family == "keypoint_zoom" and task.mcfg.zoom
    ds = task.dataset(root, "train_synth", None, 0, None)
    assert isinstance(ds, ZoomKeypointTrainSet) and ds[0]["image"].shape == (3, 64, 64)
    plain = make_task("lite0", {}, cat)
    assert type(plain) is KeypointTask and not plain.mcfg.zoom


def test_jittered_targets_decode_to_the_gt_keypoint_projections(fx):
    """With augmentation (box jitter, rotation, photometric, erasing): only the crop's instance is labelled, and
    RANSAC voting on its target vectors, mapped back through the crop's affine, gives the GT projections < 0.01 px."""
    from partpose.estimators.coarse.keypoint_zoom import cells_to_crop, points_to_full
    from partpose.estimators.coarse.voting import ransac_vote

    ds, cfg = _dataset(fx, augment=True)
    angles, n = [], 0
    for key in [(0, 0, 0, s) for s in range(3)] + [(1, 0, 1, 0), (2, 0, 2, 1)]:
        s = ds[key]
        oid, _, uv = _gt_of(fx, ds, key[1], key[2], s)
        lab = s["labels"]
        assert set(np.unique(lab)) <= {0, ds.cls_of[oid]}  # one instance per crop, the rest background
        iy, ix = np.nonzero(lab)
        if len(ix) < 10:  # erased away
            continue
        d = s["vectors"][:, :, iy, ix]  # (K, 2, N)
        assert np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
        assert not s["vectors"][:, :, lab == 0].any()
        u, v = cells_to_crop(ix, iy, cfg.out_stride)
        r = ransac_vote(torch.tensor(np.stack([u, v], 1), dtype=torch.float64),
                        torch.tensor(d).permute(0, 2, 1).double())
        got = points_to_full(s["crop_from_full"], r.mean.numpy())
        assert np.abs(got - uv).max() < 0.01
        A = s["crop_from_full"]
        angles.append(np.degrees(np.arctan2(A[0, 1], A[0, 0])))
        n += 1
    assert n >= 4 and max(np.abs(angles)) > 1.0  # rotated crops were among them


class PerfectOutputs(torch.nn.Module):
    """A 'network' that returns a training sample's targets as its outputs (one-hot class logits, the target vectors
    in the sample's class channel) and checks that the crop it is given is the sample's image, byte for byte."""

    def __init__(self, sample, config, obj_ids, cls: int):
        super().__init__()
        self.s, self.config, self.obj_ids, self.cls = sample, config, obj_ids, cls
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, x):
        self.seen.append(x.clone())
        lab = torch.from_numpy(self.s["labels"])
        seg = torch.nn.functional.one_hot(lab, 1 + len(self.obj_ids)).permute(2, 0, 1)[None].float() * 20 - 10
        k, _, h, w = self.s["vectors"].shape
        vec = torch.zeros(1, len(self.obj_ids), k, 2, h, w)
        vec[0, self.cls - 1] = torch.from_numpy(self.s["vectors"])
        return {"seg": seg, "vec": vec}


@pytest.mark.parametrize("im", [0, 1, 2])
def test_perfect_outputs_through_the_inference_path_give_the_gt_pose(fx, im):
    """No augmentation: the training crop is the one inference cuts for the instance's visible box (same pixels);
    its targets, returned by a 'network', go through the estimator (crop, voting, inverse affine, PnP): ADD < 1 mm."""
    from partpose.estimators.base import Detection2D, Observation
    from partpose.estimators.coarse.keypoint_zoom import ZoomKeypointEstimator
    from partpose.eval.pose_error import add

    root, cat, bop = fx
    ds, cfg = _dataset(fx, augment=False)
    s = ds[(0, 0, im, 0)]
    oid, g, _ = _gt_of(fx, ds, 0, im, s)
    net = PerfectOutputs(s, cfg, ds.obj_ids, ds.cls_of[oid])
    est = ZoomKeypointEstimator(net, {o: cat[o].keypoints for o in cat.obj_ids})
    _, _, gts, inst = ds._load(0, im)
    k = next(i for i, gg in enumerate(gts) if gg.obj_id == oid)
    ys, xs = np.nonzero(inst == k + 1)
    det = Detection2D.from_xyxy(oid, (xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5), 1.0)
    res = est.estimate(Observation(bop.rgb(0, im), bop.camera(0, im)), cat, [det])
    assert torch.equal(net.seen[0][0], torch.from_numpy(s["image"]).float())  # same resampling as training
    assert np.allclose(res.extras[0]["box"], s["box"])
    p = res.poses[0]
    err = add(p.R, p.t, g.cam_from_obj.R, g.cam_from_obj.t, np.asarray(cat[oid].vertices, np.float64))
    assert len(res) == 1 and res.obj_ids == [oid] and err < 1.0


def test_jittered_sample_through_vote_and_pnp_gives_the_gt_pose(fx):
    """A rotated, shifted, rescaled training crop: the estimator's voting + inverse affine + PnP on its targets."""
    from partpose.estimators.base import Detection2D
    from partpose.estimators.coarse.keypoint_zoom import ZoomCrop, ZoomKeypointEstimator
    from partpose.estimators.common.pnp import solve_pnp
    from partpose.eval.pose_error import add

    root, cat, bop = fx
    ds, cfg = _dataset(fx, augment=True)
    s = ds[(0, 0, 1, 2)]
    oid, g, uv = _gt_of(fx, ds, 0, 1, s)
    net = PerfectOutputs(s, cfg, ds.obj_ids, ds.cls_of[oid])
    est = ZoomKeypointEstimator(net, {o: cat[o].keypoints for o in cat.obj_ids})
    out = net(torch.from_numpy(s["image"])[None].float())
    z = ZoomCrop(Detection2D(oid, (0, 0, 10, 10)), tuple(s["box"]), s["crop_from_full"])
    mean, cov, inl, conf, n = est.vote(out["seg"][0].softmax(0), out["vec"][0], z)
    assert n >= 10 and conf > 0.99 and inl.min() > 0.99 and np.abs(mean - uv).max() < 0.01
    pose, _ = solve_pnp(cat[oid].keypoints, mean, bop.camera(0, 1).K, cov=cov)
    assert add(pose.R, pose.t, g.cam_from_obj.R, g.cam_from_obj.t, np.asarray(cat[oid].vertices, np.float64)) < 1.0


def test_dev_metrics_score_both_box_sources(tmp_path):
    """The training loop's dev point (called every --dev-every-images of a long run): ADD(-S) with the shipped part
    detector's boxes and with the GT boxes, over every dev target."""
    from partpose.data.catalog import Catalog
    from partpose.train.tasks import make_task

    dev = make_fixture(tmp_path / "dev", n_images=2, split="test", seed=5, with_targets=True)
    cat = Catalog.from_dir(dev / "models")
    task = make_task("lite0_zoom", {"crop_size": (64, 64), "pretrained": False}, cat)
    torch.manual_seed(0)
    rec = task.dev_metrics(task.build_model(resumed=False), dev)
    assert rec["n_targets"] == 4 and set(rec["add01_oracle_per_object"]) == {1, 2}
    for k in ("score", "add01_mean", "add01_oracle_mean", "detected"):
        assert 0.0 <= rec[k] <= 1.0, k
