"""Convergence basin of the refiner on a BOP dataset (default: ../shared/data/lmo, RGB only unless --depth).

GT poses perturbed by a known amount (rotation about a random axis through the model centre, a shift perpendicular
to the viewing ray, a shift along the ray as a fraction of the distance), refined; ADD(-S) 0.1 d, AR_MSSD and
AR_MSPD (BOP19 thresholds, per-instance recall averaged) before and after, per level; a table and a plot.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/refine_basin.py [--data DIR] [--images N] [--depth] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LEVELS = ((5, 5, 0.01), (10, 10, 0.03), (15, 20, 0.03), (20, 30, 0.05))  # deg, mm, fraction of the distance


def perturb(pose, centre, deg, shift_mm, along_frac, rng):
    """The perturbation of the basin protocol (object frame centre ``centre``)."""
    from partpose.geometry.pose import Pose
    from partpose.geometry.rotations import axis_angle_to_rotmat

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    dR = axis_angle_to_rotmat(axis * np.radians(deg))
    c = pose.apply(centre[None])[0]
    ray = c / np.linalg.norm(c)
    perp = rng.normal(size=3)
    perp -= perp.dot(ray) * ray
    perp /= np.linalg.norm(perp)
    sign = rng.choice([-1.0, 1.0])
    t_new = c + shift_mm * perp + sign * along_frac * np.linalg.norm(c) * ray
    R = dR @ pose.R
    return Pose(R, t_new - R @ centre)


def pose_metrics(est, gt, md, K):
    """ADD(-S) / d, MSSD / d, MSPD px of one estimate."""
    from partpose.eval import pose_error as pe

    f = pe.adi if md["symmetric"] else pe.add
    add = f(est.R, est.t, gt.R, gt.t, md["pts"]) / md["d"]
    mssd = pe.mssd(est.R, est.t, gt.R, gt.t, md["pts"], md["syms"]) / md["d"]
    mspd = pe.mspd(est.R, est.t, gt.R, gt.t, K, md["pts"], md["syms"])
    return add, mssd, mspd


def pose_metrics_ext(est, gt, md, K):
    """``pose_metrics`` plus the rotation error in degrees (to the closest symmetric twin) and the signed distance
    error along the viewing ray as a fraction of the distance (+: too far)."""
    rot = min(np.degrees(np.arccos(np.clip((np.trace(est.R.T @ gt.R @ S.R) - 1) / 2, -1, 1)))
              for S in md["syms"])
    c_gt = gt.apply(md["centre"][None])[0]
    ray = c_gt / np.linalg.norm(c_gt)
    along = float((est.apply(md["centre"][None])[0] - c_gt) @ ray / np.linalg.norm(c_gt))
    return (*pose_metrics(est, gt, md, K), rot, along)


def summarize(rows):
    from partpose.eval.bop19 import MSPD_THS, MSSD_THS

    a = np.array([r[0] for r in rows])
    s = np.array([r[1] for r in rows])
    p = np.array([r[2] for r in rows])
    rot = np.array([r[3] for r in rows])
    along = np.array([r[4] for r in rows])
    return {"add_s_0.1d": float(np.mean(a < 0.1)), "ar_mssd": float(np.mean([np.mean(s < t) for t in MSSD_THS])),
            "ar_mspd": float(np.mean([np.mean(p < t) for t in MSPD_THS])), "n": len(rows),
            "rot_deg_median": float(np.median(rot)), "along_abs_median_pct": float(100 * np.median(np.abs(along))),
            "along_q25_q75_pct": [float(100 * np.quantile(along, 0.25)), float(100 * np.quantile(along, 0.75))]}


def model_data(catalog, eval_catalog, oid, n=1000):
    from partpose.geometry.symmetry import symmetry_transforms

    m = eval_catalog[oid]
    info = catalog.info(oid)
    return {"pts": m.sample_points(n, seed=0), "d": float(m.diameter), "syms": symmetry_transforms(info),
            "symmetric": bool(m.symmetric), "centre": m.sample_points(n, seed=0).mean(axis=0)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--images", type=int, default=40)
    ap.add_argument("--min-visib", type=float, default=0.1)
    ap.add_argument("--depth", action="store_true", help="use the depth images where the dataset has them")
    ap.add_argument("--levels", type=str, default="", help="e.g. 15,20,0.03;5,5,0.01 (default: the four levels)")
    ap.add_argument("--flips", action="store_true")
    ap.add_argument("--no-rgb", action="store_true", help="with --depth: refine on depth alone")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", type=str, default="{}", help='RefineConfig overrides as JSON, e.g. {"reg_rot": 1e4, "lines": {"alpha": 0.45}}')
    ap.add_argument("--calibration", type=Path, default=None, help="verifier calibration (default: the shipped one)")
    ap.add_argument("--pick-shading-weight", type=float, default=0.25, help="VerifyConfig.pick_shading_weight")
    ap.add_argument("--out", type=Path, default=None, help="folder for basin.json + basin.png")
    a = ap.parse_args(argv)

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation, PoseEstimates
    from partpose.estimators.refine.region import RefineConfig, RegionRefiner
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig

    levels = LEVELS if not a.levels else tuple(tuple(float(x) for x in lv.split(",")) for lv in a.levels.split(";"))
    ds = BopDataset(a.data)
    cat = Catalog.from_dir(ds.models_dir)
    ecat = Catalog.from_dir(ds.models_eval_dir) if ds.models_eval_dir.is_dir() else cat
    over = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(a.config).items()}
    if isinstance(over.get("lines"), dict):
        from partpose.estimators.common.contour import LineConfig

        over["lines"] = LineConfig(**over["lines"])
    for key in ("edges", "interior"):
        if isinstance(over.get(key), dict):
            from partpose.estimators.refine.edges import EdgeConfig

            over[key] = EdgeConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in over[key].items()})
    if isinstance(over.get("interior_views"), dict):
        from partpose.render.viewpoints import ViewpointConfig

        over["interior_views"] = ViewpointConfig(**over["interior_views"])
    refiner = RegionRefiner(RefineConfig(flips=a.flips, **over), log=lambda m: print(m, file=sys.stderr))
    verifier = PoseVerifier(VerifyConfig(calibration=a.calibration, pick_shading_weight=a.pick_shading_weight))
    conf_err = []  # (confidence, MSSD / d) of the verifier's pick
    mds = {}
    ims = sorted({(t.scene_id, t.im_id) for t in ds.targets()})[: a.images]
    rng = np.random.default_rng(a.seed)
    res = {lv: {"before": [], "after": [], "verified": []} for lv in levels}
    t_ref, n_ref = 0.0, 0
    for sid, im in ims:
        cam = ds.camera(sid, im)
        depth = ds.depth(sid, im) if a.depth and ds.has_depth(sid, im) else None
        obs = Observation(None if (a.no_rgb and depth is not None) else ds.rgb(sid, im), cam, depth)
        for g in ds.gt(sid, im):
            if g.info is None or g.info.get("visib_fract", 1.0) < a.min_visib or g.obj_id not in cat:
                continue
            if g.obj_id not in mds:
                mds[g.obj_id] = model_data(cat, ecat, g.obj_id)
                refiner.viewpoint_model(cat, g.obj_id)
            vm = refiner.viewpoint_model(cat, g.obj_id)
            for lv in levels:
                p0 = perturb(g.cam_from_obj, vm.centre.astype(np.float64), *lv, rng)
                est = PoseEstimates()
                est.append(g.obj_id, p0, 1.0)
                t0 = time.perf_counter()
                out = refiner.refine(obs, cat, est)
                t_ref += time.perf_counter() - t0
                n_ref += 1
                refined = [p for p, e in zip(out.poses, out.extras) if e.get("hypothesis") == "refined"]
                p1 = refined[0] if refined else p0
                res[lv]["before"].append(pose_metrics_ext(p0, g.cam_from_obj, mds[g.obj_id], cam.K))
                res[lv]["after"].append(pose_metrics_ext(p1, g.cam_from_obj, mds[g.obj_id], cam.K))
                ver = verifier.verify(obs, cat, out)
                p2, c2 = (ver.poses[0], ver.scores[0]) if len(ver) else (p0, 0.0)
                m2 = pose_metrics_ext(p2, g.cam_from_obj, mds[g.obj_id], cam.K)
                res[lv]["verified"].append(m2)
                conf_err.append((c2, m2[1]))
    table = []
    print(f"{len(ims)} images, {n_ref // max(len(levels), 1)} instances, depth={a.depth}, "
          f"{1000 * t_ref / max(n_ref, 1):.0f} ms per hypothesis (refine)")
    print("| perturbation | ADD(-S) 0.1d before | refined | verifier's pick | AR_MSSD before | refined | pick | "
          "AR_MSPD before | refined | pick |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for lv in levels:
        b, f, v = summarize(res[lv]["before"]), summarize(res[lv]["after"]), summarize(res[lv]["verified"])
        table.append({"level": lv, "before": b, "after": f, "verified": v})
        print(f"| {lv[0]:g} deg / {lv[1]:g} mm / {100 * lv[2]:g} % | {b['add_s_0.1d']:.3f} | {f['add_s_0.1d']:.3f} | "
              f"{v['add_s_0.1d']:.3f} | {b['ar_mssd']:.3f} | {f['ar_mssd']:.3f} | {v['ar_mssd']:.3f} | "
              f"{b['ar_mspd']:.3f} | {f['ar_mspd']:.3f} | {v['ar_mspd']:.3f} |")
    for t in table:
        b, f = t["before"], t["after"]
        print(f"  {t['level']}: rotation median {b['rot_deg_median']:.1f} -> {f['rot_deg_median']:.1f} deg; |distance "
              f"error| median {b['along_abs_median_pct']:.1f} -> {f['along_abs_median_pct']:.1f} %, quartiles "
              f"{f['along_q25_q75_pct'][0]:+.1f} / {f['along_q25_q75_pct'][1]:+.1f} %")
    ce = np.array(conf_err) if conf_err else np.zeros((0, 2))
    thr = verifier.threshold
    acc = ce[:, 0] >= thr
    right, wrong = ce[ce[:, 1] < 0.1, 0], ce[ce[:, 1] > 0.3, 0]
    vstats = {"threshold": thr, "returned": int(acc.sum()), "n": len(ce),
              "precision_mssd_0.3d": float(np.mean(ce[acc, 1] < 0.3)) if acc.any() else None,
              "recall_mssd_0.3d": float(np.sum(acc & (ce[:, 1] < 0.3)) / max(np.sum(ce[:, 1] < 0.3), 1)),
              "right_median": float(np.median(right)) if len(right) else None,
              "wrong_median": float(np.median(wrong)) if len(wrong) else None}
    # precision / recall if the threshold were another (the RGB-only calibration comes from renders)
    vstats["sweep"] = [{"threshold": float(t), "returned": int(np.sum(ce[:, 0] >= t)),
                        "precision_mssd_0.3d": float(np.mean(ce[ce[:, 0] >= t, 1] < 0.3)) if np.any(ce[:, 0] >= t) else None,
                        "recall_mssd_0.3d": float(np.sum((ce[:, 0] >= t) & (ce[:, 1] < 0.3)) / max(np.sum(ce[:, 1] < 0.3), 1))}
                       for t in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)]
    for sw in vstats["sweep"]:
        print(f"  threshold {sw['threshold']:.1f}: returned {sw['returned']}, precision {sw['precision_mssd_0.3d']}, "
              f"recall {sw['recall_mssd_0.3d']:.3f}")
    print(f"verifier (all levels, its pick): threshold {thr:.2f}, returned {vstats['returned']}/{len(ce)}, precision "
          f"(MSSD < 0.3 d) {vstats['precision_mssd_0.3d']}, recall {vstats['recall_mssd_0.3d']:.3f}; median "
          f"confidence right (< 0.1 d) {vstats['right_median']}, wrong (> 0.3 d) {vstats['wrong_median']}")
    if a.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "basin.json").write_text(json.dumps({"depth": a.depth, "images": len(ims), "table": table,
                                                      "verifier": vstats, "config": json.loads(a.config),
                                                      "ms_per_hypothesis": 1000 * t_ref / max(n_ref, 1)}, indent=1))
        fig, axs = plt.subplots(1, 4, figsize=(16, 3.4))
        x = np.arange(len(levels))
        names = [f"{lv[0]:g}°/{lv[1]:g}mm/{100 * lv[2]:g}%" for lv in levels]
        for ax, key, title in zip(axs, ("add_s_0.1d", "ar_mssd", "ar_mspd"), ("ADD(-S) 0.1 d", "AR_MSSD", "AR_MSPD")):
            ax.bar(x - 0.27, [t["before"][key] for t in table], 0.27, label="perturbed")
            ax.bar(x, [t["after"][key] for t in table], 0.27, label="refined")
            ax.bar(x + 0.27, [t["verified"][key] for t in table], 0.27, label="verifier's pick")
            ax.set_xticks(x, names, rotation=20, fontsize=8)
            ax.set_ylim(0, 1)
            ax.set_title(title)
        axs[0].legend(fontsize=7)
        bins = np.linspace(0, 1, 21)
        axs[3].hist(wrong, bins, alpha=0.6, label=f"wrong (MSSD > 0.3 d), n={len(wrong)}")
        axs[3].hist(right, bins, alpha=0.6, label=f"right (MSSD < 0.1 d), n={len(right)}")
        axs[3].axvline(thr, color="k", ls="--", label=f"threshold {thr:.2f}")
        axs[3].set_title("verifier confidence")
        axs[3].legend(fontsize=7)
        fig.suptitle(f"refiner basin on {a.data.name} ({len(ims)} images, {'RGB-D' if a.depth else 'RGB'})")
        fig.tight_layout()
        fig.savefig(a.out / "basin.png", dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
