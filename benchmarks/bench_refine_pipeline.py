"""Shipped networks with and without refinement on a BOP dataset (default ../shared/data/lmo, the dev set),
same run: ADD(-S) 0.1 d, AR_MSSD, AR_MSPD per target instance (the best-scoring estimate of the object in the
image), time per image, and for verified presets the confidence of right (MSSD < 0.1 d) vs wrong (> 0.3 d) poses,
precision (returned poses within MSSD 0.3 d) and recall at the default threshold; a histogram plot.

    OMP_NUM_THREADS=1 PARTPOSE_CACHE=/tmp/ppcache .venv/bin/python benchmarks/bench_refine_pipeline.py \\
        --presets rgb-dense,rgb-dense+refine --out out/bench_refine

A preset may carry keyword arguments of its factory after '@', e.g. ``rgb-keypoint-zoom@boxes=keypoint-net``;
``verify.<field>=<json>`` / ``search.<field>=<json>`` / ``refine.<field>=<json>`` set one field of the preset's
VerifyConfig / TemplateSearchConfig / RefineConfig, starting from the class defaults (not from a preset's own
config, e.g. the RGB presets' edge-term RefineConfig), e.g. ``rgb-template+refine@verify.pick_shading_weight=0``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def evaluate_rows(ds, cat, ecat, rows, images, min_visib=0.1):
    """Per GT target instance: (obj_id, visib, score, add/d, mssd/d, mspd px) of the best estimate, or None."""
    from refine_basin import model_data, pose_metrics

    by = {}
    for r in rows:
        k = (r.scene_id, r.im_id, r.obj_id)
        if k not in by or r.score > by[k].score:
            by[k] = r
    out, mds = [], {}
    for sid, im in images:
        cam = ds.camera(sid, im)
        for g in ds.gt(sid, im):
            vis = g.info.get("visib_fract", 1.0) if g.info else 1.0
            if vis < min_visib or g.obj_id not in cat:
                continue
            if g.obj_id not in mds:
                mds[g.obj_id] = model_data(cat, ecat, g.obj_id)
            r = by.get((sid, im, g.obj_id))
            if r is None:
                out.append((g.obj_id, vis, 0.0, np.inf, np.inf, np.inf))
                continue
            out.append((g.obj_id, vis, r.score, *pose_metrics(r.cam_from_obj, g.cam_from_obj, mds[g.obj_id], cam.K)))
    return out


def config_kwargs(kwargs: dict) -> dict:
    """``{"verify.x": "0.1", "boxes": "detector"}`` -> ``{"verify": VerifyConfig(x=0.1), "boxes": "detector"}``."""
    from dataclasses import replace

    from partpose.estimators.coarse.template import TemplateSearchConfig
    from partpose.estimators.refine.region import RefineConfig
    from partpose.estimators.verify.verifier import VerifyConfig

    classes = {"verify": VerifyConfig, "search": TemplateSearchConfig, "refine": RefineConfig}
    out = {k: v for k, v in kwargs.items() if "." not in k}
    for k, v in kwargs.items():
        if "." in k:
            group, field = k.split(".", 1)
            if group not in classes:
                raise SystemExit(f"{k}: only {sorted(classes)} configs can be set field by field")
            val = json.loads(v)
            out[group] = replace(out.get(group, classes[group]()), **{field: tuple(val) if isinstance(val, list) else val})
    return out


def metrics(ev):
    from partpose.eval.bop19 import MSPD_THS, MSSD_THS

    e = np.array([x[3:] for x in ev], float)
    return {"add_s_0.1d": float(np.mean(e[:, 0] < 0.1)),
            "ar_mssd": float(np.mean([np.mean(e[:, 1] < t) for t in MSSD_THS])),
            "ar_mspd": float(np.mean([np.mean(e[:, 2] < t) for t in MSPD_THS])), "n": len(ev)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--presets", default="rgb-dense,rgb-dense+refine")
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--rgb-only", action="store_true", help="drop depth even where the dataset has it")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation
    from partpose.estimators.presets import make_pipeline

    ds = BopDataset(a.data)
    cat = Catalog.from_dir(ds.models_dir)
    ecat = Catalog.from_dir(ds.models_eval_dir) if ds.models_eval_dir.is_dir() else cat
    images = sorted({(t.scene_id, t.im_id) for t in ds.targets()})[: a.images]
    report = {}
    for name in re.split(r",(?![^\[]*\])", a.presets):  # commas inside [...] belong to a JSON value
        preset, _, args = name.partition("@")
        kwargs = config_kwargs(dict(kv.split("=", 1) for kv in args.split(";") if kv))
        pipe = make_pipeline(preset, cat, **kwargs)
        # warm-up: network weights and viewpoint models load outside the timings
        sid, im = images[0]
        d0 = None if a.rgb_only or not ds.has_depth(sid, im) else ds.depth(sid, im)
        pipe.estimate(Observation(ds.rgb(sid, im), ds.camera(sid, im), d0), cat)
        t0 = time.perf_counter()
        rows, timings = [], []
        targets = {}
        for t in ds.targets():
            targets.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
        for sid, im in images:
            depth = None if a.rgb_only or not ds.has_depth(sid, im) else ds.depth(sid, im)
            obs = Observation(ds.rgb(sid, im), ds.camera(sid, im), depth)
            est = pipe.estimate(obs, cat.subset(sorted(targets[(sid, im)])) if hasattr(cat, "subset") else cat)
            rows += est.to_results(sid, im, est.timings.get("total", -1.0))
            timings.append(est.timings)
        wall = time.perf_counter() - t0
        ev = evaluate_rows(ds, cat, ecat, rows, images)
        m = metrics(ev)
        m["s_per_image"] = wall / max(len(images), 1)
        stage = {k: float(np.mean([t.get(k, 0.0) for t in timings])) for k in ("detect", "coarse", "refine", "verify")}
        m["stage_s"] = stage
        thr = pipe.min_score
        if pipe.verifier is not None:
            sc = np.array([x[2] for x in ev])
            mssd = np.array([x[4] for x in ev])
            right, wrong = sc[mssd < 0.1], sc[mssd > 0.3]
            ret = np.array([r.score >= thr for r in rows])
            acc = sc >= thr
            m["verifier"] = {"threshold": thr, "right_median": float(np.median(right)) if len(right) else None,
                             "wrong_median": float(np.median(wrong)) if len(wrong) else None,
                             "n_right": int(len(right)), "n_wrong": int(len(wrong)),
                             "returned": int(acc.sum()), "rows_above": int(ret.sum()),
                             "precision_mssd_0.3d": float(np.mean(mssd[acc] < 0.3)) if acc.any() else None,
                             "recall_mssd_0.3d": float(np.mean(acc & (mssd < 0.3))),
                             "scores_right": right.tolist(), "scores_wrong": wrong.tolist()}
        report[name] = m
        v = m.get("verifier", {})
        print(f"{name:26s} ADD(-S)0.1d {m['add_s_0.1d']:.3f}  AR_MSSD {m['ar_mssd']:.3f}  AR_MSPD {m['ar_mspd']:.3f}  "
              f"n {m['n']}  {m['s_per_image']:.2f} s/image  stages {json.dumps({k: round(x, 3) for k, x in stage.items()})}"
              + (f"  verifier thr {thr:.2f}: returned {v['returned']}, precision {v['precision_mssd_0.3d']}, "
                 f"recall {v['recall_mssd_0.3d']:.3f}, right median {v['right_median']}, wrong median "
                 f"{v['wrong_median']}" if v else ""), flush=True)
    if a.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bench_refine.json").write_text(json.dumps(report, indent=1))
        ver = [(n, m["verifier"]) for n, m in report.items() if "verifier" in m]
        if ver:
            fig, axs = plt.subplots(1, len(ver), figsize=(5 * len(ver), 3.4), squeeze=False)
            for ax, (n, v) in zip(axs[0], ver):
                bins = np.linspace(0, 1, 21)
                ax.hist(v["scores_wrong"], bins, alpha=0.6, label=f"wrong (MSSD > 0.3 d), n={v['n_wrong']}")
                ax.hist(v["scores_right"], bins, alpha=0.6, label=f"right (MSSD < 0.1 d), n={v['n_right']}")
                ax.axvline(v["threshold"], color="k", ls="--", label=f"threshold {v['threshold']:.2f}")
                ax.set_title(n)
                ax.set_xlabel("verifier confidence")
                ax.legend(fontsize=7)
            fig.tight_layout()
            fig.savefig(a.out / "verifier_scores.png", dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
