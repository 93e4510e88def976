"""BOP 2019 scoring protocol (bop_toolkit ``eval_bop19_pose.py``) plus the seeds' recall metrics.

Per target ``(scene_id, im_id, obj_id, inst_count)`` of ``test_targets_bop19.json``:

1. the estimates of that image and object are sorted by score and the top ``inst_count`` are kept
   (bop_toolkit ``eval_calc_errors`` with ``n_top = -1``);
2. GT instances with ``visib_fract < 0.1`` are not valid (``visib_gt_min``): they are neither counted nor matched
   (``visib_gt_min < 0``: the ``inst_count`` most visible GTs are valid, bop_toolkit's current default);
3. for every error type and threshold, estimates are matched greedily in decreasing score to the unmatched valid GT
   with the lowest error below the threshold (``pose_matching.match_poses``);
4. recall = matched valid GT instances / valid GT instances (``score.calc_localization_scores``); AR_x is the mean
   recall over the thresholds (and over the taus for VSD); AR = mean of AR_VSD, AR_MSSD, AR_MSPD.

Errors use the ``models_eval`` vertices as bop_toolkit does. VSD needs a depth image and a renderer; it is
computed on the images with depth only (``ar_vsd`` is None when none has depth, and AR is then the mean of the
other two), its depth renders in bop_toolkit's pixel convention by default (``vsd_pixel_convention``, docs/eval.md).

Seeds' metrics (matched in the same greedy way, one threshold each): ADD(-S) recall at 0.02/0.05/0.1 d (ADD-S =
``adi`` for objects with symmetries in models_info), 2D projection at 5 px, 5 cm 5 deg and 2 cm 2 deg (``re``/``te``),
and the ADD-S AUC of YCB-V / PoseCNN (VOCap over 0..10 cm). These are reported as the mean over objects of the
per-object recall; a target without a (matching) estimate counts as a miss.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from partpose.errors import InputError
from partpose.eval import pose_error as pe

VSD_DELTA = 15.0
VSD_TAUS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
VSD_THS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSSD_THS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSPD_THS = tuple(float(x) for x in np.arange(5, 51, 5))
VISIB_GT_MIN = 0.1
ADD_FRACTIONS = (0.02, 0.05, 0.1)
AUC_MAX_MM = 100.0

#: keys of scores.json (top level and per object)
SCORE_KEYS = (
    "ar", "ar_vsd", "ar_mssd", "ar_mspd",
    "recall_add_s_0.02d", "recall_add_s_0.05d", "recall_add_s_0.1d",
    "recall_proj2d_5px", "recall_5cm_5deg", "recall_2cm_2deg", "auc_add_s", "n_targets",
)


@dataclass
class EvalOptions:
    vsd: bool = True
    vsd_delta: float = VSD_DELTA
    vsd_taus: tuple = VSD_TAUS
    vsd_ths: tuple = VSD_THS
    mssd_ths: tuple = MSSD_THS
    mspd_ths: tuple = MSPD_THS
    visib_gt_min: float = VISIB_GT_MIN  # < 0: bop_toolkit's default, the inst_count most visible GTs are valid
    vsd_pixel_convention: str = "bop_toolkit"  # pose_error.PIXEL_CONVENTIONS; docs/eval.md
    max_points: int | None = None  # subsample model points (every k-th vertex) for speed; None = all (exact)
    targets_name: str = "test_targets_bop19.json"


@dataclass
class _Group:
    """One target: GT instances of obj_id in the image and the kept estimates (sorted by score)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int
    gt_ids: list  # indices in scene_gt of this object's instances
    gt_valid: np.ndarray  # (G,) bool
    gt_visib: list
    ests: list  # PoseResult, sorted by decreasing score
    width: int = 640
    has_depth: bool = False
    # errors: name -> (E, G) array (VSD: (E, G, T)); inf where not computed (invalid GT)
    errors: dict = field(default_factory=dict)


