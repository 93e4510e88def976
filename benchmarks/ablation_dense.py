"""Issue 8 ablation at equal training budget on a BOP dev set (default: the 40 real LM-O images, never trained on):
keypoint voting vs dense + PnP-RANSAC vs dense + Patch-PnP, the dense network trained with and without the
occlusion losses (L_mi-2D + L_mc-3D, seed 003).

Each variant: ``predict`` -> BOP results CSV -> the project's BOP19 evaluation (``partpose eval``) -> ADD(-S) at
0.02/0.05/0.1 d, 2 cm 2 deg, 5 cm 5 deg, proj 5 px, AR_MSSD, AR_MSPD, and ADD(-S) 0.1 d recall per visib_fract bin
(instance level, from errors.json). Variants whose results already exist are not predicted again.

    .venv/bin/python benchmarks/ablation_dense.py --out out/ablation \\
        --keypoint runs/lmo_lite0/weights_0032000.pt \\
        --dense runs/dense_lite0/weights_last.pt --dense-noocc runs/dense_lite0_noocc/weights_last.pt

Writes OUT/ablation.json, OUT/ablation.md and OUT/recall_vs_visib.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"
BINS = [(0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.01)]
METRICS = [("recall_add_s_0.02d", "ADD(-S) 0.02d"), ("recall_add_s_0.05d", "ADD(-S) 0.05d"),
           ("recall_add_s_0.1d", "ADD(-S) 0.1d"), ("recall_2cm_2deg", "2cm 2deg"), ("recall_5cm_5deg", "5cm 5deg"),
           ("recall_proj2d_5px", "proj 5px"), ("ar_mssd", "AR_MSSD"), ("ar_mspd", "AR_MSPD")]


def build_estimator(kind: str, weights: str, detector: str | None):
    if kind == "keypoint":
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

        return KeypointPoseEstimator.from_weights(weights)
    from partpose.estimators.coarse.dense import DenseConfig, DensePoseEstimator

    return DensePoseEstimator.from_weights(weights, detector, DenseConfig(pose=kind.split("_")[1]))


def run_variant(name: str, kind: str, weights: str, dataset: Path, out: Path, detector: str | None,
                boxes: str = "detector") -> dict:
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.io import write_json_atomic
    from partpose.data.results import read_results_csv, write_results_csv
    from partpose.eval.bop19 import EvalOptions, evaluate
    from partpose.eval.report import write_outputs
    from partpose.train.deveval import gt_detections, predict_dataset

    vdir = out / name
    vdir.mkdir(parents=True, exist_ok=True)
    csv = vdir / "results.csv"
    meta_path = vdir / "predict.json"
    if not csv.exists():
        est = build_estimator(kind, weights, detector)
        t0 = time.perf_counter()
        rows, times = predict_dataset(est, dataset, detections=gt_detections if boxes == "gt" else None)
        write_results_csv(csv, rows)
        keys = times[0].keys() if times else []
        write_json_atomic(meta_path, {"weights": str(weights), "kind": kind, "boxes": boxes, "images": len(times),
                                      "predict_s": time.perf_counter() - t0,
                                      "mean_ms": {k: 1000 * float(np.mean([t.get(k, 0) for t in times]))
                                                  for k in keys}})
    ds = BopDataset(dataset, "test")
    catalog = Catalog.from_dir(ds.models_eval_dir)
    if not (vdir / "eval" / "scores.json").exists():
        res = evaluate(ds, read_results_csv(csv), catalog, EvalOptions(vsd=False))
        write_outputs(vdir / "eval", res, title=f"{name} on {dataset}")
    scores = json.loads((vdir / "eval" / "scores.json").read_text())
    errors = json.loads((vdir / "eval" / "errors.json").read_text())
    recs = errors["records"] if isinstance(errors, dict) else errors
    by_bin = []
    for lo, hi in BINS:
        sel = [r for r in recs if r["valid"] and lo <= r["visib_fract"] < hi]
        ok = [r for r in sel if r["errors"] and r["errors"]["add_s_over_d"] is not None
              and r["errors"]["add_s_over_d"] < 0.1]
        by_bin.append({"bin": [lo, min(hi, 1.0)], "n": len(sel), "recall": len(ok) / len(sel) if sel else None})
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return {"name": name, "kind": kind, "weights": str(weights), **{k: scores.get(k) for k, _ in METRICS},
            "n_targets": scores.get("n_targets"), "recall_vs_visib": by_bin, "mean_ms": meta.get("mean_ms", {})}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--dataset", default=str(LMO))
    ap.add_argument("--keypoint", required=True, help="keypoint-network weights at the same budget")
    ap.add_argument("--dense", default="", help="dense weights trained with the occlusion losses")
    ap.add_argument("--dense-noocc", default="", help="dense weights trained without them")
    ap.add_argument("--detector", default="", help="keypoint weights giving the dense boxes (default: shipped)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--boxes", default="detector", choices=["detector", "gt"],
                    help="detector: the keypoint network's instance masks (deployable); gt: oracle visible boxes "
                         "for every estimator (isolates the pose stage from detection)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    det = args.detector or None
    variants = [("keypoint", "keypoint", args.keypoint)]
    if args.dense:
        variants += [("dense_pnp_occ", "dense_pnp", args.dense), ("dense_patch_occ", "dense_patch", args.dense)]
    if args.dense_noocc:
        variants += [("dense_pnp_noocc", "dense_pnp", args.dense_noocc),
                     ("dense_patch_noocc", "dense_patch", args.dense_noocc)]
    rows = []
    for name, kind, w in variants:
        t0 = time.perf_counter()
        rows.append(run_variant(name, kind, w, Path(args.dataset), out, det, args.boxes))
        print(f"{name}: ADD(-S) 0.1d {rows[-1]['recall_add_s_0.1d']:.3f} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
    from partpose.data.io import write_json_atomic

    write_json_atomic(out / "ablation.json", {"dataset": args.dataset, "boxes": args.boxes, "variants": rows})
    head = "| variant | " + " | ".join(h for _, h in METRICS) + " | " + " | ".join(
        f"visib {lo:.1f}-{min(hi, 1):.1f}" for lo, hi in BINS) + " |"
    lines = [head, "|" + "---|" * (1 + len(METRICS) + len(BINS))]
    for r in rows:
        cells = [f"{r[k]:.3f}" if r[k] is not None else "-" for k, _ in METRICS]
        cells += [f"{b['recall']:.3f} (n={b['n']})" if b["recall"] is not None else "-" for b in r["recall_vs_visib"]]
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    md = "\n".join(lines) + "\n"
    (out / "ablation.md").write_text(md)
    print(md)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    xs = np.arange(len(BINS))
    wdt = 0.8 / len(rows)
    for i, r in enumerate(rows):
        ax.bar(xs + i * wdt, [b["recall"] or 0 for b in r["recall_vs_visib"]], wdt, label=r["name"])
    ax.set_xticks(xs + 0.4 - wdt / 2, [f"{lo:.1f}-{min(hi, 1):.1f}" for lo, hi in BINS])
    ax.set_xlabel("visib_fract")
    ax.set_ylabel("ADD(-S) < 0.1 d recall")
    ax.set_title(f"LM-O dev, {args.boxes} boxes: recall against visibility (equal budget)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "recall_vs_visib.png", dpi=120)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
