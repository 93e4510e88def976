"""``partpose refine --dataset DIR --poses IN.csv --out OUT.csv``: refine any BOP results CSV (any method, any tool).

Per image of the CSV: an ``Observation`` of the dataset's image (depth when the dataset has it), the CSV's
estimates of that image -> ``estimators.refine.region.RegionRefiner`` -> ``estimators.verify.verifier.PoseVerifier`` (unless
``--no-verify``) -> BOP rows: the refined pose, the verifier's calibrated confidence as score (``--no-verify``:
the input score), ``time`` = the input row's time + the image's refine/verify time (s; -1 stays -1: unknown).
Rows the verifier refuses (outside the working range, projection missing the image) and rows below
``--min-score`` are left out and counted by reason. The whole input is checked before any work and the output is
written atomically at the end: a bad input row leaves no output.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Refine a BOP results CSV of any method on its dataset's images (region/contour alignment of the CAD "
        "models, + depth when present) and score each pose with the verifier's calibrated confidence.")


@dataclass(frozen=True)
class Config:
    dataset: Path = arg(help="BOP dataset folder the poses are of (its images, cameras and, by default, models)")
    poses: Path = arg(help="input BOP results CSV: scene_id,im_id,obj_id,score,R,t,time")
    out: Path = arg(help="output BOP results CSV (written atomically)")
    split: str = arg("test", help="dataset split folder")
    models: Path | None = arg(None, help="models folder (default: DATASET/models)")
    verify: bool = arg(True, help="score the refined poses with the verifier (its confidence becomes the score) and "
                       "keep the better of the refined and the input pose; --no-verify writes the refined pose with "
                       "the input score")
    min_score: float = arg(0.0, help="leave out output rows scoring below this (the verifier's threshold, printed in "
                           "the summary, keeps only confident poses; 0 keeps every pose, as BOP scoring wants)")
    threads: int = arg(1, help="OpenCV threads (1 is fastest on a busy 2-core machine)")
    views: int | None = arg(None, help="views of the per-object viewpoint model (default: the refiner's, 2000; "
                            "fewer build faster and align less precisely)")


@dataclass
class Summary:
    n_in: int = 0
    n_out: int = 0
    n_images: int = 0
    dropped: dict | None = None
    seconds: float = 0.0
    threshold: float | None = None
    n_confident: int = 0


def check_rows(rows, path: Path, ds, catalog) -> dict[tuple[int, int], list]:
    """Rows grouped by image, every row checked against the dataset and the models: a ``FormatError`` naming
    ``path`` and the row's line for an obj_id not in the models or an image not in the dataset."""
    from partpose.errors import FormatError, InputError

    by_image: dict[tuple[int, int], list] = {}
    known: dict[tuple[int, int], str | None] = {}
    scenes = set(ds.scene_ids())
    for r in rows:
        if r.obj_id not in catalog:
            raise FormatError(path, f"obj_id {r.obj_id} is not in the models (they are {catalog.obj_ids})", r.line)
        key = (r.scene_id, r.im_id)
        if key not in known:
            why = None
            if r.scene_id not in scenes:
                why = f"scene {r.scene_id} is not in {ds.split_dir}"
            else:
                try:
                    ids = ds.image_ids(r.scene_id)
                except InputError as e:
                    ids, why = [], str(e)
                if why is None and r.im_id not in ids:
                    why = f"image {r.im_id} is not in scene {r.scene_id} of {ds.split_dir}"
                elif why is None and not (ds.image_path(*key, "rgb").exists() or ds.has_depth(*key)):
                    why = f"scene {r.scene_id} image {r.im_id} has neither an rgb nor a depth file"
            known[key] = why
        if known[key] is not None:
            raise FormatError(path, known[key], r.line)
        by_image.setdefault(key, []).append(r)
    return by_image


def make_stages(config: Config, log=None):
    """(refiner, verifier or None) with the CLI's options."""
    from dataclasses import replace

    from partpose.estimators.refine.region import RefineConfig, RegionRefiner

    rc = RefineConfig(keep_start=config.verify)  # without a verifier nothing could choose between start and refined
    vp = None if config.views is None else replace(rc.viewpoints, n_views=int(config.views))
    if vp is not None:
        rc = replace(rc, viewpoints=vp)
    verifier = None
    if config.verify:
        from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig

        vc = VerifyConfig()
        verifier = PoseVerifier(vc if vp is None else replace(vc, viewpoints=vp), log=log)
    return RegionRefiner(rc, log=log), verifier


