"""Keypoint detector: target encoding <-> decoding round trip, losses with closed forms, attention shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from partpose.models.detector import GAM, DetectorConfig, KeypointDetector, SimAM
from partpose.models.detector_head import decode, detector_losses, draw_targets, focal_loss, geiou_loss


def _perfect_outputs(t: dict, cfg: DetectorConfig, hw):
    """Network outputs that equal the targets: logits +-20 from the heatmap peaks, regressions at the centres."""
    h, w = hw
    heat = torch.from_numpy(t["heatmap"])[None]
    logits = torch.where(heat == 1, torch.tensor(20.0), torch.tensor(-20.0))
    size = torch.zeros(1, 2, h, w)
    off = torch.zeros(1, 2, h, w)
    kps = torch.zeros(1, 2 * cfg.num_keypoints, h, w)
    for i in np.nonzero(t["mask"])[0]:
        iy, ix = divmod(int(t["ind"][i]), w)
        size[0, :, iy, ix] = torch.from_numpy(t["size"][i])
        off[0, :, iy, ix] = torch.from_numpy(t["offset"][i])
        kps[0, :, iy, ix] = torch.from_numpy(t["kps"][i])
    return {"heatmap": logits, "size": size, "offset": off, "keypoints": kps}


def test_targets_decode_back_to_boxes_and_keypoints():
    cfg = DetectorConfig(num_keypoints=3, input_scale=0.5)
    rng = np.random.default_rng(0)
    boxes = np.array([[10.3, 20.7, 60.2, 50.9], [100.0, 40.0, 130.5, 110.25]])  # network-input px
    kps = rng.uniform(0, 150, (2, 3, 2))
    hw = (240 // 4, 320 // 4)
    t = draw_targets(cfg, 4, hw, boxes, np.array([1, 3]), kps)
    assert t["mask"].sum() == 2 and t["heatmap"].max() == 1.0 and (t["heatmap"] == 1).sum() == 2
    dets = decode(_perfect_outputs(t, cfg, hw), cfg, top_k=2, min_score=0.5)[0]
    assert sorted(d.channel for d in dets) == [1, 3]
    for d in dets:
        j = 0 if d.channel == 1 else 1
        # decoded in camera pixels = network pixels / input_scale
        np.testing.assert_allclose(d.box_xyxy, boxes[j] / 0.5, atol=1e-3)
        np.testing.assert_allclose(d.keypoints_xy, kps[j] / 0.5, atol=1e-3)


def test_focal_loss_small_for_perfect_and_large_for_wrong():
    target = torch.zeros(1, 1, 8, 8)
    target[0, 0, 3, 4] = 1.0
    good = torch.where(target == 1, torch.tensor(9.0), torch.tensor(-9.0))
    bad = -good
    assert focal_loss(good, target) < 1e-3
    assert focal_loss(bad, target) > 5.0


def test_geiou_closed_form_for_shifted_squares():
    sq = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert float(geiou_loss(sq, sq)) == pytest.approx(0.0, abs=1e-7)
    moved = sq + torch.tensor([0.5, 0.0])
    # IoU = 0.5 / 1.5; centroid distance^2 0.25; enclosing box 1.5 x 1 -> c^2 3.25 (seed 000 Eq. 4)
    expect = 1 - 1 / 3 + 0.25 / 3.25
    p = moved.clone().requires_grad_(True)
    loss = geiou_loss(p, sq)
    assert float(loss.detach()) == pytest.approx(expect, rel=1e-6)
    loss.backward()
    assert p.grad[:, 0].sum() > 0  # moving back towards the target lowers the loss


def test_geiou_disjoint_hulls_exceed_one():
    sq = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    assert float(geiou_loss(sq + 3.0, sq)) > 1.0


def test_losses_are_finite_and_geiou_option_adds_a_term():
    cfg = DetectorConfig(num_keypoints=3, geiou_weight=1.0)
    hw = (16, 16)
    t = draw_targets(cfg, 2, hw, np.array([[8.0, 8.0, 30.0, 40.0]]), np.array([0]),
                     np.array([[[10.0, 10.0], [25.0, 12.0], [20.0, 35.0]]]))
    batch = {k: torch.from_numpy(v)[None] for k, v in t.items()}
    out = _perfect_outputs(t, cfg, hw)
    losses = detector_losses(out, batch, cfg)
    assert losses["size"] < 1e-6 and losses["off"] < 1e-6 and losses["kp"] < 1e-6 and losses["geiou"] < 1e-5
    out["keypoints"] = out["keypoints"] + 0.2
    worse = detector_losses(out, batch, cfg)
    assert worse["kp"] > 0.05 and worse["geiou"] > 0.01


def test_dense_keypoint_targets_cover_the_cells_near_the_centre_inside_the_box():
    """keypoint_radius_cells r: the centre cell first, then every cell within r of it whose centre lies in the box,
    each with the centre cell's keypoint target; the loss is 0 for outputs equal to the targets at those cells and
    sees an error at an off-centre cell that the one-cell loss ignores."""
    cfg = DetectorConfig(num_keypoints=3, keypoint_radius_cells=2)
    hw = (32, 32)
    boxes = np.array([[20.0, 20.0, 80.0, 70.0], [0.0, 0.0, 6.0, 6.0]])  # a 15x12-cell box; a box in a corner cell
    kps = np.array([[[25.0, 30.0], [60.0, 25.0], [50.0, 65.0]], [[1.0, 1.0], [5.0, 1.0], [3.0, 5.0]]])
    t = draw_targets(cfg, 2, hw, boxes, np.array([0, 1]), kps)
    per = 25
    first = np.nonzero(t["kp_mask"][:per])[0]
    assert len(first) == 25 and t["kp_ind"][0] == t["ind"][0]
    cells = {divmod(int(i), 32) for i in t["kp_ind"][:per]}
    iy, ix = divmod(int(t["ind"][0]), 32)
    assert cells == {(y, x) for y in range(iy - 2, iy + 3) for x in range(ix - 2, ix + 3)}
    np.testing.assert_array_equal(t["kp_tgt"][:per], np.repeat(t["kps"][:1], per, axis=0))
    # the 6x6 px box holds the centres (2 and 6 px) of cells 0 and 1 along each axis: 4 cells
    assert t["kp_mask"][per:2 * per].sum() == 4
    batch = {k: torch.from_numpy(v)[None] for k, v in t.items()}
    out = _perfect_outputs(t, cfg, hw)
    for j in np.nonzero(t["kp_mask"])[0]:
        y, x = divmod(int(t["kp_ind"][j]), 32)
        out["keypoints"][0, :, y, x] = torch.from_numpy(t["kp_tgt"][j])
    assert float(detector_losses(out, batch, cfg)["kp"]) < 1e-7
    y, x = divmod(int(t["kp_ind"][7]), 32)
    out["keypoints"][0, :, y, x] += 1.0
    assert float(detector_losses(out, batch, cfg)["kp"]) > 0.01
    one = {k: v for k, v in batch.items() if not k.startswith("kp_")}
    assert float(detector_losses(out, one, cfg)["kp"]) < 1e-7


def test_attention_modules_keep_shapes_and_simam_is_parameter_free():
    x = torch.randn(2, 16, 9, 11)
    assert SimAM()(x).shape == x.shape and sum(p.numel() for p in SimAM().parameters()) == 0
    assert GAM(16)(x).shape == x.shape


@pytest.mark.parametrize("attention", ["none", "gam+simam"])
def test_detector_output_shapes(attention):
    cfg = DetectorConfig(pretrained=False, attention=attention, num_keypoints=9)
    m = KeypointDetector(cfg, [1, 5, 6]).eval()
    out = m(torch.zeros(1, 3, 96, 128))
    assert out["heatmap"].shape == (1, 3, 24, 32)
    assert out["size"].shape == out["offset"].shape == (1, 2, 24, 32)
    assert out["keypoints"].shape == (1, 18, 24, 32)


def test_training_targets_decode_to_the_gt_visible_boxes_and_keypoints(tmp_path):
    """Without augmentation the crop is the image scaled by input_scale about its centre: decoding the targets gives
    the GT visible boxes (of mask_visib, as continuous edges) and the projected keypoints in camera pixels."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.geometry.camera import project_points
    from partpose.train.data import AugmentConfig
    from partpose.train.detect_data import DetectTrainSet
    from partpose.train.fixture import make_fixture

    root = make_fixture(tmp_path / "fx", n_images=1, width=320, height=240)
    cat = Catalog.from_dir(root / "models")
    kps = {o: np.asarray(cat[o].keypoints) for o in cat.obj_ids}
    cfg = DetectorConfig(pretrained=False, input_scale=0.5, crop_size=(160, 120), num_keypoints=9)
    ds = DetectTrainSet(root, cat.obj_ids, kps, cfg, augment=AugmentConfig(enabled=False), mosaic_p=0.0)
    s = ds[0]
    hw = (120 // 4, 160 // 4)
    dets = decode(_perfect_outputs(s, cfg, hw), cfg, top_k=1, min_score=0.5)[0]
    bop = BopDataset(root, "train_synth")
    cam = bop.camera(0, 0)
    import cv2

    gts = {}
    for g in bop.gt(0, 0):
        ys, xs = np.nonzero(cv2.imread(str(bop.mask_path(0, 0, g.gt_index)), cv2.IMREAD_GRAYSCALE) > 127)
        if len(xs):
            gts[g.obj_id] = (g, [xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5])
    assert len(dets) == len(gts) > 0
    shift = np.array([320 / 2 - (160 / 2 - 0.5) / 0.5, 240 / 2 - (120 / 2 - 0.5) / 0.5])  # crop -> camera offset
    errs = []
    for d in dets:
        g, box = gts[cat.obj_ids[d.channel]]
        got = np.asarray(d.box_xyxy) + np.tile(shift, 2)  # decode gives crop px / s; + the crop's offset
        # edges of the half-resolution instance map: within one network pixel (2 camera px) of the full-res box
        np.testing.assert_allclose(got, box, atol=2.0)
        errs += list(got - box)
        uv = project_points(kps[g.obj_id], g.cam_from_obj, cam)
        np.testing.assert_allclose(np.asarray(d.keypoints_xy) + shift, uv, atol=1e-3)
    assert abs(np.mean(errs)) < 0.5  # no half-pixel convention bias (edges vs first-pixel indices)
