"""Issue 16: detectors fine-tuned on plain vs translated renders, scored in one run on a BOP dataset (default the 40
LM-O dev images): box recall (top box per part and image, IoU >= 0.5, visib_fract >= 0.1), AP50, seed 000's
keypoint sigma (Eq. 9) and the ``yolo-keypoints`` pose network (keypoints + EPnP): ADD(-S) 0.1 d, Proj2D 5 / 20 px,
per object; plus a paired bootstrap over images of every arm's recall and AP50 minus the first arm's.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_realism_detect.py \\
        --weights start=src/partpose/assets/weights/detector_lmo.pt A=RUN_A/weights_last.pt B=RUN_B/weights_last.pt \\
        --out out/bench_realism_detect

A translator trained towards the dev images has seen their appearance (never their labels): every number of an arm
trained on its renders depends on those images.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def instance_hits(records, ds, iou_thr: float = 0.5, min_visib: float = 0.1) -> dict:
    """(scene, im, obj) -> top box of that part hits its visible GT box (IoU >= thr); GT with visib >= min only."""
    from partpose.eval.detection import iou_xywh

    out = {}
    for sid, im, found, _ in records:
        for g, info in zip(ds.gt(sid, im), ds.gt_info(sid, im), strict=True):
            if float(info["visib_fract"]) < min_visib:
                continue
            mine = [d for d in found if d.obj_id == g.obj_id]
            hit = False
            if mine:
                x, y, w, h = max(mine, key=lambda d: d.score).box_xywh
                hit = iou_xywh((x + 0.5, y + 0.5, w, h), tuple(float(v) for v in info["bbox_visib"])) >= iou_thr
            out[(sid, im, g.obj_id)] = hit
    return out


def bootstrap_ap_recall(records, ds, n_boot: int = 300, seed: int = 0):
    """(recall, AP50) arrays over ``n_boot`` resamplings of the images (fixed seed: the same resamples for every
    arm, so differences are paired). Resampled images get fresh ids so duplicates count twice."""
    import numpy as np

    from partpose.eval.detection import DetBox, GtBox, average_precision, top_box_recall

    per_img = {}
    for sid, im, found, _ in records:
        dets = [(d.obj_id, (d.box_xywh[0] + 0.5, d.box_xywh[1] + 0.5, d.box_xywh[2], d.box_xywh[3]), d.score)
                for d in found]
        gts = [(g.obj_id, tuple(float(v) for v in info["bbox_visib"]), float(info["visib_fract"]))
               for g, info in zip(ds.gt(sid, im), ds.gt_info(sid, im), strict=True)]
        per_img[(sid, im)] = (dets, gts)
    keys = sorted(per_img)
    rng = np.random.default_rng(seed)
    rec, ap = [], []
    for _ in range(n_boot):
        pick = rng.integers(0, len(keys), len(keys))
        D, G = [], []
        for j, k in enumerate(pick):
            dets, gts = per_img[keys[k]]
            D += [DetBox(0, j, o, b, s) for o, b, s in dets]
            G += [GtBox(0, j, o, b, v) for o, b, v in gts]
        rec.append(top_box_recall(D, G)["recall"])
        ap.append(average_precision(D, G)["ap"])
    return np.array(rec), np.array(ap)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--weights", nargs="+", required=True, help="NAME=PATH detector weights, first one the reference")
    ap.add_argument("--colour-rerank", type=float, default=None,
                    help="DetectorStageConfig.colour_rerank for the box scores (default: the stage's; 0: off)")
    ap.add_argument("--boot", type=int, default=300, help="bootstrap resamples of the images")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_realism_detect")
    a = ap.parse_args(argv)
    import numpy as np
    import torch

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage
    from partpose.estimators.presets import make_pipeline
    from partpose.estimators.runner import predict_dataset
    from partpose.train.deveval import add_recall, detection_scores

    torch.set_num_threads(1)
    arms = [w.split("=", 1) for w in a.weights]
    if any(len(x) != 2 or not Path(x[1]).is_file() for x in arms):
        print(f"--weights wants NAME=PATH with existing files, got {a.weights}", file=sys.stderr)
        return 2
    ds = BopDataset(a.data, "test")
    catalog = Catalog.from_dir(ds.models_dir)
    table = {"data": str(a.data), "load_start": _load(), "colour_rerank": a.colour_rerank, "arms": {}}
    boots = {}
    for name, path in arms:
        t0 = time.perf_counter()
        records: list = []
        kw = {} if a.colour_rerank is None else {"colour_rerank": a.colour_rerank}
        det = KeypointDetectorStage(DetectorStageConfig(Path(path), **kw))
        res = detection_scores(det, a.data, records=records)
        hits = instance_hits(records, ds)
        assert len(hits) == res["n_gt"], (len(hits), res["n_gt"])  # the same instances as detection_scores
        boots[name] = bootstrap_ap_recall(records, ds, a.boot)
        pipe = make_pipeline("yolo-keypoints", catalog, weights=Path(path))
        rows, _ = predict_dataset(pipe, a.data)
        pose = add_recall(rows, a.data)
        table["arms"][name] = {
            "weights": path, "recall": res["recall"], "n_gt": res["n_gt"], "ap50": res["ap50"],
            "kp_sigma_px": res["kp_sigma_px"], "recall_per_object": res["per_object"],
            "ap50_per_object": res["ap50_per_object"], "add_s_0.1d": pose["mean"], "proj2d_5px": pose["proj2d_5px"],
            "proj2d_20px": pose["proj2d_20px"], "add_per_object": pose["per_object"],
            "hits": {f"{s}/{i}/{o}": bool(h) for (s, i, o), h in sorted(hits.items())},
            "s": time.perf_counter() - t0, "load": _load()}
        print(f"{name:>8}: recall {res['recall']:.3f} (of {res['n_gt']})  AP50 {res['ap50']:.3f}  sigma "
              f"{res['kp_sigma_px']:.1f} px  ADD(-S) 0.1d {pose['mean']:.3f}  Proj 5px {pose['proj2d_5px']:.3f}  "
              f"20px {pose['proj2d_20px']:.3f}  ({time.perf_counter() - t0:.0f} s, load {_load()})", flush=True)
    for i, (ref, _) in enumerate(arms):  # every pair, paired over the same bootstrap resamples
        for name, _ in arms[i + 1:]:
            dr, da = boots[name][0] - boots[ref][0], boots[name][1] - boots[ref][1]
            h0, h1 = table["arms"][ref]["hits"], table["arms"][name]["hits"]
            d = table[f"{name}-{ref}"] = {
                "recall_diff": table["arms"][name]["recall"] - table["arms"][ref]["recall"],
                "recall_diff_ci90": [float(np.percentile(dr, 5)), float(np.percentile(dr, 95))],
                "ap50_diff": table["arms"][name]["ap50"] - table["arms"][ref]["ap50"],
                "ap50_diff_ci90": [float(np.percentile(da, 5)), float(np.percentile(da, 95))],
                "instances_gained": sum(h1[k] and not h0[k] for k in h0),
                "instances_lost": sum(h0[k] and not h1[k] for k in h0)}
            print(f"{name} - {ref}: recall {d['recall_diff']:+.3f} (90% CI {d['recall_diff_ci90'][0]:+.3f} .. "
                  f"{d['recall_diff_ci90'][1]:+.3f}; +{d['instances_gained']} / -{d['instances_lost']} instances)  "
                  f"AP50 {d['ap50_diff']:+.3f} (90% CI {d['ap50_diff_ci90'][0]:+.3f} .. {d['ap50_diff_ci90'][1]:+.3f})")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench_realism_detect.json").write_text(json.dumps(table, indent=1, default=float))
    print(f"wrote {a.out / 'bench_realism_detect.json'}")
    return 0


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


if __name__ == "__main__":
    sys.exit(main())
