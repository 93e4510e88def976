"""Development evaluation used during training: ADD(-S) recall at 0.1 d on a BOP dataset (e.g. the 40 LM-O test
images). Simple and self-contained (the official BOP scores come from ``partpose eval``). Never trains on it."""

from __future__ import annotations

import numpy as np

from partpose.geometry.pose import Pose


def add_error(pose_est: Pose, pose_gt: Pose, pts: np.ndarray) -> float:
    return float(np.linalg.norm(pose_est.apply(pts) - pose_gt.apply(pts), axis=1).mean())


def adi_error(pose_est: Pose, pose_gt: Pose, pts: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    e = pose_est.apply(pts)
    g = pose_gt.apply(pts)
    d, _ = cKDTree(e).query(g, k=1)
    return float(d.mean())


def gt_detections(ds, scene_id: int, im_id: int, min_visib: float = 0.1) -> list[dict]:
    """Oracle 2D detections from the GT: the visible box (``bbox_visib``) of every instance with ``visib_fract >=
    min_visib``, score 1. For ablations that isolate the pose stage from detection (never for reported results
    without saying so)."""
    out = []
    for g in ds.gt(scene_id, im_id):
        info = g.info or {}
        x, y, w, h = info.get("bbox_visib", (0, 0, 0, 0))
        if w > 0 and h > 0 and float(info.get("visib_fract", 1.0)) >= min_visib:
            out.append({"obj_id": g.obj_id, "box": (x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5), "score": 1.0})
    return out


def predict_dataset(estimator, root, split: str = "test", targets_only: bool = True, progress=None,
                    detections=None):
    """Run ``estimator`` on every image with a target -> list of ``PoseResult`` (BOP CSV rows) and timings.
    ``detections``: optional ``f(dataset, scene_id, im_id) -> [{obj_id, box, score}]`` passed to the estimator."""
    import time

    from partpose.data.bop import BopDataset
    from partpose.data.results import PoseResult
    from partpose.estimators.base import Observation

    ds = BopDataset(root, split)
    targets = ds.targets()
    wanted: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        wanted.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    rows = []
    times = []
    for n, (sid, im) in enumerate(sorted(wanted)):
        obs = Observation(ds.rgb(sid, im), ds.camera(sid, im))
        t0 = time.perf_counter()
        est = estimator.estimate(obs) if detections is None else estimator.estimate(
            obs, detections=detections(ds, sid, im))
        dt = time.perf_counter() - t0
        times.append(est.timings)
        order = np.argsort(-np.asarray(est.scores)) if len(est) else []
        for i in order:
            oid = est.obj_ids[i]
            if targets_only and oid not in wanted[(sid, im)]:
                continue
            rows.append(PoseResult(sid, im, oid, float(est.scores[i]), est.poses[i], dt))
        if progress is not None:
            progress(n + 1, len(wanted))
    return rows, times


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
            err = min((adi_error if sym else add_error)(e.cam_from_obj, g.cam_from_obj, pts[oid]) for e in ests)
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
