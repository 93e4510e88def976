"""Warm timing of the README main job's pipeline in one process, with each pose checked against the ground truth.

Builds ``make_pipeline(METHOD, catalog)`` for the bundled LM-O RGB-D frame, estimates ``--runs`` times (the first
is the cold one: model caches, viewpoint models, compiled loops), and prints per run the stage timings and per part
the confidence and ADD(-S) / d. Run it with ``PYTHONPATH=<other checkout>/src`` to time another version in the same
session. ``--seeds N``: the run-to-run spread -- the frame estimated with ``MaskFreeConfig.seed`` 0 .. N-1 (the
PPF reference subset and the table plane's RANSAC start), per seed the confident right / wrong count, then their
means and how many seeds meet the issue's bar (>= 7 of 8 confident and right, 0 confident wrong).

    .venv/bin/python benchmarks/bench_depth_pipeline.py [--runs 3] [--method rgbd-registration+refine]
    .venv/bin/python benchmarks/bench_depth_pipeline.py --seeds 8 --runs 2 [--set polish=3 ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(REPO / "src"))

from compare_methods import pipeline_options  # noqa: E402  (beside this script)

from partpose.data.bop import BopDataset  # noqa: E402
from partpose.data.catalog import Catalog  # noqa: E402
from partpose.estimators.base import Observation  # noqa: E402
from partpose.estimators.presets import make_pipeline  # noqa: E402
from partpose.eval.pose_error import add, adi  # noqa: E402

MINI = REPO / "examples" / "lmo_mini"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--method", default="rgbd-registration+refine")
    ap.add_argument("--seeds", type=int, default=0, help="the spread over MaskFreeConfig.seed 0 .. N-1")
    ap.add_argument("--set", dest="maskfree_set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a MaskFreeConfig field, e.g. polish=3 or refs=1000, or a RefineConfig one as refine.FIELD=VALUE "
                         "(repeatable): a knob against the default")
    a = ap.parse_args()
    import partpose

    ds = BopDataset(MINI, "test")
    cat = Catalog.from_dir(MINI / "models")
    obs = Observation(ds.rgb(2, 3), ds.camera(2, 3), ds.depth(2, 3))
    gt = {g.obj_id: g.cam_from_obj for g in ds.gt(2, 3)}
    print(f"{a.method} from {Path(partpose.__file__).parent}; load {os.getloadavg()[0]:.1f}")
    if a.seeds:
        return spread(a, cat, obs, gt)
    pipe = make_pipeline(a.method, cat, **pipeline_options(0, a.maskfree_set))
    for k in range(a.runs):
        t0 = time.perf_counter()
        est = pipe.estimate(obs, cat)
        wall = time.perf_counter() - t0
        stages = {s: round(v, 2) for s, v in est.timings.items() if "." not in s}
        print(f"run {k}: {wall:.2f} s {stages} load {os.getloadavg()[0]:.1f}")
        rows = [f"{oid}:{score:.2f}/{err:.3f}d{'*' if score >= pipe.min_score else ''}"
                for oid, score, err in errors_frac_d(est, cat, gt)]
        print("   obj:confidence/ADD(-S) (* confident):", " ".join(rows))
    return 0


def errors_frac_d(est, cat, gt) -> list[tuple[int, float, float]]:
    """Per estimate of ``est``: (obj_id, confidence, ADD(-S) to the ground truth ``gt`` as a fraction of d)."""
    out = []
    for oid, pose, score, _ in est:
        m = cat[oid]
        err = (adi if m.symmetric else add)(pose.R, pose.t, gt[oid].R, gt[oid].t,
                                            np.asarray(m.vertices[:: max(1, len(m.vertices) // 3000)], np.float64))
        out.append((int(oid), float(score), err / m.diameter))
    return out


def counts(pipe, est, cat, gt) -> tuple[int, int, list[str]]:
    """(confident right, confident wrong, per-part 'obj:confidence/ADD(-S)/d') of ``est``; right: < 0.1 d."""
    got = errors_frac_d(est, cat, gt)
    right = sum(s >= pipe.min_score and e < 0.1 for _, s, e in got)
    wrong = sum(s >= pipe.min_score and e >= 0.1 for _, s, e in got)
    return right, wrong, [f"{oid}:{s:.2f}/{e:.2f}d" for oid, s, e in got]


def spread(a, cat, obs, gt) -> int:
    got = []
    for seed in range(a.seeds):
        pipe = make_pipeline(a.method, cat, **pipeline_options(seed, a.maskfree_set))
        for _ in range(max(a.runs, 1)):  # the last run is timed warm
            t0 = time.perf_counter()
            est = pipe.estimate(obs, cat)
            wall = time.perf_counter() - t0
        right, wrong, rows = counts(pipe, est, cat, gt)
        got.append((right, wrong))
        print(f"seed {seed}: {wall:.2f} s, confident right {right}, wrong {wrong} | {' '.join(rows)} "
              f"load {os.getloadavg()[0]:.1f}", flush=True)
    r, w = np.array(got).T
    print(f"{len(got)} seeds: confident right {r.mean():.2f} (min {r.min()}), confident wrong {w.mean():.2f} "
          f"(max {w.max()}); >= 7 right and 0 wrong in {int(((r >= 7) & (w == 0)).sum())} of {len(got)}")
    return 0


if __name__ == "__main__":
    from partpose.errors import InputError

    try:
        sys.exit(main())
    except InputError as e:  # a bad option: the message, not a traceback
        sys.exit(f"error: {e}")
