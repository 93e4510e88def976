"""``partpose predict``: part poses with any preset pipeline (``--method``; ``partpose.estimators.presets``).

- ``partpose predict --dataset DIR --out results.csv``: BOP results CSV over the dataset's test targets (depth is
  passed when the dataset has it).
- ``partpose predict --image IMG [--depth DEPTH] --camera CAMERA.json --out OUT_DIR``: ``poses.json`` (one schema
  for every method, see :func:`poses_document`) + ``overlay.png`` (the posed models drawn on the image), and a table
  of the poses on stdout.

Without ``--method`` the best measured preset on the bundled LM-O frame is used: ``rgbd-registration+refine`` when a depth
image is given (or sits beside the image in a BOP scene folder), else ``rgb-dense+refine``. Without ``--min-score`` the
pipeline's ``min_score`` filters the poses: its verifier's calibrated threshold (the ``+refine`` presets; each pose
is then printed with its confidence, and "no confident pose found" when none reaches it), 0 without a verifier.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg
from partpose.estimators.presets import methods_table

HELP = ("Estimate part poses with a preset pipeline (RGB networks or RGB-D registration): a BOP dataset -> results "
        "CSV, or one image (+ depth) -> poses.json + overlay.png.")
#: Printed below the options of ``predict --help``: every method, what it needs, its dev-set status.
EPILOG = "methods (--method):\n" + methods_table()
#: Where the bundled example models are looked for when nothing else gives a models folder (relative to the cwd).
BUNDLED_MODELS = Path("examples") / "lmo_mini" / "models"


@dataclass(frozen=True)
class Config:
    out: Path = arg(help="results CSV (with --dataset) or an output folder (with --image)")
    method: str | None = arg(None, help="preset pipeline, one of the methods below (default: rgbd-registration+refine "
                             "with depth, else rgb-dense+refine)", metavar="METHOD")
    dataset: Path | None = arg(None, help="BOP dataset folder: predict every test target image")
    image: Path | None = arg(None, help="one RGB image (PNG/JPEG)")
    depth: Path | None = arg(None, help="--image: its depth PNG (scaled by the camera JSON's depth_scale; default: "
                             "the BOP depth/ file beside the image when there is one)")
    rgb_only: bool = arg(False, help="--image: ignore any depth (the BOP depth/ file beside the image included)")
    camera: Path | None = arg(None, help="camera JSON for --image ({cam_K, width, height} or BOP camera.json); "
                              "default: the BOP scene_camera.json next to the image")
    models: Path | None = arg(None, help="models folder (default: DATASET/models, the models of the BOP dataset the "
                              "image is in, else ./examples/lmo_mini/models)")
    weights: Path | None = arg(None, help="weights of the method's network (default: the shipped LM-O model)")
    detector_weights: Path | None = arg(None, help="rgb-dense: keypoint-network weights whose instance masks give "
                                        "the boxes (default: the shipped LM-O keypoint model)")
    dense_pose: str = arg("patch", help="rgb-dense: patch (the learned Patch-PnP head) or pnp (PnP-RANSAC on the "
                          "dense correspondences)", choices=["patch", "pnp"])
    pnp: str = arg("epnp", help="rgb-keypoint: PnP inside RANSAC", choices=["epnp", "sqpnp"])
    split: str = arg("test", help="dataset split folder")
    min_score: float | None = arg(None, help="drop estimates scoring below this (default: the pipeline's min_score: "
                                  "the verifier's calibrated threshold for the +refine presets, 0 for the others; "
                                  "--min-score 0 keeps every pose, e.g. for BOP scoring)")
    threads: int = arg(1, help="CPU threads of torch and OpenCV (1 is fastest on a busy 2-core machine)")
    cell: Path | None = arg(None, help="--image / --bag: a robot cell JSON (docs/robot.md): grasps for the confident "
                            "poses -> grasps.json, drawn on overlay.png (--bag: the /partpose/grasps topic)")
    bag: Path | None = arg(None, help="a ROS 2 bag (rosbag2 folder, .mcap or .db3): run on its synchronised colour/depth/"
                           "camera_info frames and write the partpose topics to the --out bag (OUT.mcap: one file)")
    bag_topics: tuple[str, str, str] = arg(("/camera/color/image_raw", "/camera/aligned_depth_to_color/image_raw",
                                            "/camera/color/camera_info"), metavar=("COLOR", "DEPTH", "INFO"),
                                           help="--bag: the colour, depth (\"\" for none) and camera_info topics")
    working_range_mm: tuple[float, float] = arg((100.0, 3000.0), metavar=("MIN", "MAX"),
                                                help="the camera's working range: poses whose object centre is "
                                                "nearer or farther (mm) are never returned, with or without a "
                                                "verifier; so are poses that project outside the image")


def method_name(config: Config, has_depth: bool) -> str:
    from partpose.estimators.presets import default_preset, get_preset

    if config.method is None:
        return default_preset(has_depth)
    return get_preset(config.method).name  # an unknown or retired name: an InputError naming the presets


def make_estimator(name: str, config: Config, catalog):
    """The preset pipeline with the CLI's options (only those set away from their defaults are passed on)."""
    from partpose.errors import InputError
    from partpose.estimators.pipeline import WorkingRange
    from partpose.estimators.presets import make_pipeline

    over = {}
    wr = WorkingRange(*(float(v) for v in config.working_range_mm))
    if config.detector_weights is not None:
        over["detector_weights"] = config.detector_weights
    if config.dense_pose != "patch":
        from partpose.estimators.coarse.dense import DenseConfig

        over["dense"] = DenseConfig(pose=config.dense_pose)
    if config.pnp != "epnp":
        from partpose.estimators.coarse.keypoint import VotingConfig

        over["voting"] = VotingConfig(pnp=config.pnp)
    try:
        return make_pipeline(name, catalog, weights=config.weights, threads=max(int(config.threads), 1),
                             working_range=wr, **over)
    except TypeError as e:
        opts = ", ".join(f"--{k.replace('_', '-')}" for k in over) or "--weights"
        raise InputError(f"--method {name} does not take {opts} ({e})") from None


