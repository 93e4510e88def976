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

This module builds the targets and runs the protocol; the errors are in ``bop19_errors``, the matching and
recalls in ``bop19_recall``, the scores.json / errors.json content in ``bop19_scores`` (all re-exported here).
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.eval import pose_error as pe
from partpose.eval.bop19_errors import ModelData, TargetGroup, compute_errors, load_models
from partpose.eval.bop19_recall import AUC_MAX_MM, match_poses, vocap
from partpose.eval.bop19_scores import ADD_FRACTIONS, SCORE_KEYS, score

# re-exported: the errors, matching and scores live in bop19_errors / bop19_recall / bop19_scores
__all__ = ["ADD_FRACTIONS", "AUC_MAX_MM", "MSPD_THS", "MSSD_THS", "SCORE_KEYS", "VISIB_GT_MIN", "VSD_DELTA",
           "VSD_TAUS", "VSD_THS", "EvalOptions", "EvalResult", "ModelData", "TargetGroup", "evaluate",
           "match_poses", "vocap"]

VSD_DELTA = 15.0
VSD_TAUS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
VSD_THS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSSD_THS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
MSPD_THS = tuple(float(x) for x in np.arange(5, 51, 5))
VISIB_GT_MIN = 0.1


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
class EvalResult:
    scores: dict
    records: list  # per GT instance records (errors.json)
    curves: dict  # name -> {"x": [...], "y": [...], "xlabel": str}
    timings: dict  # metric -> seconds
    notes: list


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
    models = load_models(catalog, target_obj_ids, opt.max_points)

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

    groups: list[TargetGroup] = []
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
            grp = TargetGroup(sid, im, t.obj_id, t.inst_count, g_ids, valid, visib, ests, cam.width, depth is not None)
            compute_errors(grp, gts, cam, models[t.obj_id], depth, opt, renderer_state, renderer_factory,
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
    scores, curves, records = score(groups, models, opt, vsd_done)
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
