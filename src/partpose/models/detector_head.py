"""Targets, losses and decoding of the CenterNet-style detector head (``models/detector.py``).

Frames/units: network-input pixels (camera pixels x ``input_scale``) unless a name says ``_full`` (camera pixels);
cells are ``out_stride`` input pixels. Object targets are padded to ``max_objects`` per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from partpose.models.detector import DetectorConfig

MAX_OBJECTS = 32


def draw_targets(cfg: DetectorConfig, num_classes: int, out_hw: tuple[int, int], boxes_xyxy: np.ndarray,
                 classes: np.ndarray, keypoints_xy: np.ndarray) -> dict[str, np.ndarray]:
    """Dense + padded targets for one image. ``boxes_xyxy`` (N, 4) input px, ``classes`` (N,) heatmap channels,
    ``keypoints_xy`` (N, K, 2) input px (may lie outside the image). -> heatmap (C, h, w) float32 in [0, 1] and,
    per object slot, ``ind`` (flat cell), ``mask``, ``size`` (log w, h in cells), ``offset`` (centre - cell),
    ``kps`` ((kp - centre) / sqrt(w h), flattened 2K). With ``cfg.keypoint_radius_cells`` r > 0 also ``kp_ind``,
    ``kp_mask``, ``kp_tgt``: the same keypoint targets at every cell within Chebyshev radius r of the centre cell and
    inside the box (up to (2r + 1)^2 per part; the network reads the peak cell at inference, which is rarely
    exactly the centre cell)."""
    h, w = out_hw
    s = cfg.out_stride
    k = cfg.num_keypoints
    hm = np.zeros((num_classes, h, w), np.float32)
    ind = np.zeros(MAX_OBJECTS, np.int64)
    mask = np.zeros(MAX_OBJECTS, np.float32)
    size = np.zeros((MAX_OBJECTS, 2), np.float32)
    offset = np.zeros((MAX_OBJECTS, 2), np.float32)
    kps = np.zeros((MAX_OBJECTS, 2 * k), np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r = int(cfg.keypoint_radius_cells)
    per = (2 * r + 1) ** 2
    kp_ind = np.zeros(MAX_OBJECTS * per, np.int64)
    kp_mask = np.zeros(MAX_OBJECTS * per, np.float32)
    kp_tgt = np.zeros((MAX_OBJECTS * per, 2 * k), np.float32)
    for i, (box, c, kp) in enumerate(zip(boxes_xyxy, classes, keypoints_xy, strict=True)):
        if i >= MAX_OBJECTS:
            break
        bw, bh = box[2] - box[0], box[3] - box[1]
        cx, cy = (box[0] + box[2]) / 2 / s, (box[1] + box[3]) / 2 / s  # centre in cells
        ix, iy = int(np.clip(np.floor(cx), 0, w - 1)), int(np.clip(np.floor(cy), 0, h - 1))
        sigma = max(cfg.heatmap_sigma_frac * np.sqrt(bw * bh) / s, 0.5)
        g = np.exp(-((xs - ix) ** 2 + (ys - iy) ** 2) / (2 * sigma**2))
        np.maximum(hm[c], g, out=hm[c])
        hm[c, iy, ix] = 1.0
        ind[i] = iy * w + ix
        mask[i] = 1.0
        size[i] = np.log(np.maximum([bw / s, bh / s], 1e-3))
        offset[i] = (cx - ix, cy - iy)
        centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
        kps[i] = ((kp - centre) / np.sqrt(max(bw * bh, 1.0))).reshape(-1)
        if r > 0:
            # cells whose centre lies in the box (edges in cells: box / s), at most r from the centre cell
            cx0, cx1 = max(ix - r, int(np.ceil(box[0] / s - 0.5)), 0), min(ix + r, int(np.floor(box[2] / s - 0.5)), w - 1)
            cy0, cy1 = max(iy - r, int(np.ceil(box[1] / s - 0.5)), 0), min(iy + r, int(np.floor(box[3] / s - 0.5)), h - 1)
            cells = [(ix, iy)] + [(x, y) for y in range(cy0, cy1 + 1) for x in range(cx0, cx1 + 1) if (x, y) != (ix, iy)]
            for j, (x, y) in enumerate(cells[:per]):
                kp_ind[i * per + j] = y * w + x
                kp_mask[i * per + j] = 1.0
                kp_tgt[i * per + j] = kps[i]
    out = {"heatmap": hm, "ind": ind, "mask": mask, "size": size, "offset": offset, "kps": kps}
    if r > 0:
        out.update(kp_ind=kp_ind, kp_mask=kp_mask, kp_tgt=kp_tgt)
    return out


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Penalty-reduced pixel-wise focal loss ("Objects as Points", Eq. 1): alpha 2, beta 4, over the positives."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_loss = torch.log(p) * (1 - p).pow(2) * pos
    neg_loss = torch.log(1 - p) * p.pow(2) * (1 - target).pow(4) * neg
    n = pos.sum().clamp(min=1.0)
    return -(pos_loss.sum() + neg_loss.sum()) / n


def _gather(feat: torch.Tensor, ind: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w), (B, M) flat indices -> (B, M, C)."""
    b, c = feat.shape[:2]
    f = feat.view(b, c, -1).permute(0, 2, 1)
    return f.gather(1, ind.unsqueeze(-1).expand(-1, -1, c))


