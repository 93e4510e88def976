"""``partpose eval DATASET_DIR RESULTS_CSV --out OUT_DIR``: BOP19 scores (AR_VSD/MSSD/MSPD) and the seeds' recalls.

Writes atomically ``OUT_DIR/scores.json`` (written last: its presence means the run finished), ``errors.json``
(per GT instance), ``report.md`` with per-object tables and ``recall_*.png`` plots.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = "Score a BOP results CSV on a BOP dataset (BOP19 AR + ADD(-S), 2D proj, n cm n deg, ADD-S AUC)."


@dataclass(frozen=True)
class Config:
    dataset: Path = arg(help="BOP dataset folder (with models_eval/ or models/, test/, test_targets_bop19.json)",
                        positional=True)
    results: Path = arg(help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time; mm)", positional=True)
    out: Path = arg(help="output folder for scores.json, errors.json, report.md and plots", flag="--out")
    split: str = arg("test", help="dataset split folder")
    targets: str = arg("test_targets_bop19.json", help="targets file in the dataset folder")
    vsd: bool = arg(True, help="compute VSD on images with depth (needs the renderer)")
    units: str = arg("mm", help="units of the model files", choices=["mm", "m"])
    max_points: int | None = arg(None, help="subsample model points to about this many (faster, not BOP-exact)")
    vsd_pixel_convention: str = arg("bop_toolkit", choices=["bop_toolkit", "geometric"],
                                    help="where VSD's depth renders sample pixel (u, v): at (u+0.5, v+0.5) as "
                                         "bop_toolkit's renderer, or at (u, v) (docs/eval.md)")
    visib_gt_min: float = arg(0.1, help="GTs less visible than this are not counted; -1: the inst_count most "
                                        "visible ones (bop_toolkit's eval_bop19_pose default)")


def main(config: Config) -> int:
    import time

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import read_results_csv
    from partpose.eval.bop19 import EvalOptions, evaluate
    from partpose.eval.report import write_outputs

    console = Console(stderr=True)
    ds = BopDataset(config.dataset, config.split)
    results = read_results_csv(config.results)
    catalog = Catalog.from_dir(ds.models_eval_dir, units=config.units)
    opt = EvalOptions(vsd=config.vsd, max_points=config.max_points, targets_name=config.targets,
                      vsd_pixel_convention=config.vsd_pixel_convention, visib_gt_min=config.visib_gt_min)
    t0 = time.perf_counter()
    with Progress(TextColumn("eval"), BarColumn(), MofNCompleteColumn(), TextColumn("images"), TimeElapsedColumn(),
                  console=console, transient=False) as bar:
        task = bar.add_task("eval", total=None)

        def progress(done, total):
            bar.update(task, completed=done, total=total)

        res = evaluate(ds, results, catalog, opt, progress=progress)
    res.scores["eval_time_s"] = round(time.perf_counter() - t0, 3)
    write_outputs(config.out, res, title=f"{config.results.name} on {config.dataset}")
    s = res.scores

    def fmt(x):
        return "null" if x is None else f"{x:.4f}"

    console.print(f"AR {fmt(s['ar'])} (VSD {fmt(s['ar_vsd'])}, MSSD {fmt(s['ar_mssd'])}, MSPD {fmt(s['ar_mspd'])}); "
                  f"ADD(-S)@0.1d {fmt(s['recall_add_s_0.1d'])}; {s['n_targets']} targets; "
                  f"{s['eval_time_s']:.1f} s -> {config.out / 'scores.json'}")
    for n in s.get("notes", []):
        console.print(f"note: {n}")
    return 0
