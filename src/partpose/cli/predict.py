"""``partpose predict``: poses from RGB images with the keypoint-voting network (``--method keypoint``), the
OA-Pose dense-correspondence network (``--method dense``, boxes from the keypoint network's instance masks) or from
depth by CAD registration (``--method registration``).

- ``partpose predict --dataset DIR --out results.csv``: BOP results CSV over the dataset's test targets.
- ``partpose predict --image IMG --camera CAMERA.json --out OUT_DIR``: ``poses.json`` + ``overlay.png`` (the posed
  models drawn on the image).

``--weights`` defaults to the model shipped in the repository for the method (8 LM-O objects, trained on renders
only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Estimate part poses (keypoint or dense network from RGB, or registration from depth): a BOP dataset -> "
        "results CSV, or one image -> JSON + overlay.")


@dataclass(frozen=True)
class Config:
    out: Path = arg(help="results CSV (with --dataset) or an output folder (with --image)")
    dataset: str = arg("", help="BOP dataset folder: predict every test target image")
    image: str = arg("", help="one RGB image (PNG/JPEG)")
    camera: str = arg("", help="camera JSON for --image ({cam_K, width, height} or BOP camera.json); default: the BOP scene_camera.json next to the image")
    weights: str = arg("", help="weights file of the method's network (default: the shipped LM-O model)")
    detector_weights: str = arg("", help="--method dense: keypoint-network weights whose instance masks give the "
                                         "boxes (default: the shipped LM-O keypoint model)")
    dense_pose: str = arg("patch", help="--method dense: patch (the learned Patch-PnP head) or pnp (PnP-RANSAC on "
                                        "the dense correspondences)", choices=["patch", "pnp"])
    split: str = arg("test", help="dataset split folder")
    models: str = arg("", help="models folder for the overlay (default: DATASET/models or the LM-O models)")
    min_score: float = arg(0.0, help="drop estimates scoring below this")
    threads: int = arg(1, help="torch CPU threads (1 is fastest on a busy 2-core machine)")
    pnp: str = arg("epnp", help="PnP inside RANSAC", choices=["epnp", "sqpnp"])
    method: str = arg("keypoint", help="keypoint (RGB keypoint voting), dense (RGB dense correspondences) or "
                                       "registration (depth, mask-free CAD registration)",
                      choices=["keypoint", "dense", "registration"])
    depth: str = arg("", help="--method registration --image: depth PNG (scaled by the camera JSON's depth_scale)")


def _registration(config: Config) -> int:
    """``--method registration``: see ``partpose.estimators.registration.predict_dataset`` / ``predict_frame``."""
    from partpose.data.io import write_json_atomic
    from partpose.errors import InputError
    from partpose.estimators import registration as reg

    if config.dataset:
        n = reg.predict_dataset(config.dataset, config.out, split=config.split)
        print(f"wrote {n} estimates to {config.out}")
        return 0
    if not (config.depth and config.camera and config.models):
        raise InputError("--method registration --image needs --depth, --camera and --models")
    res = reg.predict_frame(config.depth, config.camera, config.models, rgb_path=config.image)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "poses.json", {"poses": [{"obj_id": o, "score": s, "cam_from_obj": p.to_list16()}
                                                     for o, p, s, _ in res]})
    print(f"wrote {len(res)} poses to {out / 'poses.json'}")
    return 0


def _draw_overlay(image, est, camera, catalog, keypoints):
    import cv2
    import numpy as np

    from partpose.geometry.camera import project_points

    out = image.copy()
    palette = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
               (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
    layer = out.copy()
    order = np.argsort(np.asarray(est.scores))
    for i in order:
        oid, pose, score = est.obj_ids[i], est.poses[i], est.scores[i]
        col = palette[oid % len(palette)]
        if catalog is not None and oid in catalog:
            m = catalog[oid]
            v = m.vertices
            f = m.faces
            if len(f) > 4000:
                f = f[np.random.default_rng(0).choice(len(f), 4000, replace=False)]
            z = pose.apply(v)[:, 2]
            if np.all(z > 1):
                uv = project_points(v, pose, camera)
                tri = np.round(uv[f] * 4).astype(np.int32)
                for t in tri:
                    cv2.fillConvexPoly(layer, t, col, lineType=cv2.LINE_AA, shift=2)
        kp = project_points(keypoints[oid], pose, camera)
        for p in kp:
            if np.all(np.isfinite(p)):
                cv2.circle(out, (int(round(p[0])), int(round(p[1]))), 3, col, -1, lineType=cv2.LINE_AA)
        c = kp[-1]
        if np.all(np.isfinite(c)):
            cv2.putText(out, f"{oid}:{score:.2f}", (int(c[0]) + 5, int(c[1]) - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return cv2.addWeighted(layer, 0.45, out, 0.55, 0)


def _bop_camera(image_path: Path, image):
    import json

    from partpose.geometry.camera import Camera

    p = image_path.resolve()
    sc = p.parent.parent / "scene_camera.json"
    if not sc.exists() or not p.stem.isdigit():
        return None
    entry = json.loads(sc.read_text()).get(str(int(p.stem)))
    if entry is None:
        return None
    return Camera(entry["cam_K"], image.shape[1], image.shape[0])


def main(config: Config) -> int:
    import json
    import time

    import numpy as np
    import torch

    from partpose.data.io import read_image, write_image_atomic, write_json_atomic
    from partpose.errors import InputError
    from partpose.estimators.keypoint import DEFAULT_WEIGHTS, KeypointPoseEstimator, VotingConfig

    if bool(config.dataset) == bool(config.image):
        raise InputError("give exactly one of --dataset DIR or --image IMG")
    if config.method == "registration":
        return _registration(config)
    torch.set_num_threads(max(int(config.threads), 1))
    if config.method == "dense":
        from partpose.estimators.dense import DEFAULT_DENSE_WEIGHTS, DenseConfig, DensePoseEstimator

        weights = Path(config.weights) if config.weights else DEFAULT_DENSE_WEIGHTS
        est = DensePoseEstimator.from_weights(weights, config.detector_weights or None,
                                              DenseConfig(pose=config.dense_pose))
        keypoints = est.detector.keypoints
    else:
        weights = Path(config.weights) if config.weights else DEFAULT_WEIGHTS
        est = KeypointPoseEstimator.from_weights(weights, VotingConfig(pnp=config.pnp))
        keypoints = est.keypoints

    if config.dataset:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from partpose.data.results import write_results_csv
        from partpose.train.deveval import predict_dataset

        out = Path(config.out)
        if out.suffix.lower() != ".csv":
            raise InputError(f"{out}: with --dataset, --out must be a .csv file")
        with Progress(TextColumn("predict"), BarColumn(), MofNCompleteColumn(), TextColumn("images"),
                      TimeElapsedColumn(), transient=False) as bar:
            task = bar.add_task("predict", total=None)
            rows, times = predict_dataset(est, config.dataset, split=config.split,
                                          progress=lambda d, t: bar.update(task, completed=d, total=t))
        rows = [r for r in rows if r.score >= config.min_score]
        write_results_csv(out, rows)
        if times:
            mean = {k: 1000 * float(np.mean([t.get(k, 0.0) for t in times])) for k in times[0]}
            print("mean ms per image: " + ", ".join(f"{k} {v:.0f}" for k, v in mean.items()))
        print(f"wrote {len(rows)} estimates for {len(times)} images to {out}")
        return 0

    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation
    from partpose.geometry.camera import Camera

    image = read_image(config.image, "color")
    if config.camera:
        camera = Camera.from_json(config.camera)
    else:  # an image inside a BOP scene folder: its scene_camera.json entry
        camera = _bop_camera(Path(config.image), image)
        if camera is None:
            raise InputError("--image needs --camera CAMERA.json (or an image inside a BOP scene folder)")
    if (camera.width, camera.height) != (image.shape[1], image.shape[0]):
        sx, sy = image.shape[1] / camera.width, image.shape[0] / camera.height
        if abs(sx - sy) > 1e-3:
            raise InputError(f"{config.image} is {image.shape[1]}x{image.shape[0]} but the camera is "
                             f"{camera.width}x{camera.height} (different aspect)")
        camera = camera.scaled(sx, sy)
    t0 = time.perf_counter()
    res = est.estimate(Observation(image, camera))
    dt = time.perf_counter() - t0
    keep = [i for i in range(len(res)) if res.scores[i] >= config.min_score]
    for name in ("poses", "obj_ids", "scores", "extras"):
        setattr(res, name, [getattr(res, name)[i] for i in keep])
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    catalog = None
    models = Path(config.models) if config.models else None
    if models is None:
        for cand in (Path(config.image).resolve().parents[3] / "models" if len(Path(config.image).resolve().parents) > 3
                     else None, Path(__file__).resolve().parents[4] / "shared" / "data" / "lmo" / "models"):
            if cand is not None and cand.is_dir():
                models = cand
                break
    if models is not None and models.is_dir():
        try:
            catalog = Catalog.from_dir(models)
        except InputError:
            catalog = None
    doc = {"image": str(config.image), "camera": camera.to_dict(), "weights": str(weights), "time_s": dt,
           "timings_s": res.timings,
           "poses": [{"obj_id": int(o), "score": float(s), "cam_from_obj": p.to_list16(),
                      "R": p.R.reshape(-1).tolist(), "t_mm": p.t.tolist(),
                      **({"keypoints_2d": np.asarray(e["keypoints_2d"]).tolist()} if "keypoints_2d" in e else {}),
                      **({"box": list(e["box"])} if "box" in e else {})}
                     for o, p, s, e in zip(res.obj_ids, res.poses, res.scores, res.extras)]}
    write_json_atomic(out / "poses.json", doc)
    write_image_atomic(out / "overlay.png", _draw_overlay(image, res, camera, catalog, keypoints))
    print(json.dumps({"n_poses": len(res), "time_ms": round(1000 * dt, 1), "out": str(out)}))
    for o, p, s in sorted(zip(res.obj_ids, res.poses, res.scores), key=lambda x: -x[2]):
        print(f"  obj {o:3d}  score {s:.3f}  t_mm {np.round(p.t, 1).tolist()}")
    return 0