def polygon_area(poly: torch.Tensor) -> torch.Tensor:
    """Shoelace area of a polygon (V, 2) in order (either orientation) -> scalar >= 0."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * (x * y.roll(-1) - x.roll(-1) * y).sum().abs()


def _convex_hull(pts: torch.Tensor) -> torch.Tensor:
    """Counter-clockwise convex hull (Andrew's monotone chain) of (N, 2) points; indices picked without gradient,
    the returned vertices keep it."""
    import cv2

    idx = cv2.convexHull(pts.detach().cpu().numpy().astype(np.float32), clockwise=False, returnPoints=False)
    return pts[torch.as_tensor(idx.reshape(-1), dtype=torch.long)]


def _clip(subject: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Sutherland-Hodgman: the part of a polygon left of the directed edge a->b (counter-clockwise clip)."""
    out = []
    n = subject.shape[0]

    def side(p):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    for i in range(n):
        p, q = subject[i], subject[(i + 1) % n]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            t = sp / (sp - sq)
            out.append(p + t * (q - p))
    return torch.stack(out) if out else subject[:0]


def geiou_loss(kps_pred: torch.Tensor, kps_gt: torch.Tensor) -> torch.Tensor:
    """Seed 000 Eq. 4: 1 - IoU(hull(pred), hull(gt)) + rho^2(centroids) / c^2, with c the diagonal of the box
    enclosing both point sets (DIoU term). ``kps_*`` (K, 2) in any common unit -> scalar."""
    hp, hg = _convex_hull(kps_pred), _convex_hull(kps_gt)
    inter = hp
    for i in range(hg.shape[0]):
        if inter.shape[0] == 0:
            break
        inter = _clip(inter, hg[i], hg[(i + 1) % hg.shape[0]])
    a_i = polygon_area(inter) if inter.shape[0] >= 3 else kps_pred.sum() * 0.0
    a_p, a_g = polygon_area(hp), polygon_area(hg)
    iou = a_i / (a_p + a_g - a_i).clamp(min=1e-9)
    both = torch.cat([kps_pred, kps_gt])
    c2 = ((both.max(0).values - both.min(0).values) ** 2).sum().clamp(min=1e-9)
    rho2 = ((kps_pred.mean(0) - kps_gt.mean(0)) ** 2).sum()
    return 1.0 - iou + rho2 / c2


def detector_losses(out: dict, batch: dict, cfg: DetectorConfig) -> dict[str, torch.Tensor]:
    """Total loss and its parts for one batch (targets from ``draw_targets``, stacked)."""
    hm = focal_loss(out["heatmap"], batch["heatmap"])
    m = batch["mask"]
    n = m.sum().clamp(min=1.0)
    mw = m.unsqueeze(-1)
    size = (F.l1_loss(_gather(out["size"], batch["ind"]), batch["size"], reduction="none") * mw).sum() / n
    off = (F.l1_loss(_gather(out["offset"], batch["ind"]), batch["offset"], reduction="none") * mw).sum() / n
    kp_pred = _gather(out["keypoints"], batch["ind"])
    if "kp_ind" in batch:  # dense: every cell near the centre (cfg.keypoint_radius_cells), each cell counted once
        dense = _gather(out["keypoints"], batch["kp_ind"])
        km = batch["kp_mask"]
        kp = (F.smooth_l1_loss(dense, batch["kp_tgt"], beta=0.05, reduction="none") * km.unsqueeze(-1)).sum() / (
            km.sum().clamp(min=1.0) * dense.shape[-1])
    else:
        kp = (F.smooth_l1_loss(kp_pred, batch["kps"], beta=0.05, reduction="none") * mw).sum() / (n * kp_pred.shape[-1])
    loss = hm + cfg.size_weight * size + cfg.offset_weight * off + cfg.keypoint_weight * kp
    res = {"loss": loss, "hm": hm, "size": size, "off": off, "kp": kp}
    if cfg.geiou_weight > 0:
        k = cfg.num_keypoints
        sel = m.bool()
        pred, gt = kp_pred[sel].view(-1, k, 2), batch["kps"][sel].view(-1, k, 2)
        g = torch.stack([geiou_loss(p, q) for p, q in zip(pred, gt, strict=True)]).mean() if len(pred) else loss * 0
        res["geiou"] = g
        res["loss"] = loss + cfg.geiou_weight * g
    return res


@dataclass(frozen=True)
class RawDetection:
    """One decoded peak, camera pixels: ``box_xyxy`` (4,), ``keypoints_xy`` (K, 2), heatmap channel, score."""

    channel: int
    score: float
    box_xyxy: np.ndarray
    keypoints_xy: np.ndarray


@torch.no_grad()
def decode(out: dict, cfg: DetectorConfig, top_k: int = 3, min_score: float = 0.05) -> list[list[RawDetection]]:
    """Peaks of each class heatmap (3x3 max-pool NMS), up to ``top_k`` per class and image, in camera pixels."""
    heat = torch.sigmoid(out["heatmap"])
    keep = F.max_pool2d(heat, 3, 1, 1).eq(heat)
    heat = heat * keep
    b, c, h, w = heat.shape
    s = cfg.out_stride
    k = cfg.num_keypoints
    res: list[list[RawDetection]] = []
    scores, inds = heat.view(b, c, -1).topk(min(top_k, h * w), dim=-1)
    for bi in range(b):
        dets = []
        for ci in range(c):
            for sc, ind in zip(scores[bi, ci].tolist(), inds[bi, ci].tolist(), strict=True):
                if sc < min_score:
                    continue
                iy, ix = divmod(ind, w)
                ox, oy = out["offset"][bi, :, iy, ix].tolist()
                lw, lh = out["size"][bi, :, iy, ix].tolist()
                cx, cy = (ix + ox) * s, (iy + oy) * s
                bw, bh = np.exp(lw) * s, np.exp(lh) * s
                box = np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
                kp = out["keypoints"][bi, :, iy, ix].view(k, 2).cpu().numpy() * np.sqrt(bw * bh) + [cx, cy]
                dets.append(RawDetection(ci, float(sc), box / cfg.input_scale, kp / cfg.input_scale))
        res.append(dets)
    return res