@dataclass
class EvalResult:
    scores: dict
    records: list  # per GT instance records (errors.json)
    curves: dict  # name -> {"x": [...], "y": [...], "xlabel": str}
    timings: dict  # metric -> seconds
    notes: list


# ---------------------------------------------------------------------------------------------------------------
# matching / scoring primitives


def match_poses(errors, thresholds, gt_valid) -> np.ndarray:
    """bop_toolkit ``match_poses`` for estimates already sorted by decreasing score.

    ``errors``: (E, G, k) error elements of each estimate w.r.t. each GT; ``thresholds``: (k,). An estimate is
    matched to the unmatched valid GT whose error elements are all the lowest so far and below the thresholds.
    Returns (G,) the index of the matched estimate for each GT, -1 where none.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim == 2:
        errors = errors[..., None]
    n_est, n_gt, k = errors.shape
    ths = np.asarray(thresholds, dtype=np.float64).reshape(k)
    matched = np.full(n_gt, -1, dtype=np.int64)
    valid = np.asarray(gt_valid, dtype=bool).reshape(n_gt)
    if k == 1:  # same result, vectorised over the GTs: the first GT with the lowest error below the threshold
        for i in range(n_est):
            e = np.where(valid & (matched < 0) & (errors[i, :, 0] < ths[0]), errors[i, :, 0], np.inf)
            if n_gt and np.isfinite(e).any():
                matched[int(np.argmin(e))] = i
        return matched
    for i in range(n_est):
        best_gt, best = -1, ths
        for g in range(n_gt):
            if not valid[g] or matched[g] >= 0:
                continue
            e = errors[i, g]
            if np.all(e < best):
                best_gt, best = g, e
        if best_gt >= 0:
            matched[best_gt] = i
    return matched


def vocap(dists, max_dist: float = AUC_MAX_MM) -> float:
    """Area under the accuracy-threshold curve as in PoseCNN / YCB-Video (``VOCap``), thresholds 0..max_dist.

    ``dists``: one error per target (mm), inf for a miss. Returns a value in [0, 1].
    """
    d = np.sort(np.asarray(dists, dtype=np.float64))
    n = len(d)
    if n == 0:
        return 0.0
    d[d > max_dist] = np.inf
    acc = np.cumsum(np.ones(n)) / n
    keep = np.isfinite(d)
    if not keep.any():
        return 0.0
    rec, prec = d[keep], acc[keep]
    mrec = np.concatenate(([0.0], rec, [max_dist]))
    mpre = np.concatenate(([0.0], prec, [prec[-1]]))
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_dist)


# ---------------------------------------------------------------------------------------------------------------
# model data


@dataclass
class _ModelData:
    obj_id: int
    pts: np.ndarray
    diameter: float
    syms: list
    symmetric: bool
    model: object = None  # the ObjectModel (for the renderer)
    corners: np.ndarray | None = None  # (8, 3) box of the mesh, object frame (VSD render boxes)


def _load_models(catalog, obj_ids, max_points) -> dict[int, _ModelData]:
    from partpose.geometry.symmetry import is_symmetric, symmetry_transforms

    out = {}
    for oid in sorted(obj_ids):
        if oid not in catalog:
            raise InputError(f"missing model for obj_id {oid}: no mesh for it in the models folder "
                             f"(the catalog has {catalog.obj_ids})")
        m = catalog[oid]  # load_mesh checks the units (check_units) and raises InputError
        info = catalog.info(oid)
        if "diameter" not in info:
            raise InputError(f"obj_id {oid}: models_info has no diameter")
        pts = np.asarray(m.vertices, dtype=np.float64)
        if max_points and len(pts) > max_points:
            pts = pts[:: int(math.ceil(len(pts) / max_points))]
        out[oid] = _ModelData(oid, pts, float(info["diameter"]), symmetry_transforms(info), is_symmetric(info), m,
                              pe.box_corners(m.vertices))
    return out


# ---------------------------------------------------------------------------------------------------------------
# main entry


def evaluate(dataset, results, catalog, options: EvalOptions | None = None, renderer_factory=None,
             progress=None) -> EvalResult:
    """Score ``results`` (list of ``PoseResult``) on ``dataset`` (``BopDataset``) with ``catalog`` (the
    ``models_eval`` models). ``renderer_factory(width, height)`` returns a renderer for VSD (default:
    ``partpose.render.Renderer``). ``progress(n_done, n_total)`` is called after each image."""
    opt = options or EvalOptions()
    if opt.vsd_pixel_convention not in pe.PIXEL_CONVENTIONS:
        raise InputError(f"unknown VSD pixel convention {opt.vsd_pixel_convention!r}; "
                         f"use one of {', '.join(pe.PIXEL_CONVENTIONS)}")
    notes: list[str] = []
    timings: dict[str, float] = defaultdict(float)

    targets = dataset.targets(opt.targets_name)
    if not targets:
        raise InputError(f"{dataset.root}: no evaluation targets")
    target_obj_ids = {t.obj_id for t in targets}
    for r in results:
        if r.obj_id not in catalog:
            raise InputError(f"results: unknown obj_id {r.obj_id} (scene {r.scene_id}, image {r.im_id}); "
                             f"the models folder has {catalog.obj_ids}")
    models = _load_models(catalog, target_obj_ids, opt.max_points)

    by_img_obj: dict[tuple, list] = defaultdict(list)
    for i, r in enumerate(results):
        by_img_obj[(r.scene_id, r.im_id, r.obj_id)].append((i, r))
    target_keys = {(t.scene_id, t.im_id, t.obj_id) for t in targets}
    n_ignored = sum(len(v) for k, v in by_img_obj.items() if k not in target_keys)
    if n_ignored:
        notes.append(f"{n_ignored} estimates are not for a target (image, object) and were ignored")

    # ---- build groups, per image --------------------------------------------------------------------------
    images: dict[tuple, list] = defaultdict(list)
    for t in targets:
        images[(t.scene_id, t.im_id)].append(t)

    groups: list[_Group] = []
    renderer_state = {"r": None, "failed": None, "size": None}
    n_images = len(images)
    any_depth = False
    for n_done, ((sid, im), im_targets) in enumerate(sorted(images.items()), start=1):
        gts = dataset.gt(sid, im)
        cam = dataset.camera(sid, im)
        depth = None
        if opt.vsd and dataset.has_depth(sid, im):
            depth = dataset.depth(sid, im)
            any_depth = True
        gt_depth_cache: dict[int, np.ndarray] = {}
        for t in sorted(im_targets, key=lambda t: t.obj_id):
            g_ids = [g.gt_index for g in gts if g.obj_id == t.obj_id]
            visib = []
            for gid in g_ids:
                info = gts[gid].info
                visib.append(float(info["visib_fract"]) if info and "visib_fract" in info else 1.0)
            valid = _valid_gts(visib, opt.visib_gt_min, t.inst_count)
            ests = sorted(by_img_obj.get((sid, im, t.obj_id), []), key=lambda e: -e[1].score)
            ests = [r for _, r in ests[: max(t.inst_count, 0)]]
            grp = _Group(sid, im, t.obj_id, t.inst_count, g_ids, valid, visib, ests, cam.width, depth is not None)
            _compute_errors(grp, gts, cam, models[t.obj_id], depth, opt, renderer_state, renderer_factory,
                            gt_depth_cache, timings)
            groups.append(grp)
        if progress is not None:
            progress(n_done, n_images)
    if renderer_state["failed"]:
        for g in groups:
            g.errors.pop("vsd", None)
        notes.append(f"VSD not computed: the renderer is unavailable ({renderer_state['failed']})")
    elif opt.vsd and not any_depth:
        notes.append("no test image has depth: VSD not computed, ar_vsd is null and ar = mean(ar_mssd, ar_mspd)")
    elif not opt.vsd:
        notes.append("VSD disabled: ar_vsd is null and ar = mean(ar_mssd, ar_mspd)")
    vsd_done = any("vsd" in g.errors for g in groups)
    if vsd_done:
        n_d = sum(1 for g in groups if g.has_depth)
        if n_d < len(groups):
            notes.append(f"VSD computed on the {n_d} of {len(groups)} targets whose image has depth")

    _check_units(groups, dataset)
    t0 = time.perf_counter()
    scores, curves, records = _score(groups, models, opt, vsd_done)
    timings["matching+scoring"] += time.perf_counter() - t0
    scores["notes"] = notes
    return EvalResult(scores, records, curves, dict(timings), notes)


def _valid_gts(visib, visib_gt_min: float, inst_count: int) -> np.ndarray:
    """(G,) bool: GTs that count. ``visib_gt_min >= 0``: visible fraction at least that (BOP19 paper, 0.1);
    below 0: the ``inst_count`` most visible ones (bop_toolkit ``eval_calc_scores`` with its default -1)."""
    v = np.asarray(visib, dtype=np.float64)
    if visib_gt_min >= 0:
        return v >= visib_gt_min
    valid = np.zeros(len(v), dtype=bool)
    valid[np.argsort(-v, kind="stable")[: max(int(inst_count), 0)]] = True
    return valid


def _check_units(groups, dataset) -> None:
    """Results in metres (BOP CSV is mm) make every error huge: detect them from the translation magnitudes."""
    ratios = []
    for g in groups:
        for e in g.ests:
            tn = float(np.linalg.norm(e.cam_from_obj.t))
            ratios.append(tn)
    if len(ratios) >= 1:
        med = float(np.median(ratios))
        if med < 10.0:  # a part 1 cm from the camera: almost surely metres
            raise InputError(f"results: the median translation is {med:.3g}, which looks like metres; "
                             "BOP results CSV files hold t in millimetres (multiply by 1000)")


def _get_renderer(state, factory, width, height, md: _ModelData):
    """The VSD renderer (created once per image size), with ``md``'s model uploaded; None when unavailable."""
    if state["failed"]:
        return None
    try:
        if state["r"] is None or state["size"] != (width, height):
            if factory is None:
                from partpose.render import Renderer as factory  # noqa: N813
            state["r"], state["size"], state["models"] = factory(width, height), (width, height), set()
        r = state["r"]
        if md.obj_id not in state["models"]:
            r.add_model(md.model, key=md.obj_id)
            state["models"].add(md.obj_id)
        return r
    except Exception as e:  # no render module yet, no EGL, ...
        state["failed"] = f"{type(e).__name__}: {e}"
        return None


