"""CPU latency of the ``rgb-keypoint`` preset pipeline on one 640x480 LM-O image (all 8 objects): the keypoint
stage's network, instance separation, RANSAC voting, PnP, and the pipeline total. Target: <= 300 ms on the 2-core
dev machine.

    .venv/bin/python benchmarks/bench_keypoint_latency.py [--weights W] [--threads 2] [--repeats 10]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--weights", default="", help="weights file (default: the shipped model)")
    ap.add_argument("--dataset", default=str(LMO))
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on the shared 2-core box)")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--images", type=int, default=3, help="distinct LM-O images to cycle through")
    args = ap.parse_args()

    import os

    import numpy as np
    import torch

    from partpose.data.bop import BopDataset
    from partpose.estimators.base import Observation
    from partpose.estimators.presets import make_pipeline

    pipe = make_pipeline("rgb-keypoint", None, weights=args.weights or None, threads=args.threads)
    est = pipe.coarse.estimator  # the keypoint estimator (weights loaded here)
    ds = BopDataset(args.dataset, "test")
    sid = ds.scene_ids()[0]
    ims = ds.image_ids(sid)[: args.images]
    obs = [Observation(ds.rgb(sid, i), ds.camera(sid, i)) for i in ims]
    for o in obs:  # warm-up
        pipe.estimate(o)
    rec = {k: [] for k in ("network", "instances", "voting", "pnp", "total")}
    n_est, cpu = [], []
    for r in range(args.repeats):
        o = obs[r % len(obs)]
        t0 = time.perf_counter()
        c0 = time.process_time()
        res = pipe.estimate(o)
        wall = time.perf_counter() - t0
        cpu.append(1000 * (time.process_time() - c0))
        for k in rec:
            rec[k].append(1000 * (res.timings[f"coarse.{k}"] if k != "total" else wall))
        n_est.append(len(res))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    h, w = obs[0].image.shape[:2]
    cfg = est.model.config
    print(f"rgb-keypoint pipeline latency, {w}x{h} image, network input {round(w * cfg.input_scale)}x"
          f"{round(h * cfg.input_scale)} ({cfg.name}), {est.model.n_obj} objects, torch {torch.__version__}, "
          f"{args.threads} threads, {platform.processor() or platform.machine()}, load avg {load:.1f}")
    print(f"{'stage':<10} {'median ms':>10} {'p90 ms':>8}")
    for k, v in rec.items():
        print(f"{k:<10} {statistics.median(v):>10.1f} {np.percentile(v, 90):>8.1f}")
    print(f"process CPU time per image: median {statistics.median(cpu):.1f} ms (all threads; on an idle machine the "
          f"1-thread wall time is about this)")
    print(f"estimates per image: {statistics.mean(n_est):.1f} (repeats {args.repeats})")
    total = statistics.median(rec["total"])
    print(f"target <= 300 ms: {'PASS' if total <= 300 else 'FAIL'} ({total:.0f} ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
