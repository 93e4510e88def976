"""BOP19 scores of matched errors: the content of ``scores.json`` (AR_VSD / MSSD / MSPD, the seeds' recalls, ADD-S
AUC, per object), the recall curves of the report and the per-GT records of ``errors.json``.

AR_x = mean recall over the thresholds (and the taus for VSD) over all valid GT instances; the seeds' metrics are
the mean over objects of the per-object recall (module docstring of ``eval.bop19``).
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from partpose.eval.bop19_errors import add_s_error
from partpose.eval.bop19_recall import AUC_MAX_MM, Matcher, matched_errors, mean_or_none, vocap

ADD_FRACTIONS = (0.02, 0.05, 0.1)

#: keys of scores.json (top level and per object)
SCORE_KEYS = (
    "ar", "ar_vsd", "ar_mssd", "ar_mspd",
    "recall_add_s_0.02d", "recall_add_s_0.05d", "recall_add_s_0.1d",
    "recall_proj2d_5px", "recall_5cm_5deg", "recall_2cm_2deg", "auc_add_s", "n_targets",
)


def score(groups, models, opt, vsd_done: bool):
    """-> (scores, curves, records) of ``groups`` (``TargetGroup`` with errors) under ``opt`` (``EvalOptions``):
    the content of scores.json, the recall curves of the report and errors.json."""
    M = Matcher(groups, models)
    obj_ids = sorted(set(M.obj.tolist()))
    diam = {o: models[o].diameter for o in models}
    coef = lambda g: 640.0 / float(g.width)  # noqa: E731  bop_toolkit MSPD normalisation by image width

    def ar(errfn, ths, subset=None):
        tots, pers = [], defaultdict(list)
        curve = []
        for th in ths:
            tot, per = M.recalls(errfn, [th], subset)
            tots.append(tot)
            curve.append(tot)
            for o, r in per.items():
                pers[o].append(r)
        return mean_or_none(tots), {o: mean_or_none(v) for o, v in pers.items()}, curve

    res: dict = {}
    per_obj: dict = {o: {} for o in obj_ids}
    curves: dict = {}

    # --- BOP19 AR ----------------------------------------------------------------------------------------------
    mssd_fn = lambda g: g.errors["mssd"] / diam[g.obj_id]  # noqa: E731
    mspd_fn = lambda g: g.errors["mspd"] * coef(g)  # noqa: E731
    res["ar_mssd"], po, c = ar(mssd_fn, opt.mssd_ths)
    curves["mssd"] = {"x": list(opt.mssd_ths), "y": c, "xlabel": "MSSD threshold (fraction of diameter)"}
    for o in obj_ids:
        per_obj[o]["ar_mssd"] = po[o]
    res["ar_mspd"], po, c = ar(mspd_fn, opt.mspd_ths)
    curves["mspd"] = {"x": list(opt.mspd_ths), "y": c, "xlabel": "MSPD threshold (px, 640-px-wide image)"}
    for o in obj_ids:
        per_obj[o]["ar_mspd"] = po[o]
    if vsd_done:
        has_d = lambda g: g.has_depth and "vsd" in g.errors  # noqa: E731
        tots, pers = [], defaultdict(list)
        curve = np.zeros(len(opt.vsd_ths))
        for ti in range(len(opt.vsd_taus)):
            fn = lambda g, ti=ti: g.errors["vsd"][..., ti]  # noqa: E731
            for k, th in enumerate(opt.vsd_ths):
                tot, per = M.recalls(fn, [th], has_d)
                tots.append(tot)
                curve[k] += (tot or 0.0) / len(opt.vsd_taus)
                for o, r in per.items():
                    pers[o].append(r)
        res["ar_vsd"] = mean_or_none(tots)
        curves["vsd"] = {"x": list(opt.vsd_ths), "y": curve.tolist(), "xlabel": "VSD threshold (mean over taus)"}
        for o in obj_ids:
            per_obj[o]["ar_vsd"] = mean_or_none(pers[o])
        res["n_targets_vsd"] = int(M.run(lambda g: g.errors["te"], [np.inf], has_d)[1].sum())
    else:
        res["ar_vsd"] = None
        for o in obj_ids:
            per_obj[o]["ar_vsd"] = None
    for d in [res] + [per_obj[o] for o in obj_ids]:
        d["ar"] = mean_or_none([d["ar_vsd"], d["ar_mssd"], d["ar_mspd"]])

    # --- seeds' metrics (mean over objects of per-object recall) -----------------------------------------------
    def seed_metric(key, errfn, ths):
        _, per = M.recalls(errfn, ths)
        for o in obj_ids:
            per_obj[o][key] = per[o]
        res[key] = mean_or_none(per.values())

    adds_norm = lambda g: add_s_error(g, models[g.obj_id]) / diam[g.obj_id]  # noqa: E731
    for f in ADD_FRACTIONS:
        seed_metric(f"recall_add_s_{f:g}d", adds_norm, [f])
    seed_metric("recall_proj2d_5px", lambda g: g.errors["proj"], [5.0])
    rete = lambda g: np.stack([g.errors["re"], g.errors["te"]], axis=-1)  # noqa: E731
    seed_metric("recall_5cm_5deg", rete, [5.0, 50.0])
    seed_metric("recall_2cm_2deg", rete, [2.0, 20.0])

    # AUC of ADD-S (YCB-V / PoseCNN): adi for every object, the matched estimate's error, inf for a miss.
    m, _ = M.run(lambda g: g.errors["adi"], [AUC_MAX_MM])
    dists = matched_errors(groups, m, lambda g: g.errors["adi"])
    aucs = {o: vocap(dists[M.obj == o]) for o in obj_ids}
    for o in obj_ids:
        per_obj[o]["auc_add_s"] = aucs[o]
    res["auc_add_s"] = mean_or_none(aucs.values())

    res["n_targets"] = len(M.obj)
    for o in obj_ids:
        per_obj[o]["n_targets"] = int((M.obj == o).sum())
    res["n_target_entries"] = len(groups)
    res["n_estimates_used"] = sum(len(g.ests) for g in groups)
    res["per_object"] = {str(o): {k: per_obj[o].get(k) for k in SCORE_KEYS} for o in obj_ids}
    scores = {k: res[k] for k in SCORE_KEYS}
    scores.update({k: v for k, v in res.items() if k not in scores})

    # --- curves for the report ---------------------------------------------------------------------------------
    fr = [round(x, 3) for x in np.linspace(0.01, 0.5, 50)]
    ys, per_curve = [], {o: [] for o in obj_ids}
    for f in fr:
        _, per = M.recalls(adds_norm, [f])
        ys.append(mean_or_none(per.values()))
        for o in obj_ids:
            per_curve[o].append(per[o])
    curves["add_s"] = {"x": fr, "y": ys, "per_object": {str(o): v for o, v in per_curve.items()},
                       "xlabel": "ADD(-S) threshold (fraction of diameter)"}
    px = list(range(1, 51))
    ys = [mean_or_none(M.recalls(lambda g: g.errors["proj"], [p])[1].values()) for p in px]
    curves["proj2d"] = {"x": px, "y": ys, "xlabel": "2D projection threshold (px)"}

    records = records_of(groups, models, M)
    return scores, curves, records


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def records_of(groups, models, M) -> list[dict]:
    """errors.json: one record per GT instance of every target, with the errors of the estimate matched to it
    by ADD(-S) without a threshold (greedy by score, lowest error)."""
    matched, _ = M.run(lambda g: add_s_error(g, models[g.obj_id]), [np.inf])
    out, k = [], 0
    for g in groups:
        md = models[g.obj_id]
        for j, gid in enumerate(g.gt_ids):
            rec = {"scene_id": g.scene_id, "im_id": g.im_id, "obj_id": g.obj_id, "gt_id": int(gid),
                   "visib_fract": g.gt_visib[j], "valid": bool(g.gt_valid[j]), "n_estimates": len(g.ests),
                   "est_rank": None, "score": None, "errors": None}
            if g.gt_valid[j]:
                i = int(matched[k])
                k += 1
                if i >= 0:
                    e = {n: _f(g.errors[n][i, j]) for n in ("add", "adi", "mssd", "mspd", "re", "te", "proj")}
                    e["add_s"] = e["adi"] if md.symmetric else e["add"]
                    e["add_s_over_d"] = e["add_s"] / md.diameter
                    e["mssd_over_d"] = e["mssd"] / md.diameter
                    e["mspd_640"] = e["mspd"] * 640.0 / g.width
                    if "vsd" in g.errors:
                        e["vsd"] = [_f(x) for x in g.errors["vsd"][i, j]]
                    rec.update(est_rank=i, score=float(g.ests[i].score), errors=e)
            out.append(rec)
    return out
