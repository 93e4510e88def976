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