def find_models(config: Config) -> Path | None:
    """--models, else DATASET/models, else the models of the BOP dataset holding the image, else the bundled ones."""
    if config.models is not None:
        return config.models
    cands = []
    if config.dataset is not None:
        cands.append(config.dataset / "models")
    if config.image is not None:
        p = config.image.resolve()
        cands += [a / "models" for a in list(p.parents)[2:4]]  # DATASET/<split>/<scene>/rgb/IMG
    cands.append(BUNDLED_MODELS)
    return next((c for c in cands if c.is_dir()), None)


def load_catalog(models: Path | None, required: bool, name: str):
    from partpose.data.catalog import Catalog
    from partpose.errors import InputError

    if models is None:
        if required:
            raise InputError(f"--method {name} needs the parts' CAD models: pass --models DIR")
        return None
    return Catalog.from_dir(models)


def _bop_entry(image_path: Path) -> dict | None:
    import json

    p = image_path.resolve()
    sc = p.parent.parent / "scene_camera.json"
    if not sc.exists() or not p.stem.isdigit():
        return None
    return json.loads(sc.read_text()).get(str(int(p.stem)))


def load_observation(config: Config):
    """--image (+ --depth) + --camera -> (Observation, depth path or None). A BOP image's scene_camera.json entry
    gives the camera and depth scale, and its depth/ file the depth, when not passed."""
    from partpose.data.io import read_image, read_json
    from partpose.errors import InputError
    from partpose.estimators.base import Observation
    from partpose.estimators.common.depth import read_depth_image
    from partpose.geometry.camera import Camera

    image = read_image(config.image, "color")
    entry = _bop_entry(config.image)
    if config.camera is not None:
        camera = Camera.from_json(config.camera)
        depth_scale = float(read_json(config.camera).get("depth_scale", 1.0))
    elif entry is not None:
        camera = Camera(entry["cam_K"], image.shape[1], image.shape[0])
        depth_scale = float(entry.get("depth_scale", 1.0))
    else:
        raise InputError("--image needs --camera CAMERA.json (or an image inside a BOP scene folder)")
    if (camera.width, camera.height) != (image.shape[1], image.shape[0]):
        sx, sy = image.shape[1] / camera.width, image.shape[0] / camera.height
        if abs(sx - sy) > 1e-3:
            raise InputError(f"{config.image} is {image.shape[1]}x{image.shape[0]} but the camera is "
                             f"{camera.width}x{camera.height} (different aspect)")
        camera = camera.scaled(sx, sy)
    if config.rgb_only and config.depth is not None:
        raise InputError("--rgb-only and --depth contradict each other: give one")
    depth_path = config.depth
    if depth_path is None and entry is not None and not config.rgb_only:
        beside = config.image.resolve().parent.parent / "depth" / (config.image.stem + ".png")
        depth_path = beside if beside.exists() else None
    depth = read_depth_image(depth_path, depth_scale, camera) if depth_path is not None else None
    return Observation(image, camera, depth), depth_path


