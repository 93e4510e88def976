"""CPU latency per 640x480 LM-O image (8 objects) of the dense-correspondence estimator (detection by the keypoint
network's instance masks + dense network on the zoomed crops + PnP-RANSAC or Patch-PnP), beside the keypoint
estimator, measured in the same run on the same images.

    .venv/bin/python benchmarks/bench_dense_latency.py [--dense W] [--keypoint W] [--threads 1] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dense", default="", help="dense weights (default: the shipped model)")
    ap.add_argument("--keypoint", default="", help="keypoint weights, also the dense detector (default: shipped)")
    ap.add_argument("--dataset", default=str(LMO))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--images", type=int, default=3)
    args = ap.parse_args()

    import numpy as np
    import torch

    from partpose.data.bop import BopDataset
    from partpose.estimators.base import Observation
    from partpose.estimators.coarse.dense import DEFAULT_DENSE_WEIGHTS, DenseConfig
    from partpose.estimators.presets import make_pipeline
    from partpose.models.dense import load_dense_weights

    kp_pipe = make_pipeline("rgb-keypoint", None, weights=args.keypoint or None, threads=args.threads)
    kp = kp_pipe.coarse.estimator
    dense_model = load_dense_weights(args.dense or DEFAULT_DENSE_WEIGHTS)[0].to(memory_format=torch.channels_last)
    # the preset pipelines, sharing one keypoint network (the dense presets' detector) and one dense model
    estimators = {"keypoint": kp_pipe,
                  "dense_pnp": make_pipeline("rgb-dense", None, network=dense_model, detector=kp_pipe.coarse,
                                             dense=DenseConfig(pose="pnp")),
                  "dense_patch": make_pipeline("rgb-dense", None, network=dense_model, detector=kp_pipe.coarse,
                                               dense=DenseConfig(pose="patch"))}
    ds = BopDataset(args.dataset, "test")
    sid = ds.scene_ids()[0]
    obs = [Observation(ds.rgb(sid, i), ds.camera(sid, i)) for i in ds.image_ids(sid)[: args.images]]
    for e in estimators.values():  # warm-up
        for o in obs:
            e.estimate(o)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"latency per {obs[0].image.shape[1]}x{obs[0].image.shape[0]} image, {kp.model.n_obj} objects, torch "
          f"{torch.__version__}, {args.threads} threads, {platform.processor() or platform.machine()}, load avg "
          f"{load:.1f}; dense crops {dense_model.config.input_size}px")
    summary = {}
    for name, e in estimators.items():
        stages: dict[str, list] = {}
        n_est = []
        for r in range(args.repeats):  # interleaved images, same order for every estimator
            o = obs[r % len(obs)]
            t0 = time.perf_counter()
            res = e.estimate(o)
            wall = 1000 * (time.perf_counter() - t0)
            for k, v in res.timings.items():
                stages.setdefault(k, []).append(1000 * v if k != "total" else wall)
            n_est.append(len(res))
        summary[name] = statistics.median(stages["total"])
        parts = ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in stages.items() if k != "total")
        print(f"{name:<12} total median {summary[name]:7.1f} ms  p90 {np.percentile(stages['total'], 90):7.1f}  "
              f"({parts}); {statistics.mean(n_est):.1f} estimates/image")
    for name in ("dense_pnp", "dense_patch"):
        print(f"{name} / keypoint: {summary[name] / summary['keypoint']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