def _compute_errors(grp: _Group, gts, cam, md: _ModelData, depth, opt, rstate, rfactory, gt_depth_cache, timings):
    E, G = len(grp.ests), len(grp.gt_ids)
    names = ("add", "adi", "mssd", "mspd", "re", "te", "proj")
    errs = {n: np.full((E, G), np.inf) for n in names}
    renderer = None
    if depth is not None and E > 0 and grp.gt_valid.any():
        renderer = _get_renderer(rstate, rfactory, depth.shape[1], depth.shape[0], md)
    vsd_errs = np.full((E, G, len(opt.vsd_taus)), np.inf) if depth is not None else None
    K = cam.K
    conv = opt.vsd_pixel_convention
    H, W = depth.shape if depth is not None else (0, 0)
    clock = time.perf_counter
    for i, est in enumerate(grp.ests):
        Re, te_ = est.cam_from_obj.R, est.cam_from_obj.t
        depth_est = None
        for j, gid in enumerate(grp.gt_ids):
            if not grp.gt_valid[j]:
                continue  # invalid GTs are never matched (bop_toolkit gt_valid_mask): skip their errors
            gp = gts[gid].cam_from_obj
            Rg, tg = gp.R, gp.t
            t0 = clock()
            errs["add"][i, j] = pe.add(Re, te_, Rg, tg, md.pts)
            t1 = clock()
            errs["adi"][i, j] = pe.adi(Re, te_, Rg, tg, md.pts)
            t2 = clock()
            errs["mssd"][i, j] = pe.mssd(Re, te_, Rg, tg, md.pts, md.syms)
            t3 = clock()
            errs["mspd"][i, j] = pe.mspd(Re, te_, Rg, tg, K, md.pts, md.syms)
            t4 = clock()
            errs["re"][i, j] = pe.re(Re, Rg)
            errs["te"][i, j] = pe.te(te_, tg)
            t5 = clock()
            errs["proj"][i, j] = pe.proj(Re, te_, Rg, tg, K, md.pts)
            t6 = clock()
            for n, dt in (("add", t1 - t0), ("adi", t2 - t1), ("mssd", t3 - t2), ("mspd", t4 - t3),
                          ("re+te", t5 - t4), ("proj", t6 - t5)):
                timings[n] += dt
            if renderer is not None and not rstate["failed"]:
                try:  # bop_toolkit eval_calc_errors: error 1 without rendering when the sphere images are apart
                    if not pe.sphere_projections_overlap(0.5 * md.diameter, te_, tg):
                        vsd_errs[i, j] = 1.0
                    else:  # renders and VSD on the object's pixel box only (the same numbers, less work)
                        if depth_est is None:
                            box = pe.render_box(md.corners, Re, te_, K, W, H)
                            depth_est = (box, pe.render_depth_box(renderer, md.obj_id, Re, te_, K, box, conv))
                        if gid not in gt_depth_cache:
                            box = pe.render_box(md.corners, Rg, tg, K, W, H)
                            gt_depth_cache[gid] = (box, pe.render_depth_box(renderer, md.obj_id, Rg, tg, K, box,
                                                                            conv))
                        vsd_errs[i, j] = pe.vsd_from_boxes(depth_est, gt_depth_cache[gid], depth, K, opt.vsd_delta,
                                                           opt.vsd_taus, True, md.diameter, "step")
                except Exception as e:  # a renderer failure must not lose the other metrics
                    rstate["failed"] = f"{type(e).__name__}: {e}"
                timings["vsd"] += clock() - t6
    grp.errors = errs
    if depth is not None:
        grp.errors["vsd"] = vsd_errs


