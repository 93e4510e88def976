"""Benchmark of the depth-based registration estimator (``partpose.estimators.coarse.registration``).

    .venv/bin/python benchmarks/bench_registration.py synth [--scenes 12]   # recall vs visibility, errors, time
    .venv/bin/python benchmarks/bench_registration.py lmo                   # the real LM-O frame with depth
    .venv/bin/python benchmarks/bench_registration.py bin --root /tmp/binreg   # partpose synth --scene bin data
    .venv/bin/python benchmarks/bench_registration.py compare [--scenes 20 --seeds 3]   # methods side by side

``compare`` (``compare_methods.py``): partpose's mask-free registration and ``rgbd-registration+refine`` vs a
plain Open3D FPFH+RANSAC+ICP mask-free baseline vs OpenCV contrib's surface_matching PPF (in its own venv,
``/tmp/cvc``), on the real LM-O frame and synthetic RGB-D table scenes (``rgbd_scenes.py``: LM-O parts + the
code-made shapes of ``partpose.synth.shapes``, distractors, Kinect-like and RealSense-like depth); time per frame,
recall, confident-wrong poses, spread over seeds; time against parts searched and scene points (``--plot``).
Quick: ``compare --scenes 3 --seeds 1 --no-sweeps``.

``synth``: synthetic RGB-D table scenes (``partpose.synth.depth_scenes.make_scene``: LM-O CAD models, 1 mm @ 1 m
Gaussian noise growing with z^2, 2 % random + 50 % edge dropouts), visible masks from the instance map (GT-derived,
i.e. perfect instance segmentation). Runs our estimator and a plain Open3D baseline (full-model FPFH at
0.02 d voxels, RANSAC 100k iterations / 0.999, point-to-plane ICP) on the same masks in the same run.
``lmo``: test/000002 image 3 of ../shared/data/lmo: mask-free (honest default) and, labelled ORACLE, with masks
derived from the GT poses (no mask folders exist in that dataset); ``--seed`` there is ``maskfree.seed``.
``--no-segments``: mask-free without the per-segment search of weakly found objects (``registration/segments.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if not os.environ.get("PYTHONPATH"):  # PYTHONPATH=/work/main/src measures another checkout's partpose
    sys.path.insert(0, str(REPO / "src"))

from partpose.data.catalog import Catalog  # noqa: E402
from partpose.estimators.base import Detection2D, Observation  # noqa: E402
from partpose.estimators.coarse.registration import (  # noqa: E402
    FeatureConfig,
    FpfhRansac,
    FpfhRansacConfig,
    Icp,
    IcpConfig,
    MaskFreeConfig,
    RegistrationConfig,
    RegistrationEstimator,
    make_point_set,
)
from partpose.estimators.coarse.registration.segments import SegmentConfig  # noqa: E402
from partpose.estimators.common.depth import depth_to_cloud  # noqa: E402
from partpose.geometry.rotations import rotation_angle_deg  # noqa: E402
from partpose.render.raycast import RaycastRenderer  # noqa: E402
from partpose.synth.depth_scenes import make_scene  # noqa: E402

LMO = REPO.parent / "shared" / "data" / "lmo"
JSON_OUT = None  # --json: per-object rows written here
MASKFREE = MaskFreeConfig()  # mask-free settings (--no-segments, --seed for lmo)


def add_s(est, gt, model) -> float:
    """ADD (ADD-S for symmetric models), mm."""
    pts = np.asarray(model.vertices[:: max(1, len(model.vertices) // 3000)], np.float64)
    pe, pg = est.apply(pts), gt.apply(pts)
    if model.symmetric:
        from scipy.spatial import cKDTree

        return float(cKDTree(pe).query(pg)[0].mean())
    return float(np.linalg.norm(pe - pg, axis=1).mean())


def rot_err_sym(est, gt, model) -> float:
    syms = model.symmetries if model.symmetric else [None]
    errs = [rotation_angle_deg(est.R, gt.R if s is None else (gt @ s).R) for s in syms]
    return float(min(errs))


class PlainBaseline:
    """Plain Open3D FPFH + RANSAC + point-to-plane ICP (the tutorial recipe), full model, voxel 0.02 d."""

    def __init__(self, catalog):
        self.catalog = catalog
        self._m = {}

    def run(self, frame, obj_id, mask):
        m = self.catalog[obj_id]
        vox = max(0.02 * m.diameter, 1.5)
        if obj_id not in self._m:
            self._m[obj_id] = make_point_set(*m.sample_surface(30000), FeatureConfig(vox))
        t0 = time.perf_counter()
        pts = np.asarray(depth_to_cloud(frame.depth, frame.camera, mask, normals=False).points)
        tgt = make_point_set(pts, None, FeatureConfig(vox))
        r = FpfhRansac(FpfhRansacConfig(max_iterations=100000, confidence=0.999)).run(self._m[obj_id], tgt, vox)
        p = Icp(IcpConfig(distances_factor=(0.4,), iterations=(30,), tukey_factor=0)).run(
            self._m[obj_id], tgt, r.transformation, vox).transformation
        return p, time.perf_counter() - t0


def run_one(est, base, cat, frame, s, oid, gt, mk, vis):
    """Our estimator (and the plain baseline) on one visible mask; prints one line, returns the row."""
    if np.count_nonzero(mk & (frame.depth > 0)) < 50:
        return None
    m = cat[oid]
    r = est.masked.estimate_one(frame, oid, mk)
    pose, score, t = r.poses[0], r.scores[0], r.extras[0]["time"]
    row = dict(scene=s, obj=oid, vis=vis, err=add_s(pose, gt, m), d=m.diameter, t=t,
               te=float(np.linalg.norm(pose.t - gt.t)), re=rot_err_sym(pose, gt, m), score=score,
               fit=r.extras[0]["fit"], cov=r.extras[0]["coverage"], occ=r.extras[0].get("occluded", 0.0),
               stage=r.extras[0].get("stage"), n_target=r.extras[0].get("n_target"))
    if base is not None:
        pb, tb = base.run(frame, oid, mk)
        row.update(berr=add_s(pb, gt, m), bt=tb)
    print(f"scene {s:2d} obj {oid:2d} visib {vis:.2f}  ADD(-S) {row['err']:7.2f} mm ({row['err'] / m.diameter:.3f} d)"
          f"  score {score:.2f} fit {r.extras[0]['fit']:.2f}  {t:.2f} s ({r.extras[0]['hypothesis']}, stage {r.extras[0].get('stage')})"
          + (f"  | baseline {row['berr']:7.2f} mm {row['bt']:.2f} s" if base is not None else ""), flush=True)
    return row


def prepare(est, cat) -> None:
    """One-off per model, outside the per-object timings (as the baseline's model FPFH): surface sampling, FPFH,
    view templates."""
    t0 = time.perf_counter()
    mc = est.config.masked
    for o in cat:
        est.models.get(o)
        if mc.use_view_selection:
            est.masked.views.templates(o, cat[o].diameter)
    print(f"one-off model preparation (FPFH + {mc.views.n_views * mc.views.n_inplane} view templates "
          f"per model): {(time.perf_counter() - t0) / len(cat):.2f} s per model")


def bench_bin(root: Path, baseline: int, max_images: int) -> None:
    """``partpose synth --scene bin --depth-noise`` data: depth_noisy/ + mask_visib/ (GT visible masks)."""
    from partpose.data.bop import BopDataset
    from partpose.data.io import read_depth, read_image

    ds = BopDataset(root, "train_synth")
    cat = Catalog.from_dir(LMO / "models")
    est = RegistrationEstimator(cat, RegistrationConfig())
    prepare(est, cat)
    base = PlainBaseline(cat) if baseline else None
    rows = []
    n = 0
    for sid in ds.scene_ids():
        for im in ds.image_ids(sid):
            if n >= max_images:
                break
            n += 1
            p = ds.image_path(sid, im, "depth_noisy")
            depth = read_depth(p, ds.depth_scale(sid, im))
            frame = Observation(None, ds.camera(sid, im), depth)
            for g in ds.gt(sid, im):
                mk = read_image(ds.mask_path(sid, im, g.gt_index), "unchanged") > 0
                b = base if baseline and len(rows) % baseline == 0 else None
                row = run_one(est, b, cat, frame, im, g.obj_id, g.cam_from_obj, mk, float(g.info["visib_fract"]))
                if row is not None:
                    rows.append(row)
    report(rows, baseline, f"{root}: bin scenes, depth_noisy, GT mask_visib")


def bench_synth(n_scenes: int, per_scene: int, seed: int, baseline: int) -> None:
    cat = Catalog.from_dir(LMO / "models")
    models = [cat[o] for o in cat]
    est = RegistrationEstimator(cat, RegistrationConfig())
    base = PlainBaseline(cat)
    gt_renderer = RaycastRenderer()  # exact meshes for the synthetic ground truth
    prepare(est, cat)
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_scenes):
        sc = make_scene(models, rng, per_scene, renderer=gt_renderer)
        frame = Observation(None, sc.camera, sc.depth)
        for oid, gt, mk, vis in zip(sc.obj_ids, sc.poses, sc.masks, sc.visib):
            b = base if baseline and len(rows) % baseline == 0 else None
            row = run_one(est, b, cat, frame, s, oid, gt, mk, vis)
            if row is not None:
                rows.append(row)
    report(rows, baseline, "synthetic, GT visible masks")


def bench_synth_maskfree(n_scenes: int, per_scene: int, seed: int) -> None:
    """Mask-free mode (no masks, no GT) on the synthetic table scenes: one estimate per object id in the scene,
    matched to the nearest GT instance of that id (ADD(-S)); no RGB (depth-only score)."""
    cat = Catalog.from_dir(LMO / "models")
    models = [cat[o] for o in cat]
    est = RegistrationEstimator(cat, RegistrationConfig(maskfree=MASKFREE))
    gt_renderer = RaycastRenderer()
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_scenes):
        sc = make_scene(models, rng, per_scene, renderer=gt_renderer)
        frame = Observation(None, sc.camera, sc.depth)
        res = est.estimate(frame, detections=[Detection2D(o, (0, 0, sc.camera.width, sc.camera.height))
                                              for o in sorted(set(sc.obj_ids))])
        for oid, pose, score, ex in res:
            m = cat[oid]
            err, vis, gt = min(((add_s(pose, gt, m), v, gt) for o, gt, v in zip(sc.obj_ids, sc.poses, sc.visib)
                                if o == oid), key=lambda q: q[0])
            rows.append(dict(scene=s, obj=oid, vis=vis, err=err, d=m.diameter, t=ex["time"],
                             te=float(np.linalg.norm(pose.t - gt.t)), re=rot_err_sym(pose, gt, m), score=score))
            print(f"scene {s:2d} obj {oid:2d} visib {vis:.2f}  ADD(-S) {err:7.2f} mm ({err / m.diameter:.3f} d)  score "
                  f"{score:.2f} (fit {ex['fit']:.2f}, cov {ex['coverage']:.2f}, cont {ex.get('continuation', 0):.2f}, "
                  f"support {ex.get('support', -1):.2f})  {ex['time']:.2f} s", flush=True)
    report(rows, 0, "synthetic, MASK-FREE (one estimate per object id, nearest GT instance)")


def report(rows, baseline, label: str) -> None:
    ok = lambda r, k="err": r[k] < 0.1 * r["d"]  # noqa: E731
    print(f"\nADD(-S) < 0.1 d recall against visibility ({label}):")
    for lo, hi in ((0.0, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 1.01)):
        sel = [r for r in rows if lo <= r["vis"] < hi]
        if sel:
            print(f"  visib [{lo:.1f}, {min(hi, 1):.1f}): n={len(sel):3d}  ours {np.mean([ok(r) for r in sel]):.3f}")
    sel = [r for r in rows if r["vis"] > 0.7]
    if sel:
        print(f"visib > 0.7: recall {np.mean([ok(r) for r in sel]):.3f} (n={len(sel)}), median ADD(-S) "
              f"{np.median([r['err'] for r in sel]):.2f} mm, median t err {np.median([r['te'] for r in sel]):.2f} mm, "
              f"median R err {np.median([r['re'] for r in sel]):.2f} deg")
    print(f"time per object: ours {np.mean([r['t'] for r in rows]):.3f} s (median {np.median([r['t'] for r in rows]):.3f},"
          f" n={len(rows)})")
    score_separation([r["score"] for r in rows if ok(r)], [r["score"] for r in rows if not ok(r)])
    if JSON_OUT:
        import json

        Path(JSON_OUT).write_text(json.dumps(rows))
    both = [r for r in rows if "berr" in r]
    if both:
        print(f"same objects, same run (n={len(both)}): ours {np.mean([r['t'] for r in both]):.3f} s/object, recall "
              f"{np.mean([ok(r) for r in both]):.3f} | plain Open3D FPFH+RANSAC(100k)+ICP baseline "
              f"{np.mean([r['bt'] for r in both]):.3f} s/object, recall {np.mean([ok(r, 'berr') for r in both]):.3f}")


def score_separation(right, wrong) -> None:
    """Score ranges of right (ADD(-S) < 0.1 d) and wrong poses and the best single threshold."""
    if not right or not wrong:
        print(f"scores: right {len(right)}, wrong {len(wrong)} (nothing to separate)")
        return
    ts = sorted(set(right) | set(wrong))
    best = max(ts, key=lambda t: np.mean([s >= t for s in right]) + np.mean([s < t for s in wrong]))
    print(f"scores: right {min(right):.2f}..{max(right):.2f} (median {np.median(right):.2f}, n={len(right)}), wrong "
          f"{min(wrong):.2f}..{max(wrong):.2f} (median {np.median(wrong):.2f}, n={len(wrong)}); best threshold {best:.2f}: "
          f"{sum(s >= best for s in right)}/{len(right)} right kept, {sum(s >= best for s in wrong)}/{len(wrong)} wrong kept")


def oracle_masks(est, frame, gts, cat):
    """Visible masks derived from the GT poses (ORACLE): rendered silhouette where observed depth agrees."""
    masks = []
    full = None
    depth, inst = None, None
    items = [(g.obj_id, g.cam_from_obj) for g in gts]
    for g in gts:
        est.renderer.add_model(cat[g.obj_id], g.obj_id)
    depth, inst = est.renderer.render_scene(items, frame.camera)
    for i in range(len(gts)):
        mk = (inst == i) & (np.abs(frame.depth - depth) < 20.0) & (frame.depth > 0)
        masks.append(mk)
    del full
    return masks


def bench_lmo(oracle: bool) -> None:
    from partpose.data.bop import BopDataset

    ds = BopDataset(LMO)
    cat = Catalog.from_dir(ds.models_dir)
    frame = Observation(ds.rgb(2, 3), ds.camera(2, 3), ds.depth(2, 3))
    gts = ds.gt(2, 3)
    assert sorted(g.obj_id for g in gts) == cat.obj_ids  # mask-free over the whole catalog = the 8 GT objects
    est = RegistrationEstimator(cat, RegistrationConfig(maskfree=MASKFREE))
    print(f"segment pass {'on' if MASKFREE.segments.enabled else 'off'}, maskfree.seed {MASKFREE.seed}")
    t0 = time.perf_counter()
    res = est.estimate(frame)
    print(f"LM-O test/000002 image 3, MASK-FREE (table footprint, PPF + ICP, depth/normal/outline/colour score), {time.perf_counter() - t0:.1f} s total")
    n_ok = 0
    for g in gts:
        m = cat[g.obj_id]
        i = res.best_per_object()[g.obj_id]
        ex = res.extras[i]
        err = add_s(res.poses[i], g.cam_from_obj, m)
        n_ok += err < 0.1 * m.diameter
        print(f"  obj {g.obj_id:2d} visib {g.info['visib_fract']:.2f}  ADD(-S) {err:7.1f} mm = {err / m.diameter:.3f} d  "
              f"{'OK ' if err < 0.1 * m.diameter else 'bad'} score {res.scores[i]:.2f} (fit {ex['fit']:.2f}, "
              f"cov {ex['coverage']:.2f}, outline cont. {ex.get('continuation', 0):.2f}, colour {ex.get('colour', -1):.2f}, "
              f"support {ex.get('support', -1):.2f}) {ex['time']:.1f} s ({ex['hypothesis']})")
    print(f"  -> {n_ok}/{len(gts)} within ADD(-S) 0.1 d (mask-free)")
    sc = {True: [], False: []}
    for g in gts:
        i = res.best_per_object()[g.obj_id]
        sc[add_s(res.poses[i], g.cam_from_obj, cat[g.obj_id]) < 0.1 * cat[g.obj_id].diameter].append(res.scores[i])
    score_separation(sc[True], sc[False])
    if oracle:
        masks = oracle_masks(est, frame, gts, cat)
        n_ok = 0
        print("LM-O image 3 with ORACLE masks (derived from GT poses; not a fair result):")
        osc: dict = {True: [], False: []}
        for g, mk in zip(gts, masks):
            m = cat[g.obj_id]
            if mk.sum() < 30:
                print(f"  obj {g.obj_id:2d} oracle mask has no depth")
                continue
            r = est.masked.estimate_one(frame, g.obj_id, mk)
            err = add_s(r.poses[0], g.cam_from_obj, m)
            n_ok += err < 0.1 * m.diameter
            osc[err < 0.1 * m.diameter].append(r.scores[0])
            print(f"  obj {g.obj_id:2d} visib {g.info['visib_fract']:.2f}  ADD(-S) {err:7.1f} mm = {err / m.diameter:.3f} d "
                  f" {'OK ' if err < 0.1 * m.diameter else 'bad'} score {r.scores[0]:.2f}  {r.extras[0]['time']:.2f} s "
                  f"({r.extras[0]['hypothesis']})")
        print(f"  -> {n_ok}/{len(gts)} within ADD(-S) 0.1 d (ORACLE masks)")
        score_separation(osc[True], osc[False])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["synth", "lmo", "bin", "compare"])
    ap.add_argument("--root", type=Path, default=Path("/tmp/binreg"), help="bin: dataset made by partpose synth")
    ap.add_argument("--images", type=int, default=10, help="bin: images used at most")
    ap.add_argument("--scenes", type=int, default=None, help="synth: 12, compare: 20 synthetic scenes by default")
    ap.add_argument("--per-scene", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--baseline-every", type=int, default=1, help="run the baseline on every n-th object (time)")
    ap.add_argument("--no-oracle", action="store_true")
    ap.add_argument("--maskfree", action="store_true", help="synth: mask-free mode instead of GT masks")
    ap.add_argument("--json", type=Path, default=None, help="synth/bin: write the per-object rows (JSON) here")
    ap.add_argument("--no-segments", action="store_true", help="mask-free: no per-segment search (segments.py)")
    ap.add_argument("--seeds", type=int, default=3, help="compare: seeds per method (maskfree.seed / Open3D's)")
    ap.add_argument("--methods", default="partpose,open3d,opencv", help="compare: comma-separated subset")
    ap.add_argument("--search", choices=["all", "scene"], default="all",
                    help="compare: parts searched per synthetic frame (all 12 catalog parts, or the frame's own)")
    ap.add_argument("--o3d-iterations", type=int, default=20000, help="compare: Open3D RANSAC iterations (cap)")
    ap.add_argument("--no-real", action="store_true", help="compare: without the real LM-O frame")
    ap.add_argument("--no-sweeps", action="store_true", help="compare: no time-vs-parts / points sweeps")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/partpose-bench"), help="compare: scenes go here")
    ap.add_argument("--plot", type=Path, default=None, help="compare: sweep plot PNG (+ .json beside it)")
    ap.add_argument("--set", dest="maskfree_set", action="append", default=[], metavar="FIELD=VALUE",
                    help="compare: set a MaskFreeConfig field of partpose's pipeline, e.g. polish=3, or a RefineConfig "
                         "one as refine.FIELD=VALUE (repeatable)")
    a = ap.parse_args()
    if a.scenes is None:
        a.scenes = 20 if a.what == "compare" else 12
    global JSON_OUT, MASKFREE
    JSON_OUT = a.json
    MASKFREE = replace(MaskFreeConfig(), seed=a.seed if a.what == "lmo" else 0,
                       segments=replace(SegmentConfig(), enabled=not a.no_segments))
    if not (LMO / "models").is_dir():
        print(f"{LMO} not found")
        return 1
    if a.what == "compare":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from compare_methods import CompareConfig, run_compare

        run_compare(CompareConfig(scenes=a.scenes, seeds=a.seeds, scene_seed=a.seed, real=not a.no_real,
                                  search=a.search, methods=tuple(a.methods.split(",")), o3d_iterations=a.o3d_iterations,
                                  sweeps=not a.no_sweeps, cache=a.cache, plot=a.plot, maskfree=tuple(a.maskfree_set),
                                  out_json=a.json or a.cache / "compare.json"), LMO)
    elif a.what == "synth" and a.maskfree:
        bench_synth_maskfree(a.scenes, a.per_scene, a.seed)
    elif a.what == "synth":
        bench_synth(a.scenes, a.per_scene, a.seed, 0 if a.no_baseline else a.baseline_every)
    elif a.what == "bin":
        bench_bin(a.root, 0 if a.no_baseline else a.baseline_every, a.images)
    else:
        bench_lmo(not a.no_oracle)
    return 0


if __name__ == "__main__":
    from partpose.errors import InputError

    try:
        sys.exit(main())
    except InputError as e:  # a bad option: the message, not a traceback
        sys.exit(f"error: {e}")