def jsonable(v):
    """numpy arrays/scalars, tuples, Poses -> JSON types; anything else unknown -> None (dropped by the caller)."""
    import numpy as np

    from partpose.geometry.pose import Pose

    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Pose):
        return v.to_list16()
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): x for k, x in ((k, jsonable(x)) for k, x in v.items()) if x is not None}
    return None


def confidence_threshold(pipeline) -> float | None:
    """The pipeline's confidence threshold (``Pipeline.min_score``) when it has a verifier, else None (its scores
    are not calibrated confidences)."""
    if getattr(pipeline, "verifier", None) is None:
        return None
    return float(pipeline.min_score)


def poses_document(est, *, image, depth, camera, method: str, time_s: float, models, min_score: float,
                   threshold: float | None = None) -> dict:
    """The ``poses.json`` schema (every method): ``image``, ``depth`` (path or null), ``camera`` ({cam_K, width,
    height, ...}), ``method`` (preset), ``models``, ``min_score`` (the filter applied), ``confidence_threshold``
    (the verifier's threshold; null without a verifier), ``time_s``, ``timings_s`` (per stage), ``poses``: best
    first, each ``obj_id``, ``score``, ``confident`` (score >= confidence_threshold; null without a verifier),
    ``cam_from_obj`` (16 numbers row-major, mm), ``R`` (9, row-major), ``t_mm`` (3), ``source`` and ``extras`` (the
    stage's details, JSON types only); ``dropped``: the hypotheses a stage refused and why (each ``obj_id``,
    ``t_mm``, ``source``, ``reason``: outside the working range or the image, no contour, a better hypothesis...).
    ``partpose grasp`` refuses poses below ``confidence_threshold``."""
    order = sorted(range(len(est)), key=lambda i: -est.scores[i])
    poses = []
    for i in order:
        p, e, sc = est.poses[i], est.extras[i], float(est.scores[i])
        poses.append({"obj_id": int(est.obj_ids[i]), "score": sc,
                      "confident": None if threshold is None else bool(sc >= threshold), "cam_from_obj": p.to_list16(),
                      "R": p.R.reshape(-1).tolist(), "t_mm": p.t.tolist(), "source": str(e.get("source", "")),
                      "extras": jsonable({k: v for k, v in e.items() if k != "source"})})
    return {"image": str(image), "depth": None if depth is None else str(depth), "camera": camera.to_dict(),
            "method": method, "models": None if models is None else str(models), "min_score": float(min_score),
            "confidence_threshold": threshold, "time_s": float(time_s),
            "timings_s": {k: float(v) for k, v in est.timings.items()}, "poses": poses,
            "dropped": [{"obj_id": int(h.obj_id), "t_mm": [float(v) for v in h.cam_from_obj.t],
                         "source": str(h.source), "reason": str(h.extras.get("reason", ""))} for h in est.dropped]}


