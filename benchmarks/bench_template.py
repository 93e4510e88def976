"""Template-search presets on LM-O dev images (RGB only) with running figures: ADD(-S) 0.1 d, AR_MSSD, AR_MSPD
over the target instances so far, printed every ``--every`` images (a run cut short still says what it measured),
and at the end the verifier's confident count and precision (MSSD < 0.3 d) as ``bench_refine_pipeline.py``.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_template.py --presets rgb-template-both+refine --images 40
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--presets", default="rgb-template+refine")
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--search", default="", help="TemplateSearchConfig overrides as JSON (default: the preset's)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    from bench_refine_pipeline import evaluate_rows, metrics

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation
    from partpose.estimators.presets import make_pipeline

    ds = BopDataset(a.data)
    cat = Catalog.from_dir(ds.models_dir)
    ecat = Catalog.from_dir(ds.models_eval_dir) if ds.models_eval_dir.is_dir() else cat
    images = sorted({(t.scene_id, t.im_id) for t in ds.targets()})[a.first: a.first + a.images]
    targets: dict = {}
    for t in ds.targets():
        targets.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    report = {}
    for name in a.presets.split(","):
        over = {}
        if a.search:
            from dataclasses import replace

            from partpose.estimators.coarse.template import TemplateSearchConfig

            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(a.search).items()}
            over["search"] = replace(TemplateSearchConfig(), **kw)
        pipe = make_pipeline(name, cat, **over)
        sid, im = images[0]  # warm-up: weights and viewpoint models load outside the timings
        pipe.estimate(Observation(ds.rgb(sid, im), ds.camera(sid, im)), cat.subset(sorted(targets[(sid, im)])))
        rows, wall, timings = [], 0.0, []
        for i, (sid, im) in enumerate(images):
            t0 = time.perf_counter()
            est = pipe.estimate(Observation(ds.rgb(sid, im), ds.camera(sid, im)), cat.subset(sorted(targets[(sid, im)])))
            wall += time.perf_counter() - t0
            rows += est.to_results(sid, im, est.timings.get("total", -1.0))
            timings.append(est.timings)
            if (i + 1) % a.every == 0 or i + 1 == len(images):
                m = metrics(evaluate_rows(ds, cat, ecat, rows, images[: i + 1]))
                print(f"{name} {i + 1} images: ADD(-S)0.1d {m['add_s_0.1d']:.3f} AR_MSSD {m['ar_mssd']:.3f} AR_MSPD "
                      f"{m['ar_mspd']:.3f} n {m['n']} {wall / (i + 1):.2f} s/image", flush=True)
        ev = evaluate_rows(ds, cat, ecat, rows, images)
        m = metrics(ev)
        m["s_per_image"] = wall / len(images)
        m["stage_s"] = {k: float(np.mean([t.get(k, 0.0) for t in timings])) for k in ("detect", "coarse", "refine",
                                                                                      "verify")}
        thr = pipe.min_score
        sc, mssd = np.array([x[2] for x in ev]), np.array([x[4] for x in ev])
        acc = sc >= thr
        m["verifier"] = {"threshold": thr, "returned": int(acc.sum()),
                         "precision_mssd_0.3d": float(np.mean(mssd[acc] < 0.3)) if acc.any() else None,
                         "recall_mssd_0.3d": float(np.mean(acc & (mssd < 0.3)))}
        report[name] = m
        print(name, json.dumps(m), flush=True)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bench_template.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
