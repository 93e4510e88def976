"""Detection scores: AP50 equals pycocotools on random detections; top-box recall by hand."""

from __future__ import annotations

import numpy as np
import pytest

from partpose.eval.detection import DetBox, GtBox, average_precision, iou_xywh, top_box_recall


def test_iou_closed_form():
    assert iou_xywh((0, 0, 2, 2), (1, 0, 2, 2)) == pytest.approx(2 / 6)
    assert iou_xywh((0, 0, 1, 1), (5, 5, 1, 1)) == 0.0


def test_top_box_recall_uses_only_the_best_box_per_part():
    gts = [GtBox(1, 0, 5, (10, 10, 20, 20), 0.9), GtBox(1, 0, 6, (50, 50, 10, 10), 0.05),
           GtBox(1, 1, 5, (0, 0, 10, 10), 0.5)]
    dets = [DetBox(1, 0, 5, (11, 11, 20, 20), 0.4),  # right but not the top one
            DetBox(1, 0, 5, (100, 100, 20, 20), 0.9),
            DetBox(1, 1, 5, (0, 0, 10, 11), 0.3)]
    r = top_box_recall(dets, gts)
    assert r["n_gt"] == 2 and r["recall"] == 0.5  # the 5 % visible instance does not count


def _random_case(seed: int):
    rng = np.random.default_rng(seed)
    gts, dets = [], []
    for im in range(12):
        for obj in (1, 2, 3):
            if rng.random() < 0.8:
                x, y, w, h = rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(10, 60), rng.uniform(10, 60)
                vis = float(rng.choice([0.05, 0.5, 0.9]))
                gts.append(GtBox(0, im, obj, (x, y, w, h), vis))
                if rng.random() < 0.7:  # a detection near it
                    j = rng.normal(0, 6, 4)
                    dets.append(DetBox(0, im, obj, (x + j[0], y + j[1], max(w + j[2], 2), max(h + j[3], 2)),
                                       float(rng.random())))
            for _ in range(int(rng.integers(0, 3))):  # false positives
                dets.append(DetBox(0, im, obj, (*rng.uniform(0, 200, 2), *rng.uniform(10, 60, 2)),
                                   float(rng.random() * 0.8)))
    return gts, dets


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ap50_equals_pycocotools(seed):
    pytest.importorskip("pycocotools", reason="pycocotools is a dev dependency (scripts/setup.sh --dev)")
    import contextlib
    import io

    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gts, dets = _random_case(seed)
    images = sorted({g.im_id for g in gts} | {d.im_id for d in dets})
    coco_gt = {"images": [{"id": i} for i in images], "categories": [{"id": c} for c in (1, 2, 3)],
               "annotations": [{"id": k + 1, "image_id": g.im_id, "category_id": g.obj_id, "bbox": list(g.bbox_xywh),
                                "area": g.bbox_xywh[2] * g.bbox_xywh[3],
                                "iscrowd": int(g.visib_fract < 0.1)} for k, g in enumerate(gts)]}
    with contextlib.redirect_stdout(io.StringIO()):
        c = COCO()
        c.dataset = coco_gt
        c.createIndex()
        cd = c.loadRes([{"image_id": d.im_id, "category_id": d.obj_id, "bbox": list(d.bbox_xywh), "score": d.score}
                        for d in dets])
        ev = COCOeval(c, cd, "bbox")
        ev.params.iouThrs = np.array([0.5])
        ev.params.areaRng = [[0, 1e10]]
        ev.params.areaRngLbl = ["all"]
        ev.params.maxDets = [1000]
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"][0, :, :, 0, 0]  # (recall points, categories)
    ref = float(np.mean([prec[:, k][prec[:, k] > -1].mean() for k in range(prec.shape[1])]))
    mine = average_precision(dets, gts)
    assert len(mine["per_object"]) == 3
    assert mine["ap"] == pytest.approx(ref, abs=1e-9)