def draw_overlay(image, est, camera, catalog):
    """The posed models filled (45 % opacity) on the image, their axes (x red, y green, z blue: half the diameter
    long) and ``obj:score`` labels; a pose whose model is not in ``catalog`` gets the axes only (50 mm)."""
    import cv2
    import numpy as np

    from partpose.geometry.camera import project_points

    out = image.copy()
    palette = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
               (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]
    layer = out.copy()
    for i in np.argsort(np.asarray(est.scores, dtype=np.float64)):
        oid, pose, score = est.obj_ids[i], est.poses[i], est.scores[i]
        col = palette[oid % len(palette)]
        length = 50.0
        if catalog is not None and oid in catalog:
            m = catalog[oid]
            length = 0.5 * m.diameter
            f = m.faces
            if len(f) > 4000:
                f = f[np.random.default_rng(0).choice(len(f), 4000, replace=False)]
            if np.all(pose.apply(m.vertices)[:, 2] > 1):
                tri = np.round(project_points(m.vertices, pose, camera)[f] * 4).astype(np.int32)
                for t in tri:
                    cv2.fillConvexPoly(layer, t, col, lineType=cv2.LINE_AA, shift=2)
        if pose.t[2] <= 1:
            continue
        ax = project_points(np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]]), pose, camera)
        if not np.all(np.isfinite(ax)) or np.abs(ax).max() > 1e5:
            continue
        o = tuple(int(round(c)) for c in ax[0])
        for k, c in ((1, (255, 0, 0)), (2, (0, 255, 0)), (3, (0, 0, 255))):
            cv2.line(out, o, tuple(int(round(c_)) for c_ in ax[k]), c, 2, cv2.LINE_AA)
        cv2.putText(out, f"{oid}:{score:.2f}", (o[0] + 5, o[1] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return cv2.addWeighted(layer, 0.45, out, 0.55, 0)


def print_table(doc: dict, n_below: int = 0) -> None:
    """The poses; with a verifier each with its confidence and whether it reaches the threshold. Says "no
    confident pose found" when no pose is left or (with a verifier) none reaches the threshold; ``n_below``: poses
    the --min-score filter left out."""
    poses, thr = doc["poses"], doc.get("confidence_threshold")
    print(f"{doc['method']}: {len(poses)} poses in {doc['time_s']:.1f} s (score >= {doc['min_score']:g}"
          + (f"; confident at >= {thr:g}" if thr is not None else "") + ")")
    if poses:
        head = "confidence" if thr is not None else "score"
        print(f"  {'obj':>4} {head:>10}  {'t_mm (x, y, z)':>26}  source")
        for p in poses:
            t = ", ".join(f"{v:7.1f}" for v in p["t_mm"])
            mark = "" if thr is None else ("  confident" if p["confident"] else "  not confident")
            print(f"  {p['obj_id']:>4} {p['score']:10.3f}  {t:>26}  {p['source']}{mark}")
    if not poses or (thr is not None and not any(p["confident"] for p in poses)):
        hidden = f" ({n_below} poses below --min-score {doc['min_score']:g}; --min-score 0 lists them)" if n_below else ""
        print("no confident pose found" + hidden)
    elif n_below:
        print(f"  + {n_below} pose(s) below --min-score {doc['min_score']:g}, not returned (--min-score 0 lists them)")


def _dataset(config: Config) -> int:
    import numpy as np
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from partpose.data.bop import BopDataset
    from partpose.data.results import write_results_csv
    from partpose.errors import InputError
    from partpose.estimators.presets import get_preset
    from partpose.estimators.runner import predict_dataset

    if config.out.suffix.lower() != ".csv":
        raise InputError(f"{config.out}: with --dataset, --out must be a .csv file")
    ds = BopDataset(config.dataset, config.split)
    has_depth = any(ds.has_depth(t.scene_id, t.im_id) for t in ds.targets())
    name = method_name(config, has_depth)
    preset = get_preset(name)
    models = find_models(config)
    catalog = load_catalog(models, True, name)
    est = make_estimator(name, config, catalog)
    print(f"predict --method {name} on {config.dataset} ({preset.description})")
    with Progress(TextColumn("predict"), BarColumn(), MofNCompleteColumn(), TextColumn("images"),
                  TimeElapsedColumn(), transient=False) as bar:
        task = bar.add_task("predict", total=None)
        rows, times = predict_dataset(est, config.dataset, split=config.split, catalog=catalog,
                                      needs_depth=preset.needs_depth,
                                      progress=lambda d, t: bar.update(task, completed=d, total=t))
    min_score = config.min_score if config.min_score is not None else float(getattr(est, "min_score", 0.0))
    n_all = len(rows)
    rows = [r for r in rows if r.score >= min_score]
    write_results_csv(config.out, rows)
    if n_all > len(rows):
        print(f"left out {n_all - len(rows)} estimates scoring below {min_score:g} (--min-score 0 keeps them)")
    if times:
        keys = [k for k in times[0] if "." not in k]
        mean = {k: 1000 * float(np.mean([t.get(k, 0.0) for t in times])) for k in keys}
        print("mean ms per image: " + ", ".join(f"{k} {v:.0f}" for k, v in mean.items()))
    print(f"wrote {len(rows)} estimates for {len(times)} images to {config.out}")
    return 0


def main(config: Config) -> int:
    import time

    from partpose.data.io import write_image_atomic, write_json_atomic
    from partpose.errors import InputError
    from partpose.estimators.presets import get_preset

    if sum(v is not None for v in (config.dataset, config.image, config.bag)) != 1:
        raise InputError("give exactly one of --dataset DIR, --image IMG or --bag BAG")
    if config.method is not None:
        get_preset(config.method)  # an unknown or retired name fails before any input is read
    if config.dataset is not None:
        return _dataset(config)
    if config.bag is not None:
        return _bag(config)
    obs, depth_path = load_observation(config)
    name = method_name(config, obs.has_depth)
    preset = get_preset(name)
    if preset.needs_depth and not obs.has_depth:
        raise InputError(f"--method {name} needs depth: pass --depth DEPTH.png")
    models = find_models(config)
    catalog = load_catalog(models, preset.needs_depth, name)
    est = make_estimator(name, config, catalog)
    thr = confidence_threshold(est)
    min_score = config.min_score if config.min_score is not None else (thr or 0.0)
    t0 = time.perf_counter()
    everything = est.estimate(obs, catalog)
    res = everything.filter(min_score)
    dt = time.perf_counter() - t0
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    doc = poses_document(res, image=config.image, depth=depth_path, camera=obs.camera, method=name, time_s=dt,
                         models=models, min_score=min_score, threshold=thr)
    write_json_atomic(out / "poses.json", doc)
    overlay = draw_overlay(obs.image, res, obs.camera, catalog)
    grasps = None
    if config.cell is not None:
        from partpose.robot.plan import grasps_for_prediction

        grasps, overlay = grasps_for_prediction(config.cell, res, max(min_score, thr or 0.0), obs, overlay)
        write_json_atomic(out / "grasps.json", grasps)
    write_image_atomic(out / "overlay.png", overlay)
    print_table(doc, n_below=len(everything) - len(res))
    if grasps is not None:
        best = {}
        for g in grasps["grasps"]:
            best.setdefault(g["instance"], g)
        print(f"{len(grasps['grasps'])} collision-free grasps for {len(best)} confident parts "
              f"({len(grasps['rejected'])} rejected, {len(grasps['refused_poses'])} poses refused): "
              + ", ".join(f"obj {g['obj_id']} {g['gripper']} clear {g['clearance_mm']:.0f} mm" for g in best.values())
              + f" -> {out / 'grasps.json'}")
    far = [d for d in doc["dropped"] if d["source"] == "working-range"]
    if far:
        print(f"  {len(far)} pose(s) never returned: " + "; ".join(f"obj {d['obj_id']} {d['reason']}" for d in far[:4])
              + (" ..." if len(far) > 4 else ""))
    print(f"wrote {out / 'poses.json'} and {out / 'overlay.png'}")
    return 0


def _bag(config: Config) -> int:
    """``predict --bag IN --out OUT``: the bag's frames (``ros.bag.read_frames``) through the method, the node's
    topics written into a new bag (``ros.bag.predict_frames``)."""
    from partpose.errors import InputError
    from partpose.estimators.presets import get_preset
    from partpose.ros.bag import predict_frames, read_frames

    color_t, depth_t, info_t = config.bag_topics
    frames, times, has_depth = read_frames(config.bag, color_t, depth_t, info_t)
    if not frames:
        raise InputError(f"--bag {config.bag}: no frame with colour" + (" + depth" if depth_t else "") +
                         " + camera_info within 20 ms of each other")
    name = method_name(config, has_depth)
    if get_preset(name).needs_depth and not has_depth:
        raise InputError(f"--method {name} needs depth: the bag has no {depth_t!r} topic")
    catalog = load_catalog(find_models(config), True, name)
    est = make_estimator(name, config, catalog)
    thr = confidence_threshold(est)
    threshold = config.min_score if config.min_score is not None else (thr or 0.0)
    cell = None
    if config.cell is not None:
        from partpose.robot.cell import Cell

        cell = Cell.from_json(config.cell)
    return predict_frames(frames, times, est, catalog, threshold, cell, name, config.out)
