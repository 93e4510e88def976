"""Compare trained runs (e.g. the attention variants at equal budget) with metrics that still move when ADD(-S)
recall is near zero:

- real dev set (LM-O test, 40 images): ADD(-S) recall at 0.1 d / 0.3 d, median 2D error of the voted keypoints
  against the GT projections, fraction of objects with median keypoint error < 10 / 20 px, detection rate;
- held-out synthetic images (never in the runs' training list): foreground recall of the class map and mean cosine
  between predicted and true vectors on object pixels (network quality without the sim-to-real gap).

    python -m partpose.train.compare RUN_DIR... --dev ../shared/data/lmo --synth DIR [--synth-skip 600]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def keypoint_2d_errors(estimator, root, split: str = "test", max_images: int = 40) -> dict:
    from partpose.data.bop import BopDataset
    from partpose.estimators.base import Observation
    from partpose.geometry.camera import project_points

    ds = BopDataset(root, split)
    errs, found, n = [], 0, 0
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid)[:max_images]:
            cam = ds.camera(sid, im)
            res = estimator.estimate(Observation(ds.rgb(sid, im), cam))
            best = res.best_per_object()
            for g in ds.gt(sid, im):
                if g.obj_id not in estimator.keypoints:
                    continue
                n += 1
                if g.obj_id not in best:
                    errs.append(np.inf)
                    continue
                found += 1
                uv = project_points(estimator.keypoints[g.obj_id], g.cam_from_obj, cam)
                kp = res.extras[best[g.obj_id]]["keypoints_2d"]
                errs.append(float(np.median(np.linalg.norm(kp - uv, axis=1))))
    e = np.asarray(errs)
    return {"median_kp_err_px": float(np.median(e)) if len(e) else float("nan"),
            "kp_err_lt10px": float(np.mean(e < 10)), "kp_err_lt20px": float(np.mean(e < 20)),
            "detected": found / max(n, 1), "n": n}


def synthetic_quality(model, keypoints, root, skip: int = 0, n: int = 40) -> dict:
    import torch

    from partpose.train.data import AugmentConfig, KeypointTrainSet, list_images

    items = list_images(root)[skip: skip + n]
    cfg = model.config
    ds = KeypointTrainSet(root, model.obj_ids, keypoints, cfg.input_scale, (320, 256), cfg.out_stride,
                          augment=AugmentConfig(enabled=False), items=items)
    rec, cos = [], []
    for i in range(len(items)):
        s = ds[i]
        with torch.no_grad():
            out = model(torch.from_numpy(s["image"])[None].float())
        lab = torch.from_numpy(s["labels"])
        fg = lab > 0
        if fg.sum() == 0:
            continue
        pl = out["seg"][0].argmax(0)
        rec.append(float(((pl == lab) & fg).sum() / fg.sum()))
        ys, xs = fg.nonzero(as_tuple=True)
        pv = out["vec"][0][lab[ys, xs] - 1, :, :, ys, xs]  # (N, K, 2)
        tv = torch.from_numpy(s["vectors"])[:, :, ys, xs].permute(2, 0, 1)
        cos.append(float((torch.nn.functional.normalize(pv, dim=-1) * tv).sum(-1).mean()))
    return {"synth_fg_recall": float(np.mean(rec)), "synth_vec_cos": float(np.mean(cos)), "synth_images": len(rec)}


def compare(runs, dev, synth=None, synth_skip: int = 0, weights_name: str = "weights_last.pt") -> list[dict]:
    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
    from partpose.train.curve import read_curve
    from partpose.train.deveval import add_recall, predict_dataset

    out = []
    for run in runs:
        run = Path(run)
        est = KeypointPoseEstimator.from_weights(run / weights_name)
        rows, _ = predict_dataset(est, dev)
        r01 = add_recall(rows, dev, threshold=0.1)
        r03 = add_recall(rows, dev, threshold=0.3)
        rec = {"run": str(run), "preset": est.model.config.name, "add01": r01["mean"], "add03": r03["mean"],
               "add01_per_object": r01["per_object"], **keypoint_2d_errors(est, dev)}
        cur = read_curve(run)
        if cur["train"]:
            tail = cur["train"][-20:]
            rec["images_seen"] = cur["train"][-1]["images_seen"]
            rec["final_seg_loss"] = float(np.mean([t["seg"] for t in tail]))
            rec["final_vec_loss"] = float(np.mean([t["vec"] for t in tail]))
        if synth:
            rec.update(synthetic_quality(est.model, est.keypoints, synth, skip=synth_skip))
        out.append(rec)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--dev", required=True)
    ap.add_argument("--synth", default="")
    ap.add_argument("--synth-skip", type=int, default=0)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    res = compare(a.runs, a.dev, a.synth or None, a.synth_skip)
    keys = ["preset", "images_seen", "add01", "add03", "median_kp_err_px", "kp_err_lt10px", "kp_err_lt20px",
            "detected", "final_seg_loss", "final_vec_loss", "synth_fg_recall", "synth_vec_cos"]
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in res:
        print("| " + " | ".join(f"{r.get(k):.3f}" if isinstance(r.get(k), float) else str(r.get(k)) for k in keys) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
