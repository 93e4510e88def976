"""2D detection scores on BOP data: recall of the visible GT boxes and AP50 (COCO definition).

Boxes are BOP ``bbox`` (x, y, w, h) in pixels (``scene_gt_info`` ``bbox_visib`` for the truth). GT instances with
``visib_fract`` below ``min_visib_fract`` are "ignore" regions (COCO ``iscrowd``-like: a detection matched to one
is neither a true nor a false positive) and do not count in recall.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GtBox:
    scene_id: int
    im_id: int
    obj_id: int
    bbox_xywh: tuple[float, float, float, float]
    visib_fract: float


@dataclass(frozen=True)
class DetBox:
    scene_id: int
    im_id: int
    obj_id: int
    bbox_xywh: tuple[float, float, float, float]
    score: float


def iou_xywh(a, b) -> float:
    """Intersection over union of two (x, y, w, h) boxes (continuous extents)."""
    ax0, ay0, aw, ah = a
    bx0, by0, bw, bh = b
    iw = min(ax0 + aw, bx0 + bw) - max(ax0, bx0)
    ih = min(ay0 + ah, by0 + bh) - max(ay0, by0)
    inter = max(iw, 0.0) * max(ih, 0.0)
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def _crowd_overlap(det, gt) -> float:
    """COCO's overlap with an ``iscrowd`` region: intersection over the detection's area."""
    dx0, dy0, dw, dh = det
    gx0, gy0, gw, gh = gt
    iw = min(dx0 + dw, gx0 + gw) - max(dx0, gx0)
    ih = min(dy0 + dh, gy0 + gh) - max(dy0, gy0)
    return max(iw, 0.0) * max(ih, 0.0) / (dw * dh) if dw * dh > 0 else 0.0


def top_box_recall(dets: list[DetBox], gts: list[GtBox], iou_thr: float = 0.5,
                   min_visib_fract: float = 0.1) -> dict:
    """Per GT instance (visib_fract >= min): is the highest-scoring detection of its part in its image within
    ``iou_thr``? (LM-O has one instance per part and image.) -> {"recall", "n_gt", "per_object": {obj: recall}}."""
    best: dict[tuple[int, int, int], DetBox] = {}
    for d in dets:
        k = (d.scene_id, d.im_id, d.obj_id)
        if k not in best or d.score > best[k].score:
            best[k] = d
    hits: dict[int, list[bool]] = {}
    for g in gts:
        if g.visib_fract < min_visib_fract:
            continue
        d = best.get((g.scene_id, g.im_id, g.obj_id))
        hits.setdefault(g.obj_id, []).append(d is not None and iou_xywh(d.bbox_xywh, g.bbox_xywh) >= iou_thr)
    n = sum(len(v) for v in hits.values())
    total = sum(sum(v) for v in hits.values())
    return {"recall": total / n if n else float("nan"), "n_gt": n,
            "per_object": {o: float(np.mean(v)) for o, v in sorted(hits.items())}}


def average_precision(dets: list[DetBox], gts: list[GtBox], iou_thr: float = 0.5,
                      min_visib_fract: float = 0.1) -> dict:
    """COCO AP at one IoU threshold: per category, detections in descending score greedily matched to the
    best-overlapping unmatched GT of their image (ignored GTs absorb matches without counting), precision made
    monotone, sampled at 101 recall points; mean over categories with GT. -> {"ap", "per_object"}."""
    per = {}
    cats = sorted({g.obj_id for g in gts if g.visib_fract >= min_visib_fract})
    for c in cats:
        g_c = [g for g in gts if g.obj_id == c]
        by_img: dict[tuple[int, int], list[GtBox]] = {}
        for g in g_c:
            by_img.setdefault((g.scene_id, g.im_id), []).append(g)
        n_pos = sum(g.visib_fract >= min_visib_fract for g in g_c)
        d_c = sorted((d for d in dets if d.obj_id == c), key=lambda d: -d.score)
        used: set[tuple[int, int, int]] = set()
        tp, fp = [], []
        for d in d_c:
            # COCO: regular GTs first; an ignored one (like ``iscrowd``: overlap = intersection / detection area,
            # matched any number of times) only absorbs a detection no regular GT takes
            cands = sorted(by_img.get((d.scene_id, d.im_id), []), key=lambda g: g.visib_fract < min_visib_fract)
            best_j, best_iou, best_ign = -1, iou_thr, False
            for j, g in enumerate(cands):
                ign = g.visib_fract < min_visib_fract
                if (d.scene_id, d.im_id, j) in used and not ign:
                    continue
                if best_j >= 0 and not best_ign and ign:
                    break
                iou = _crowd_overlap(d.bbox_xywh, g.bbox_xywh) if ign else iou_xywh(d.bbox_xywh, g.bbox_xywh)
                if iou < best_iou:
                    continue
                best_j, best_iou, best_ign = j, iou, ign
            if best_j < 0:
                tp.append(0)
                fp.append(1)
            elif best_ign:
                continue
            else:
                used.add((d.scene_id, d.im_id, best_j))
                tp.append(1)
                fp.append(0)
        if n_pos == 0:
            continue
        tpc, fpc = np.cumsum(tp), np.cumsum(fp)
        rec = tpc / n_pos
        prec = tpc / np.maximum(tpc + fpc, np.finfo(float).eps)
        for i in range(len(prec) - 1, 0, -1):
            prec[i - 1] = max(prec[i - 1], prec[i])
        rs = np.linspace(0, 1, 101)
        idx = np.searchsorted(rec, rs, side="left")
        q = np.array([prec[i] if i < len(prec) else 0.0 for i in idx])
        per[c] = float(q.mean())
    return {"ap": float(np.mean(list(per.values()))) if per else float("nan"), "per_object": per}


def gt_boxes(dataset_root, split: str = "test", targets: dict | None = None) -> list[GtBox]:
    """Visible GT boxes of a BOP split (all images, or only those in ``targets`` {(scene, im)})."""
    from partpose.data.bop import BopDataset

    ds = BopDataset(dataset_root, split)
    out = []
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            if targets is not None and (sid, im) not in targets:
                continue
            infos = ds.gt_info(sid, im)
            for g, info in zip(ds.gt(sid, im), infos, strict=True):
                out.append(GtBox(sid, im, g.obj_id, tuple(float(v) for v in info["bbox_visib"]),
                                 float(info["visib_fract"])))
    return out
