"""CPU latency of the ``rgb-keypoint-zoom`` preset on 640x480 LM-O images (the images' target parts): the part
detector, the zoom-in crops' network (one batch), RANSAC voting, PnP, and the pipeline total. Needs zoom-in weights
(none shipped yet: any ``partpose train --config lite0_zoom`` run's weights; accuracy does not matter here, but an
untrained network finds fewer cells, so voting/PnP are then cheaper or dearer than with trained weights).

    .venv/bin/python benchmarks/bench_keypoint_zoom_latency.py --weights RUN/weights_last.pt [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--weights", required=True, help="zoom-in keypoint weights (lite0_zoom)")
    ap.add_argument("--dataset", default=str(LMO))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--images", type=int, default=3, help="distinct LM-O images to cycle through")
    args = ap.parse_args()

    import numpy as np

    from partpose.data.bop import BopDataset
    from partpose.estimators.presets import make_pipeline
    from partpose.estimators.runner import dataset_catalog, dataset_observation

    ds = BopDataset(args.dataset, "test")
    cat = dataset_catalog(ds)
    pipe = make_pipeline("rgb-keypoint-zoom", cat, weights=args.weights, threads=args.threads)
    keys = sorted({(t.scene_id, t.im_id) for t in ds.targets()})[: args.images]
    obs = [dataset_observation(ds, s, i) for s, i in keys]
    obs = [type(o)(o.image, o.camera) for o in obs]  # RGB only
    for o in obs:  # warm-up (weights, the detector's colour histograms)
        pipe.estimate(o, cat)
    names = ("detect", "coarse.network", "coarse.voting", "coarse.pnp", "total")
    rec = {k: [] for k in names}
    n_hyp = []
    for r in range(args.repeats):
        o = obs[r % len(obs)]
        t0 = time.perf_counter()
        res = pipe.estimate(o, cat)
        wall = time.perf_counter() - t0
        for k in names:
            rec[k].append(1000 * (wall if k == "total" else res.timings[k]))
        n_hyp.append(len(res) + len(res.dropped))  # crops that gave a pose (kept or dropped by the range gate)
    load = os.getloadavg()[0]
    crop = pipe.coarse.get().model.config.crop_size
    print(f"rgb-keypoint-zoom, {args.threads} thread(s), crops {crop[0]}x{crop[1]}, {np.mean(n_hyp):.1f} poses per "
          f"image, {args.repeats} runs over {len(obs)} images, load average {load:.1f}")
    print("| stage | median ms | p90 ms |\n|---|---|---|")
    for k in names:
        v = sorted(rec[k])
        print(f"| {k} | {statistics.median(v):.1f} | {v[min(len(v) - 1, int(0.9 * len(v)))]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