# ---------------------------------------------------------------------------------------------------------------
# scoring


def _add_s_err(g: _Group, md: _ModelData) -> np.ndarray:
    """ADD-S (adi) for objects with symmetries, ADD otherwise (mm)."""
    return g.errors["adi"] if md.symmetric else g.errors["add"]


class _Matcher:
    """Runs bop_toolkit matching over all groups for one normalised error and threshold(s)."""

    def __init__(self, groups, models):
        self.groups = groups
        self.models = models
        self.valid_idx = [np.nonzero(g.gt_valid)[0].tolist() for g in groups]
        self.obj = np.array([g.obj_id for g in groups for j in range(len(g.gt_ids)) if g.gt_valid[j]], dtype=int)

    def run(self, errfn, ths, subset=None):
        """-> (matched est index per valid GT (N,), -1 = miss, mask (N,) of GTs in ``subset``)."""
        out, mask = [], []
        ths = np.asarray(ths, dtype=np.float64).reshape(-1)
        single_pos, single_err = [], []  # one estimate, one GT (the common case): compared at once below
        for g, vidx in zip(self.groups, self.valid_idx):
            if not len(vidx):
                continue
            inside = subset is None or subset(g)
            mask += [inside] * len(vidx)
            if not (len(g.ests) and inside):
                out += [-1] * len(vidx)
                continue
            e = errfn(g)
            if e.shape[:2] == (1, 1):
                single_pos.append(len(out))
                single_err.append(e.reshape(-1))
                out.append(-1)
                continue
            m = match_poses(e, ths, g.gt_valid)
            out += [int(m[j]) for j in vidx]
        out = np.array(out, dtype=int)
        if single_pos:  # matched (index 0) when every error element is below its threshold
            hit = np.all(np.stack(single_err) < ths, axis=1)
            out[np.asarray(single_pos)[hit]] = 0
        return out, np.array(mask, dtype=bool)

    def recalls(self, errfn, ths, subset=None):
        """-> (total recall or None, {obj_id: recall or None})."""
        m, mask = self.run(errfn, ths, subset)
        hit = m >= 0
        tot = float(hit[mask].mean()) if mask.any() else None
        per = {}
        for o in sorted(set(self.obj.tolist())):
            sel = mask & (self.obj == o)
            per[o] = float(hit[sel].mean()) if sel.any() else None
        return tot, per


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _score(groups, models, opt: EvalOptions, vsd_done: bool):
    M = _Matcher(groups, models)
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
        return _mean(tots), {o: _mean(v) for o, v in pers.items()}, curve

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
        res["ar_vsd"] = _mean(tots)
        curves["vsd"] = {"x": list(opt.vsd_ths), "y": curve.tolist(), "xlabel": "VSD threshold (mean over taus)"}
        for o in obj_ids:
            per_obj[o]["ar_vsd"] = _mean(pers[o])
        res["n_targets_vsd"] = int(M.run(lambda g: g.errors["te"], [np.inf], has_d)[1].sum())
    else:
        res["ar_vsd"] = None
        for o in obj_ids:
            per_obj[o]["ar_vsd"] = None
    for d in [res] + [per_obj[o] for o in obj_ids]:
        d["ar"] = _mean([d["ar_vsd"], d["ar_mssd"], d["ar_mspd"]])

    # --- seeds' metrics (mean over objects of per-object recall) -----------------------------------------------
    def seed_metric(key, errfn, ths):
        _, per = M.recalls(errfn, ths)
        for o in obj_ids:
            per_obj[o][key] = per[o]
        res[key] = _mean(per.values())

    adds_norm = lambda g: _add_s_err(g, models[g.obj_id]) / diam[g.obj_id]  # noqa: E731
    for f in ADD_FRACTIONS:
        seed_metric(f"recall_add_s_{f:g}d", adds_norm, [f])
    seed_metric("recall_proj2d_5px", lambda g: g.errors["proj"], [5.0])
    rete = lambda g: np.stack([g.errors["re"], g.errors["te"]], axis=-1)  # noqa: E731
    seed_metric("recall_5cm_5deg", rete, [5.0, 50.0])
    seed_metric("recall_2cm_2deg", rete, [2.0, 20.0])

    # AUC of ADD-S (YCB-V / PoseCNN): adi for every object, the matched estimate's error, inf for a miss.
    m, _ = M.run(lambda g: g.errors["adi"], [AUC_MAX_MM])
    dists = _matched_errors(groups, m, lambda g: g.errors["adi"])
    aucs = {o: vocap(dists[M.obj == o]) for o in obj_ids}
    for o in obj_ids:
        per_obj[o]["auc_add_s"] = aucs[o]
    res["auc_add_s"] = _mean(aucs.values())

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
        ys.append(_mean(per.values()))
        for o in obj_ids:
            per_curve[o].append(per[o])
    curves["add_s"] = {"x": fr, "y": ys, "per_object": {str(o): v for o, v in per_curve.items()},
                       "xlabel": "ADD(-S) threshold (fraction of diameter)"}
    px = list(range(1, 51))
    ys = [_mean(M.recalls(lambda g: g.errors["proj"], [p])[1].values()) for p in px]
    curves["proj2d"] = {"x": px, "y": ys, "xlabel": "2D projection threshold (px)"}

    records = _records(groups, models, M)
    return scores, curves, records


def _matched_errors(groups, matched, errfn) -> np.ndarray:
    out, k = [], 0
    for g in groups:
        e = errfn(g) if len(g.ests) else None
        for j in range(len(g.gt_ids)):
            if not g.gt_valid[j]:
                continue
            i = matched[k]
            out.append(float(e[i, j]) if i >= 0 else np.inf)
            k += 1
    return np.array(out, dtype=np.float64)


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _records(groups, models, M) -> list[dict]:
    """errors.json: one record per GT instance of every target, with the errors of the estimate matched to it
    by ADD(-S) without a threshold (greedy by score, lowest error)."""
    matched, _ = M.run(lambda g: _add_s_err(g, models[g.obj_id]), [np.inf])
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
