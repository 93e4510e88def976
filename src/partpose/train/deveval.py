"""Development evaluation used during training: ADD(-S) recall at 0.1 d on a BOP dataset (e.g. the 40 LM-O test
images). Images run through the one dataset runner (``estimators.runner.predict_dataset``, re-exported here); errors come
from ``eval.pose_error``; the official BOP scores come from ``partpose eval``. Never trains on it."""

from __future__ import annotations

import numpy as np

from partpose.estimators.base import Detection2D
from partpose.estimators.runner import predict_dataset
from partpose.geometry.pose import Pose

__all__ = ["add_recall", "gt_detections", "pose_error", "predict_dataset", "proj2d_error"]


def gt_detections(ds, scene_id: int, im_id: int, min_visib: float = 0.1) -> list[Detection2D]:
    """Oracle 2D detections from the GT: the visible box (``bbox_visib``) of every instance with ``visib_fract >=
    min_visib``, score 1. For ablations that isolate the pose stage from detection (never for reported results
    without saying so)."""
    out = []
    for g in ds.gt(scene_id, im_id):
        info = g.info or {}
        x, y, w, h = info.get("bbox_visib", (0, 0, 0, 0))
        if w > 0 and h > 0 and float(info.get("visib_fract", 1.0)) >= min_visib:
            out.append(Detection2D(g.obj_id, (x - 0.5, y - 0.5, w, h), 1.0, extras={"source": "gt"}))
    return out


def pose_error(pose_est: Pose, pose_gt: Pose, pts: np.ndarray, symmetric: bool) -> float:
    """ADD (or ADD-S / ADI for a symmetric object) of two poses over model points ``pts`` (N, 3) mm -> mm
    (``eval.pose_error``, Hinterstoisser et al., "Model based training, detection and pose estimation of
    texture-less 3D objects in heavily cluttered scenes")."""
    from partpose.eval.pose_error import add, adi

    return (adi if symmetric else add)(pose_est.R, pose_est.t, pose_gt.R, pose_gt.t, pts)


