"""Time ``partpose eval`` on the 40 LM-O test images with the GT poses as results; print per-metric times.

Usage: python benchmarks/bench_eval.py [LMO_DIR]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def main(root: Path) -> int:
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import PoseResult, read_results_csv, write_results_csv
    from partpose.eval.bop19 import EvalOptions, evaluate
    from partpose.eval.report import write_outputs

    ds = BopDataset(root)
    rows = []
    for t in ds.targets():
        for g in ds.gt(t.scene_id, t.im_id):
            if g.obj_id == t.obj_id and (g.info or {}).get("visib_fract", 1.0) >= 0.1:
                rows.append(PoseResult(t.scene_id, t.im_id, t.obj_id, 1.0, g.cam_from_obj))
    with tempfile.TemporaryDirectory() as tmp:
        csv = Path(tmp) / "gt.csv"
        write_results_csv(csv, rows)
        t0 = time.perf_counter()
        results = read_results_csv(csv)
        catalog = Catalog.from_dir(ds.models_eval_dir)
        t1 = time.perf_counter()
        res = evaluate(ds, results, catalog, EvalOptions())
        t2 = time.perf_counter()
        write_outputs(Path(tmp) / "out", res)
        t3 = time.perf_counter()
    n_img = len({(t.scene_id, t.im_id) for t in ds.targets()})
    s = res.scores
    print(f"LM-O: {n_img} images, {s['n_targets']} GT targets ({s.get('n_targets_vsd', 0)} with depth/VSD), "
          f"{len(results)} estimates (GT poses)")
    print(f"AR {s['ar']:.4f}  AR_VSD {s['ar_vsd']}  AR_MSSD {s['ar_mssd']:.4f}  AR_MSPD {s['ar_mspd']:.4f}  "
          f"ADD(-S)@0.1d {s['recall_add_s_0.1d']:.4f}  AUC ADD-S {s['auc_add_s']:.6f}")
    print(f"read CSV + catalog: {t1 - t0:.2f} s")
    print(f"evaluate:           {t2 - t1:.2f} s  ({1000 * (t2 - t1) / n_img:.0f} ms / image)")
    print(f"write outputs:      {t3 - t2:.2f} s  (json, report, plots)")
    print(f"total:              {t3 - t0:.2f} s")
    print("per metric (s, summed over all estimate x GT pairs):")
    for k, v in sorted(res.timings.items(), key=lambda kv: -kv[1]):
        print(f"  {k:18s} {v:7.3f}")
    for n in s.get("notes", []):
        print("note:", n)
    return 0


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lmo"
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else default))