def refine_image(obs, catalog, rows, refiner, verifier):
    """One image: its rows -> (output ``PoseEstimates`` with ``extras['row']`` the input row, dropped reasons by
    input row, seconds)."""
    import time

    from partpose.estimators.base import PoseEstimates

    t0 = time.perf_counter()
    est = PoseEstimates()
    for g, r in enumerate(rows):
        est.append(r.obj_id, r.cam_from_obj, r.score, {"source": "csv", "group": g, "row": g})
    sub = catalog.subset({r.obj_id for r in rows})
    out = refiner.refine(obs, sub, est)
    if verifier is not None:
        out = verifier.verify(obs, sub, out)
    else:
        out = out.select(i for i, e in enumerate(out.extras) if e.get("hypothesis") == "refined")
    dt = time.perf_counter() - t0
    kept = {e["row"] for e in out.extras}
    reasons: dict[int, str] = {}
    rank: dict[int, tuple] = {}
    for h in out.dropped:  # a row left out: the last stage's reason, for its refined hypothesis first
        g = h.extras.get("row")
        if g is None or g in kept or h.extras.get("reason") == "a better hypothesis":
            continue
        r = (h.source == getattr(verifier, "name", None), h.extras.get("hypothesis") == "refined")
        if g not in reasons or r > rank[g]:
            reasons[g], rank[g] = str(h.extras.get("reason", "dropped")), r
    for g in range(len(rows)):
        if g not in kept and g not in reasons:
            reasons[g] = "dropped"
    return out, reasons, dt


def reason_key(reason: str) -> str:
    """A drop reason without its numbers, for counting: "distance 126000 mm outside the working range 100-3000 mm"
    -> "outside the working range 100-3000 mm", "projection misses the image (12 % ...)" -> "projection misses the
    image"."""
    import re

    return re.sub(r"^distance -?[\d.]+ mm ", "", reason).split(" (")[0]


def run(config: Config, progress=None, log=None):
    """The verb without printing: -> (output ``PoseResult`` rows, ``Summary``). ``progress(done, total)``."""
    import cv2

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.results import PoseResult, read_results_csv, write_results_csv
    from partpose.errors import InputError
    from partpose.estimators.runner import dataset_observation

    if config.out.suffix.lower() != ".csv":
        raise InputError(f"{config.out}: --out must be a .csv file")
    if config.out.resolve() == config.poses.resolve():
        raise InputError(f"{config.out}: --out must differ from --poses (the input is kept)")
    if config.views is not None and config.views < 20:
        raise InputError(f"--views must be >= 20, got {config.views}")
    if config.threads > 0:
        cv2.setNumThreads(int(config.threads))
    ds = BopDataset(config.dataset, config.split)
    catalog = Catalog.from_dir(config.models if config.models is not None else ds.models_dir)
    rows = read_results_csv(config.poses)
    by_image = check_rows(rows, config.poses, ds, catalog)
    refiner, verifier = make_stages(config, log=log)
    for oid in sorted({r.obj_id for r in rows}):  # viewpoint models built (or loaded) before the timed work
        refiner.viewpoint_model(catalog, oid)
        if verifier is not None:
            verifier.views.get(catalog[oid])
    s = Summary(n_in=len(rows), n_images=len(by_image), dropped={},
                threshold=None if verifier is None else float(verifier.threshold))
    out_rows = []
    for n, ((sid, im), rs) in enumerate(sorted(by_image.items())):
        obs = dataset_observation(ds, sid, im)
        est, reasons, dt = refine_image(obs, catalog, rs, refiner, verifier)
        s.seconds += dt
        for why in reasons.values():
            s.dropped[reason_key(why)] = s.dropped.get(reason_key(why), 0) + 1
        for i in sorted(range(len(est)), key=lambda i: -est.scores[i]):
            src, score = rs[est.extras[i]["row"]], float(est.scores[i])
            if score < config.min_score:
                k = f"score below --min-score {config.min_score:g}"
                s.dropped[k] = s.dropped.get(k, 0) + 1
                continue
            if s.threshold is not None and score >= s.threshold:
                s.n_confident += 1
            t = src.time + dt if src.time >= 0 else -1.0
            out_rows.append(PoseResult(sid, im, est.obj_ids[i], score, est.poses[i], t))
        if progress is not None:
            progress(n + 1, len(by_image))
    s.n_out = len(out_rows)
    write_results_csv(config.out, out_rows)
    return out_rows, s


def main(config: Config) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    print(f"refine {config.poses} on {config.dataset} ({'refine + verify' if config.verify else 'refine only'})")
    with Progress(TextColumn("refine"), BarColumn(), MofNCompleteColumn(), TextColumn("images"),
                  TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("refine", total=None)
        _, s = run(config, progress=lambda d, t: bar.update(task, completed=d, total=t),
                   log=lambda m: bar.console.print(m))
    ms = 1000 * s.seconds / max(s.n_images, 1)
    print(f"{s.n_in} estimates in, {s.n_out} out, {sum(s.dropped.values())} dropped; {s.n_images} images, "
          f"mean {ms:.0f} ms per image (refine + verify)")
    for why, n in sorted(s.dropped.items(), key=lambda kv: -kv[1]):
        print(f"  dropped {n}: {why}")
    if s.threshold is not None:
        print(f"  {s.n_confident} of {s.n_out} confident (score >= the verifier's threshold {s.threshold:g})")
        if s.n_out and not s.n_confident:
            print("no confident pose found")
    print(f"wrote {config.out}")
    return 0