def add_recall(rows, root, split: str = "test", threshold: float = 0.1, n_points: int = 2000) -> dict:
    """ADD(-S) recall per object at ``threshold`` * diameter (ADD-S for symmetric objects); the top
    ``inst_count`` estimates per (image, object) are matched to the GT instances (min error)."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog

    ds = BopDataset(root, split)
    cat = Catalog.from_dir(ds.models_eval_dir)
    pts = {}
    by_key: dict[tuple[int, int, int], list] = {}
    for r in rows:
        by_key.setdefault((r.scene_id, r.im_id, r.obj_id), []).append(r)
    hits: dict[int, list[bool]] = {}
    proj: dict[int, list[float]] = {}
    adds: dict[int, list[float]] = {}
    for t in ds.targets():
        oid = t.obj_id
        if oid not in pts:
            v = np.asarray(cat[oid].vertices, dtype=np.float64)
            rng = np.random.default_rng(0)
            pts[oid] = v[rng.choice(len(v), min(n_points, len(v)), replace=False)]
        info = cat.info(oid)
        sym = bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))
        diam = float(info["diameter"])
        ests = sorted(by_key.get((t.scene_id, t.im_id, oid), []), key=lambda r: -r.score)[: t.inst_count]
        gts = [g for g in ds.gt(t.scene_id, t.im_id) if g.obj_id == oid]
        cam = ds.camera(t.scene_id, t.im_id)
        for g in gts[: t.inst_count]:
            if not ests:
                hits.setdefault(oid, []).append(False)
                proj.setdefault(oid, []).append(float("inf"))
                adds.setdefault(oid, []).append(float("inf"))
                continue
            err = min(pose_error(e.cam_from_obj, g.cam_from_obj, pts[oid], sym) for e in ests)
            hits.setdefault(oid, []).append(err < threshold * diam)
            adds.setdefault(oid, []).append(err / diam)
            proj.setdefault(oid, []).append(min(proj2d_error(e.cam_from_obj, g.cam_from_obj, pts[oid][:300], cam)
                                                for e in ests))
    per_obj = {int(o): float(np.mean(h)) for o, h in sorted(hits.items())}

    def mean_over_objects(d, f):
        return float(np.mean([np.mean(f(np.asarray(v))) for v in d.values()])) if d else 0.0

    return {"per_object": per_obj, "mean": float(np.mean(list(per_obj.values()))) if per_obj else 0.0,
            "n_targets": int(sum(len(h) for h in hits.values())),
            # more sensitive figures for the learning curve while the 0.1 d recall is still ~0
            "add_0.3d": mean_over_objects(adds, lambda a: a < 0.3), "add_0.5d": mean_over_objects(adds, lambda a: a < 0.5),
            "proj2d_5px": mean_over_objects(proj, lambda a: a < 5), "proj2d_20px": mean_over_objects(proj, lambda a: a < 20),
            "proj2d_50px": mean_over_objects(proj, lambda a: a < 50),
            "detected": mean_over_objects(proj, np.isfinite)}


def proj2d_error(pose_est: Pose, pose_gt: Pose, pts: np.ndarray, camera) -> float:
    """Mean 2D distance (px) between the model points projected with both poses (Brachmann's 2D projection)."""
    from partpose.geometry.camera import project

    ze = pose_est.apply(pts)[:, 2]
    if np.any(ze <= 1e-3):
        return float("inf")
    return float(np.linalg.norm(project(pose_est.apply(pts), camera.K) - project(pose_gt.apply(pts), camera.K),
                                axis=1).mean())


def detection_scores(detector, root, split: str = "test", max_images: int = 0, models=None,
                     records: list | None = None, progress: bool = False) -> dict:
    """A ``base.Detector`` over a BOP split's target images (all images without a targets file): top-box recall
    of the visible GT boxes (visib_fract >= 0.1, IoU >= 0.5), AP50 (COCO definition, ``eval.detection``) and seed
    000's keypoint error sigma (Eq. 9: mean pixel distance of the top detection's keypoints to the GT keypoint
    projections, over detected instances with IoU >= 0.5) when the detections carry ``extras['keypoints_2d']``.
    Scenes without ``scene_gt_info.json`` are detected but not scored. ``records``: a list that receives
    ``(scene_id, im_id, detections, seconds)`` per image; ``models``: the models folder (default: the dataset's)."""
    import time

    from tqdm import tqdm

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.errors import InputError
    from partpose.estimators.base import Observation
    from partpose.eval.detection import DetBox, GtBox, average_precision, iou_xywh, top_box_recall
    from partpose.geometry.camera import project_points

    ds = BopDataset(root, split)
    catalog = Catalog.from_dir(models or ds.models_dir)
    images = sorted({(t.scene_id, t.im_id) for t in ds.targets()}) if (ds.root / "test_targets_bop19.json").exists() \
        else [(s, i) for s in ds.scene_ids() for i in ds.image_ids(s)]
    if max_images:
        images = images[:max_images]
    if not images:
        raise InputError(f"{ds.split_dir}: no images")
    dets, gts, kp_err = [], [], []
    for sid, im in tqdm(images, desc="detect", unit="img", disable=not progress):
        obs = Observation(ds.rgb(sid, im), ds.camera(sid, im))
        t0 = time.perf_counter()
        found = detector.detect(obs, catalog)
        if records is not None:
            records.append((sid, im, found, time.perf_counter() - t0))
        for d in found:
            x, y, w, h = d.box_xywh
            dets.append(DetBox(sid, im, d.obj_id, (x + 0.5, y + 0.5, w, h), d.score))  # -> BOP first-pixel boxes
        if not (ds.scene_dir(sid) / "scene_gt_info.json").exists():
            continue
        for g, info in zip(ds.gt(sid, im), ds.gt_info(sid, im), strict=True):
            gb = GtBox(sid, im, g.obj_id, tuple(float(v) for v in info["bbox_visib"]), float(info["visib_fract"]))
            gts.append(gb)
            mine = [d for d in found if d.obj_id == g.obj_id]
            if not mine or gb.visib_fract < 0.1 or "keypoints_2d" not in mine[0].extras:
                continue
            top = max(mine, key=lambda d: d.score)
            x, y, w, h = top.box_xywh
            if iou_xywh((x + 0.5, y + 0.5, w, h), gb.bbox_xywh) < 0.5:
                continue
            uv = project_points(np.asarray(catalog[g.obj_id].keypoints), g.cam_from_obj, obs.camera)
            kp_err.append(float(np.linalg.norm(np.asarray(top.extras["keypoints_2d"]) - uv, axis=1).mean()))
    rec = top_box_recall(dets, gts)
    ap = average_precision(dets, gts)
    return {"recall": rec["recall"], "n_gt": rec["n_gt"], "per_object": rec["per_object"], "ap50": ap["ap"],
            "ap50_per_object": ap["per_object"], "kp_sigma_px": float(np.mean(kp_err)) if kp_err else float("nan"),
            "n_images": len(images)}
