"""Feasibility of the training-free template search (``estimators/coarse/template.py``) on LM-O dev instances
with GT visible boxes: rank of the candidate nearest the GT rotation among all coarse candidates (views x in-plane
angles), the fraction of instances with a top-1 / 10 / 50 distinct hypothesis within 15 / 25 deg of the GT, time
per detection; then top-k -> RegionRefiner -> PoseVerifier pick: ADD(-S) 0.1 d of the picked pose (and of the best
refined hypothesis, the oracle).

    nice -n 19 env OMP_NUM_THREADS=1 .venv/bin/python benchmarks/template_feasibility.py --images 3 --out /tmp/tf
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def rot_err_deg(Rs: np.ndarray, R_gt: np.ndarray, syms) -> np.ndarray:
    """(M,) rotation error in degrees of each of ``Rs`` (M, 3, 3) to the closest symmetric twin of ``R_gt``."""
    best = np.full(len(Rs), np.inf)
    for S in syms:
        tr = np.einsum("mij,ij->m", Rs, R_gt @ S.R)
        best = np.minimum(best, np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1))))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--images", type=int, default=3)
    ap.add_argument("--first", type=int, default=0, help="skip this many dev images")
    ap.add_argument("--min-visib", type=float, default=0.5)
    ap.add_argument("--max-instances", type=int, default=20)
    ap.add_argument("--config", default="{}", help="TemplateSearchConfig overrides as JSON")
    ap.add_argument("--refine-config", default="{}", help="RefineConfig overrides as JSON (e.g. {\"edge_weight\": 1})")
    ap.add_argument("--refine-k", type=int, default=10, help="hypotheses per instance refined (0: no refinement)")
    ap.add_argument("--dump-hyps", action="store_true", help="keep every refined hypothesis's terms in the json")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    from refine_basin import model_data, pose_metrics

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation, PoseEstimates
    from partpose.estimators.coarse.template import (
        TemplateSearch,
        TemplateSearchConfig,
        _bins,
        candidate_pose,
        coarse_pass,
        distinct,
        pose_score,
        ray_rotation,
        search_box,
    )
    from partpose.estimators.refine.edges import projected_interior
    from partpose.estimators.refine.region import RegionRefiner
    from partpose.estimators.verify.verifier import PoseVerifier
    from partpose.geometry.symmetry import symmetry_transforms
    from partpose.render.viewpoints import ViewpointCache, ViewpointConfig

    inner_views = ViewpointCache(ViewpointConfig(n_views=500, n_interior=200))  # the refiner's interior model

    def interior_score(pm, vmi, pose, K, n_bins) -> float:
        """Fine-map agreement of the CAD model's interior edges at ``pose`` (0 when the view has none)."""
        X, uv, dn = projected_interior(vmi, pose, K)
        if len(uv) == 0 or np.any(X[:, 2] <= 0):
            return 0.0
        return float(pm.score(uv[:, 0], uv[:, 1], _bins(np.arctan2(dn[:, 1], dn[:, 0]).astype(np.float32), n_bins)))

    over = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(a.config).items()}
    cfg = replace(TemplateSearchConfig(), **over)
    ds = BopDataset(a.data)
    cat = Catalog.from_dir(ds.models_dir)
    ecat = Catalog.from_dir(ds.models_eval_dir) if ds.models_eval_dir.is_dir() else cat
    images = sorted({(t.scene_id, t.im_id) for t in ds.targets()})[a.first: a.first + a.images]
    ts = TemplateSearch(cfg)
    from partpose.estimators.refine.region import RefineConfig

    rover = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(a.refine_config).items()}
    refiner = RegionRefiner(replace(RefineConfig(), **rover), views=ts.views)
    verifier = PoseVerifier(views=ts.views)
    rows = []
    for sid, im in images:
        rgb, cam = ds.rgb(sid, im), ds.camera(sid, im)
        obs = Observation(rgb, cam)
        t0 = time.perf_counter()
        maps = ts.maps(rgb)
        t_maps = time.perf_counter() - t0
        for g in ds.gt(sid, im):
            vis = g.info.get("visib_fract", 1.0)
            if vis < a.min_visib or g.obj_id not in cat or len(rows) >= a.max_instances:
                continue
            box = g.info["bbox_visib"]
            tpl = ts.templates(cat[g.obj_id])
            syms = symmetry_transforms(cat.info(g.obj_id))
            md = model_data(cat, ecat, g.obj_id)
            t1 = time.perf_counter()
            cands = search_box(maps[0], maps[1], tpl, box, cfg)
            n = min(len(cands), 1000)
            poses = [candidate_pose(tpl, cands, i, cam.K) for i in range(n)]
            keep = distinct(np.stack([p.R for p in poses]), cfg.distinct_deg, 50)
            t_search = time.perf_counter() - t1
            err_top = rot_err_deg(np.stack([poses[i].R for i in keep]), g.cam_from_obj.R, syms)
            # rank of the coarse candidate nearest the GT rotation (rotations on the box centre's ray)
            theta, s, cx, cy, score, _ = coarse_pass(maps[0], tpl, box, cfg)
            bx, by = box[0] + box[2] / 2, box[1] + box[3] / 2
            Rr = ray_rotation(np.linalg.solve(cam.K, [bx, by, 1.0]))
            Rz = np.zeros((len(theta), 3, 3))
            Rz[:, 0, 0] = Rz[:, 1, 1] = np.cos(theta)
            Rz[:, 0, 1], Rz[:, 1, 0] = -np.sin(theta), np.sin(theta)
            Rz[:, 2, 2] = 1
            R_all = np.einsum("ij,ajk,vkl->avil", Rr, Rz, tpl.cam_from_obj_R).reshape(-1, 3, 3)
            err_all = rot_err_deg(R_all, g.cam_from_obj.R, syms)
            j = int(np.argmin(err_all))
            rank = int(np.sum(score.reshape(-1) > score.reshape(-1)[j]))
            row = {"scene": sid, "im": im, "obj": g.obj_id, "visib": vis, "nearest_err_deg": float(err_all[j]),
                   "nearest_rank": rank, "n_candidates": int(score.size), "search_s": t_search, "maps_s": t_maps,
                   "top_err_deg": err_top.tolist(),
                   "top1_add": float(pose_metrics(poses[keep[0]], g.cam_from_obj, md, cam.K)[0])}
            if a.refine_k > 0:
                est = PoseEstimates()
                for r, i in enumerate(keep[: a.refine_k]):
                    est.append(g.obj_id, poses[i], float(cands.score[i]), {"group": 0, "rank": r})
                t2 = time.perf_counter()
                ref = refiner.refine(obs, cat, est)
                t3 = time.perf_counter()
                ver = verifier.verify(obs, cat, ref)
                t4 = time.perf_counter()
                if a.dump_hyps:  # every hypothesis, for the choice of a pick rule
                    allv = PoseVerifier(replace(verifier.config, keep_best_per_group=False), views=ts.views)
                    va = allv.verify(obs, cat, ref)
                    vm = ts.views.get(cat[g.obj_id])
                    vmi = inner_views.get(cat[g.obj_id])
                    c_gt = g.cam_from_obj.apply(md["centre"][None])[0]
                    row["hyps"] = [{"add": float(pose_metrics(p, g.cam_from_obj, md, cam.K)[0]), "conf": float(sc),
                                    "rot_deg": float(rot_err_deg(p.R[None], g.cam_from_obj.R, syms)[0]),
                                    "along": float(np.linalg.norm(p.apply(md["centre"][None])[0]) / np.linalg.norm(c_gt)
                                                   - 1),
                                    "terms": ex.get("verify"), "rank": ex.get("rank"), "hyp": ex.get("hypothesis"),
                                    "tscore": float(ex.get("coarse_score", 0)),
                                    "fine": pose_score(maps[1], vm, p, cam.K, cfg.fine_orientations),
                                    "interior": interior_score(maps[1], vmi, p, cam.K, cfg.fine_orientations)}
                                   for _, p, sc, ex in va]
                adds = [float(pose_metrics(p, g.cam_from_obj, md, cam.K)[0]) for p in ref.poses]
                if len(ver):
                    pm = pose_metrics(ver.poses[0], g.cam_from_obj, md, cam.K)
                    row.update(pick_add=float(pm[0]), pick_mssd=float(pm[1]), pick_score=float(ver.scores[0]),
                               pick_rank=int(ver.extras[0].get("rank", -1)),
                               pick_hyp=ver.extras[0].get("hypothesis"))
                row.update(oracle_add=min(adds) if adds else np.inf, refine_s=t3 - t2, verify_s=t4 - t3)
            rows.append(row)
            print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                              if k not in ("top_err_deg", "hyps")}), "top5 err", np.round(err_top[:5], 1).tolist(), flush=True)
    if not rows:
        print("no instances")
        return 1
    top = [np.array(r["top_err_deg"]) for r in rows]
    summary = {"n": len(rows), "median_nearest_rank": float(np.median([r["nearest_rank"] for r in rows])),
               "median_nearest_err_deg": float(np.median([r["nearest_err_deg"] for r in rows])),
               "search_s_median": float(np.median([r["search_s"] for r in rows]))}
    for k in (1, 10, 50):
        for tol in (15, 25):
            summary[f"top{k}_within_{tol}deg"] = float(np.mean([e[:k].min() < tol for e in top]))
    if a.refine_k > 0:
        summary["pick_add_0.1d"] = float(np.mean([r.get("pick_add", np.inf) < 0.1 for r in rows]))
        summary["oracle_add_0.1d"] = float(np.mean([r["oracle_add"] < 0.1 for r in rows]))
        summary["top1_unrefined_add_0.1d"] = float(np.mean([r["top1_add"] < 0.1 for r in rows]))
        summary["refine_s_median"] = float(np.median([r["refine_s"] for r in rows]))
    print(json.dumps(summary, indent=1))
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "feasibility.json").write_text(json.dumps({"config": over, "summary": summary, "rows": rows},
                                                           indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
