"""The part detector against the keypoint network's class-map boxes on a BOP dataset (default ../shared/data/lmo,
the 40 dev images), same run, one thread:

- detection: recall of the visible GT boxes (visib_fract >= 0.1, IoU >= 0.5, top box per part and image) and AP50
  for the detector (with and without its colour re-ranking) and for the class-map blobs (``rgb-keypoint``'s
  detector);
- seed 000's system (``yolo-keypoints``: keypoints + EPnP) and the dense network on either detector's boxes:
  ADD(-S) 0.1 d, Proj2D 5 px, seed 000's keypoint error sigma (Eq. 9, detected instances), time per image;
- latency per 640x480 image: the detector alone and each pipeline.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_detect.py [--weights runs/det/weights_best.pt] \\
        [--refine] --out out/bench_detect
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed_detection(det, root) -> tuple[dict, float]:
    from partpose.train.deveval import detection_scores

    t0 = time.perf_counter()
    res = detection_scores(det, root)
    return res, (time.perf_counter() - t0) / max(res["n_images"], 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--weights", type=Path, default=None, help="detector weights (default: shipped)")
    ap.add_argument("--refine", action="store_true", help="also the +refine presets (slower)")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_detect")
    a = ap.parse_args(argv)
    import torch

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.detect.detector import DetectorStageConfig, KeypointDetectorStage
    from partpose.estimators.presets import make_pipeline
    from partpose.estimators.presets.stages import KeypointStage
    from partpose.estimators.runner import predict_dataset
    from partpose.train.deveval import add_recall

    torch.set_num_threads(1)
    if not (a.data / "test").is_dir():
        print(f"no dataset at {a.data}", file=sys.stderr)
        return 2
    ds = BopDataset(a.data, "test")
    catalog = Catalog.from_dir(ds.models_dir)
    detector = KeypointDetectorStage(DetectorStageConfig(a.weights))
    plain = KeypointDetectorStage(DetectorStageConfig(a.weights, colour_rerank=0.0))
    classmap = KeypointStage()
    table = {"data": str(a.data), "weights": str(a.weights or "shipped"), "load": _load()}
    for name, det in (("detector", detector), ("detector, no colour re-rank", plain),
                      ("class-map (keypoint net)", classmap)):
        res, per_img = timed_detection(det, a.data)
        table[f"detect/{name}"] = {"recall": res["recall"], "ap50": res["ap50"], "n_gt": res["n_gt"],
                                   "kp_sigma_px": res["kp_sigma_px"], "s_per_image": per_img,
                                   "per_object": res["per_object"]}
        print(f"{name:28s} recall {res['recall']:.3f} (of {res['n_gt']})  AP50 {res['ap50']:.3f}  "
              f"sigma {res['kp_sigma_px']:.1f} px  {1000 * per_img:.0f} ms/img", flush=True)
    pipes = [("yolo-keypoints", {"weights": a.weights}), ("rgb-dense", {"detector": classmap}),
             ("rgb-dense", {"detector": detector})]
    if a.refine:
        pipes += [("yolo-keypoints+refine", {"weights": a.weights}), ("rgb-dense+refine", {"detector": detector})]
    for preset, kw in pipes:
        label = preset + (" @detector boxes" if kw.get("detector") is detector else
                          " @class-map boxes" if kw.get("detector") is classmap else "")
        pipe = make_pipeline(preset, catalog, **{k: v for k, v in kw.items() if v is not None})
        t0 = time.perf_counter()
        rows, _ = predict_dataset(pipe, a.data)
        n_img = len({(r.scene_id, r.im_id) for r in ds.targets()})
        dt = (time.perf_counter() - t0) / max(n_img, 1)
        rec = add_recall(rows, a.data)
        table[label] = {"add_s_0.1d": rec["mean"], "proj2d_5px": rec["proj2d_5px"], "proj2d_20px": rec["proj2d_20px"],
                        "detected": rec["detected"], "s_per_image": dt, "per_object": rec["per_object"]}
        print(f"{label:40s} ADD(-S) 0.1d {rec['mean']:.3f}  Proj2D 5px {rec['proj2d_5px']:.3f}  "
              f"20px {rec['proj2d_20px']:.3f}  {1000 * dt:.0f} ms/img", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench_detect.json").write_text(json.dumps(table, indent=1, default=float))
    print(f"wrote {a.out / 'bench_detect.json'} (load at start {table['load']})")
    return 0


def _load() -> str:
    import os

    return " ".join(f"{x:.2f}" for x in os.getloadavg())


if __name__ == "__main__":
    sys.exit(main())
