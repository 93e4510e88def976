"""``bench_registration.py compare``: partpose's mask-free registration and its full RGB-D pipeline against a plain
Open3D FPFH + RANSAC + ICP baseline and OpenCV contrib's surface_matching PPF, side by side in one run, on the
real LM-O RGB-D frame (test/000002 image 3, 8 parts) and on synthetic RGB-D table scenes (``rgbd_scenes.py``).

Per method: time per frame, recall (ADD(-S) < 0.1 d, best-scored pose per object id against the nearest GT
instance of that id, over the GT instances at least ``--min-visib`` visible), confident-wrong poses (the
pipeline's ``extras['confident']`` poses with ADD(-S) >= 0.1 d, or of an object that is not in the frame), and the
spread over seeds. Also time against the number of catalog parts searched and against the number of scene points
(a PNG + JSON).

partpose's registration is measured as the coarse stage of the pipeline run (the same
``RegistrationEstimator(catalog, RegistrationConfig(maskfree=MaskFreeConfig(seed=s))).estimate(obs, catalog)``
call the pipeline makes; its poses are recorded before refinement), so the two cost one search, not two.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CV_PYTHON = Path("/tmp/cvc/bin/python")  # a venv with opencv-contrib-python-headless + numpy (not the project's)


def load_str() -> str:
    la = os.getloadavg()
    return f"load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"


@dataclass
class Frame:
    """One frame: ``obs`` (Observation), ``gts`` [(obj_id, cam_from_obj, visib_fract)], ``search_ids`` (the
    catalog parts every method searches for)."""

    name: str
    variant: str
    obs: object
    gts: list
    search_ids: list[int]


@dataclass
class Outcome:
    """What one method returned on one frame: ``poses`` [(obj_id, cam_from_obj, score, confident)], ``t_s``."""

    poses: list
    t_s: float
    extra: dict = field(default_factory=dict)


class Errors:
    """ADD(-S) in fractions of the diameter, on 2000 surface samples per model (symmetries: ADD-S)."""

    def __init__(self, catalog):
        self.catalog = catalog
        self._pts: dict[int, np.ndarray] = {}

    def frac_d(self, oid: int, pose, gt) -> float:
        from scipy.spatial import cKDTree

        m = self.catalog[oid]
        if oid not in self._pts:
            self._pts[oid] = m.sample_surface(2000, seed=0)[0]
        p = self._pts[oid]
        pe, pg = pose.apply(p), gt.apply(p)
        e = cKDTree(pe).query(pg)[0].mean() if m.symmetric else np.linalg.norm(pe - pg, axis=1).mean()
        return float(e / m.diameter)

    def nearest(self, frame: Frame, oid: int, pose) -> tuple[float, float]:
        """(error / d of the nearest GT instance of ``oid``, its visibility); (inf, 0) when ``oid`` is absent."""
        best = (np.inf, 0.0)
        for o, gt, vis in frame.gts:
            if o == oid:
                e = self.frac_d(oid, pose, gt)
                if e < best[0]:
                    best = (e, vis)
        return best


def score_outcome(frame: Frame, out: Outcome, errors: Errors, min_visib: float) -> dict:
    """Recall targets, right ones, confident and confident-wrong counts, per-target errors."""
    best: dict[int, tuple] = {}
    for oid, pose, score, conf in out.poses:
        if oid not in best or score > best[oid][1]:
            best[oid] = (pose, score, conf)
    targets = sorted({o for o, _, v in frame.gts if v >= min_visib})
    rows = []
    for oid in targets:
        if oid in best:
            e, vis = errors.nearest(frame, oid, best[oid][0])
            rows.append(dict(obj=oid, err=e, vis=vis, score=best[oid][1], right=bool(e < 0.1)))
        else:
            rows.append(dict(obj=oid, err=None, vis=None, score=None, right=False))
    conf = [(oid, pose) for oid, pose, _, c in out.poses if c]
    cw = [oid for oid, pose in conf if errors.nearest(frame, oid, pose)[0] >= 0.1]
    poses = [dict(obj=oid, t_mm=[round(float(x), 1) for x in pose.t], score=round(float(s), 3), confident=bool(c),
                  err=round(min(errors.nearest(frame, oid, pose)[0], 99.0), 3)) for oid, pose, s, c in out.poses]
    return dict(frame=frame.name, variant=frame.variant, t=out.t_s, n_targets=len(targets),
                n_right=sum(r["right"] for r in rows), n_confident=len(conf), confident_wrong=len(cw),
                confident_wrong_ids=cw, targets=rows, extra=out.extra, poses=poses)


# --------------------------------------------------------------------------------------------------- partpose
class _Recording:
    """Wraps the pipeline's coarse stage and keeps a copy of what it returned (the registration's poses)."""

    def __init__(self, inner):
        self.inner = inner
        self.last = None

    def estimate(self, observation, catalog=None, detections=None):
        res = self.inner.estimate(observation, catalog, detections)
        self.last = [(int(o), p, float(s), dict(e)) for o, p, s, e in res]
        return res


def _with_fields(default, overrides, option: str):
    """``default`` (a frozen dataclass) with ``overrides`` ("field=value", values as Python literals) applied;
    unknown fields, nested configs and unparsable values raise ``InputError`` naming ``option``."""
    import ast
    import dataclasses

    from partpose.errors import InputError

    fields = sorted(f.name for f in dataclasses.fields(default))
    kw = {}
    for o in overrides:
        name, eq, text = (x.strip() for x in o.partition("="))
        if not eq or name not in fields:
            raise InputError(f"{option} {o!r}: expected FIELD=VALUE with FIELD one of {', '.join(fields)}")
        if dataclasses.is_dataclass(getattr(default, name)):
            raise InputError(f"{option} {o!r}: {name} is a nested config; only plain fields can be set")
        try:
            kw[name] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise InputError(f"{option} {o!r}: {text!r} is not a Python literal (a number, True / False, a tuple "
                             "or a quoted string)") from None
    return replace(default, **kw)


def maskfree_config(seed: int = 0, overrides=()):
    """``MaskFreeConfig`` with ``seed`` and ``overrides`` ("field=value" strings, values as Python literals, e.g.
    ``polish=3``, ``refs=1000``) -- the benchmarks' ``--set`` option, to measure a knob against the default in
    one session; "refine.field=value" strings are left to ``pipeline_options``. Unknown fields, nested configs
    and unparsable values raise ``InputError``."""
    from partpose.estimators.coarse.registration import MaskFreeConfig

    own = [o for o in overrides if not o.strip().startswith("refine.")]
    return replace(_with_fields(MaskFreeConfig(), own, "--set"), seed=seed)


def pipeline_options(seed: int = 0, overrides=()) -> dict:
    """``make_pipeline`` keyword arguments for the RGB-D preset with ``maskfree_config(seed, overrides)`` and,
    when ``overrides`` holds "refine.field=value" strings (e.g. ``refine.iterations=(2,2,2,6)``), a
    ``RefineConfig`` with those fields."""
    from partpose.estimators.coarse.registration import RegistrationConfig
    from partpose.estimators.refine.region import RefineConfig

    out = {"registration": RegistrationConfig(maskfree=maskfree_config(seed, overrides))}
    ref = [o.strip()[len("refine."):] for o in overrides if o.strip().startswith("refine.")]
    if ref:
        out["refine"] = _with_fields(RefineConfig(), ref, "--set refine.")
    return out


class Partpose:
    """``make_pipeline("rgbd-registration+refine", catalog)`` with ``maskfree.seed`` (and ``maskfree``
    overrides, ``pipeline_options``); registration poses from its coarse stage."""

    def __init__(self, catalog, seed: int, reg_min_score: float = 0.5, maskfree=()):
        from partpose.estimators.presets import make_pipeline

        self.pipe = make_pipeline("rgbd-registration+refine", catalog, **pipeline_options(seed, maskfree))
        self.rec = _Recording(self.pipe.coarse)
        self.pipe.coarse = self.rec
        self.catalog = catalog
        self.reg_min_score = reg_min_score

    def run(self, frame: Frame) -> tuple[Outcome, Outcome]:
        sub = self.catalog.subset(frame.search_ids)
        t0 = time.perf_counter()
        res = self.pipe.estimate(frame.obs, sub)
        wall = time.perf_counter() - t0
        tm = dict(res.timings)
        reg = Outcome([(o, p, s, s >= self.reg_min_score) for o, p, s, _ in self.rec.last], float(tm["coarse"]),
                      {"n_poses": len(self.rec.last)})
        pipe = Outcome([(int(o), p, float(s), bool(e.get("confident", False))) for o, p, s, e in res], wall,
                       {k: round(float(v), 3) for k, v in tm.items()})
        return reg, pipe


# ------------------------------------------------------------------------------------------------ scene cloud
def scene_cloud(obs, seed: int, plane_mm: float = 6.0, max_height_mm: float = 320.0):
    """Scene points (N, 3) mm of ``obs.depth`` (2 mm voxels) with the dominant plane (seeded RANSAC) and everything
    behind it or more than ``max_height_mm`` above it removed, as an Open3D cloud with normals oriented to the
    camera; also the number of valid depth pixels."""
    import open3d as o3d

    d = obs.depth
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    K = obs.camera.K
    pts = np.c_[(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc = pc.voxel_down_sample(2.0)
    o3d.utility.random.seed(int(seed))
    plane, _ = pc.segment_plane(plane_mm, 3, 500)
    n = np.asarray(plane[:3])
    side = 1.0 if plane[3] >= 0 else -1.0  # the camera (origin) lies at signed distance plane[3]
    s = (np.asarray(pc.points) @ n + plane[3]) * side  # > 0: in front of the plane, on the camera's side
    keep = (s > plane_mm) & (s < max_height_mm)
    pc = pc.select_by_index(np.nonzero(keep)[0])
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8.0, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc, len(z)


# ---------------------------------------------------------------------------------------------- Open3D baseline
class Open3dBaseline:
    """The tutorial recipe, mask-free: each whole CAD model (surface samples, voxel ``voxel_frac_d`` x d) against
    the whole plane-removed scene cloud: FPFH (radius 5 voxels), RANSAC on feature matches (``max_iterations``,
    confidence 0.999, edge-length + distance checkers), point-to-plane ICP (2 rounds). Score: ICP fitness (inlier
    fraction of the model's voxels; no confidence, so none of its poses counts as confident)."""

    def __init__(self, catalog, max_iterations: int = 20000, voxel_frac_d: float = 0.04):
        self.catalog = catalog
        self.max_iterations = max_iterations
        self.voxel_frac_d = voxel_frac_d
        self._models: dict = {}
        self.prep_s = 0.0

    def voxel(self, oid: int) -> float:
        v = self.voxel_frac_d * self.catalog[oid].diameter
        return float(min(max(round(v * 2) / 2, 2.5), 10.0))  # 0.5 mm steps, so scene features are shared

    @staticmethod
    def _fpfh(pc, vox):
        import open3d as o3d

        return o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * vox, max_nn=100))

    def model(self, oid: int):
        import open3d as o3d

        if oid not in self._models:
            t0 = time.perf_counter()
            vox = self.voxel(oid)
            p, n = self.catalog[oid].sample_surface(20000, seed=0)
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
            pc.normals = o3d.utility.Vector3dVector(n)
            pc = pc.voxel_down_sample(vox)
            self._models[oid] = (pc, self._fpfh(pc, vox))
            self.prep_s += time.perf_counter() - t0
        return self._models[oid]

    def run(self, frame: Frame, seed: int, scene=None) -> Outcome:
        import open3d as o3d

        reg = o3d.pipelines.registration
        for oid in frame.search_ids:
            self.model(oid)  # model-side one-off, outside the timing
        t0 = time.perf_counter()
        pc, n_valid = scene if scene is not None else scene_cloud(frame.obs, seed)
        feats: dict = {}
        poses = []
        for oid in frame.search_ids:
            o3d.utility.random.seed(int(seed) * 1000 + oid)
            vox = self.voxel(oid)
            if vox not in feats:
                sd = pc.voxel_down_sample(vox)
                sd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * vox, max_nn=30))
                sd.orient_normals_towards_camera_location(np.zeros(3))
                feats[vox] = (sd, self._fpfh(sd, vox))
            sd, sf = feats[vox]
            mp, mf = self._models[oid]
            if len(sd.points) < 10:
                continue
            r = reg.registration_ransac_based_on_feature_matching(
                mp, sd, mf, sf, False, 1.5 * vox, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * vox)],
                reg.RANSACConvergenceCriteria(self.max_iterations, 0.999))
            T = r.transformation
            for dist in (1.5 * vox, 0.6 * vox):
                r = reg.registration_icp(mp, sd, dist, T, reg.TransformationEstimationPointToPlane(),
                                         reg.ICPConvergenceCriteria(max_iteration=30))
                T = r.transformation
            poses.append((oid, _pose(T), float(r.fitness), False))
        return Outcome(poses, time.perf_counter() - t0, {"scene_points": len(pc.points), "valid_px": n_valid})


def _pose(T):
    from partpose.geometry.pose import Pose

    T = np.asarray(T, np.float64)
    return Pose(T[:3, :3], T[:3, 3])


# --------------------------------------------------------------------------------------------- OpenCV PPF worker
class OpenCvPpf:
    """OpenCV contrib ``ppf_match_3d`` in its own venv (``CV_PYTHON``), driven through ``ppf_cv_worker.py``;
    ``why_not`` says why it is unusable (then ``run`` is not called). Model: 5000 surface samples + normals,
    relative sampling ``rel_sampling`` (0.1: 0.3 s to train a part here; 0.07 takes 7 s, OpenCV's 0.05 > 15 s,
    its default 0.025 far longer), distance 0.05; scene: the plane-removed cloud, sampled at max(0.05 d, 6 mm) per
    object, ``n_references`` of its points as references (OpenCV pairs each with every sampled scene point: all
    5134 at 8 mm took 15.6 s for one object on a synthetic frame); the 5 heaviest poses ICP-refined, the lowest residual kept. Deterministic (no seed)."""

    def __init__(self, catalog, python: Path = CV_PYTHON, rel_sampling: float = 0.1, min_scene_step_mm: float = 6.0,
                 n_references: int = 200):
        self.catalog = catalog
        self.min_scene_step_mm = min_scene_step_mm
        self.n_references = n_references
        self.why_not = None
        self.prep_s = 0.0
        self._trained: set[int] = set()
        self._tmp = Path(tempfile.mkdtemp(prefix="ppfcv-"))
        self.proc = None
        if not Path(python).exists():
            self.why_not = (f"{python} not found: make it with `python3 -m venv /tmp/cvc && /tmp/cvc/bin/pip install "
                            "opencv-contrib-python-headless numpy` (kept apart from the project's "
                            "opencv-python-headless, which the contrib wheel would replace)")
            return
        try:
            self.proc = subprocess.Popen([str(python), str(HERE / "ppf_cv_worker.py"), f"{rel_sampling},0.05,0.2"],
                                         stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, text=True)
            hello = json.loads(self.proc.stdout.readline())
            self.version = hello.get("cv2")
        except Exception as e:
            self.why_not = f"the OpenCV worker did not start ({type(e).__name__}: {e})"

    def _ask(self, req: dict) -> dict:
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        ans = json.loads(self.proc.stdout.readline())
        if not ans.get("ok"):
            raise RuntimeError(ans.get("error"))
        return ans

    def train(self, oid: int) -> None:
        if oid in self._trained:
            return
        p, n = self.catalog[oid].sample_surface(5000, seed=0)
        path = self._tmp / f"model_{oid}.npy"
        np.save(path, np.c_[p, n].astype(np.float32))
        t0 = time.perf_counter()
        self._ask({"cmd": "train", "obj_id": oid, "path": str(path)})
        self.prep_s += time.perf_counter() - t0
        self._trained.add(oid)

    def run(self, frame: Frame, scene) -> Outcome:
        for oid in frame.search_ids:
            self.train(oid)  # model-side one-off, outside the timing
        t0 = time.perf_counter()
        pc, n_valid = scene if scene is not None else scene_cloud(frame.obs, 0)
        pts = np.asarray(pc.points)
        path = self._tmp / "scene.npy"
        np.save(path, np.c_[pts, np.asarray(pc.normals)].astype(np.float32))
        extent = float(np.max(pts.max(axis=0) - pts.min(axis=0))) if len(pts) else 1.0
        step = {o: max(0.05 * self.catalog[o].diameter, self.min_scene_step_mm) for o in frame.search_ids}
        rsd = {str(o): min(step[o] / extent, 0.5) for o in frame.search_ids}
        # references: OpenCV pairs every reference with every sampled scene point (~0.65 us a pair here), so a
        # fixed number of them (Drost's 1/5 of the scene points would cost minutes on the real frame)
        n_at = {v: max(len(pc.voxel_down_sample(v).points), 1) for v in set(step.values())}
        rss = {str(o): float(min(1.0, self.n_references / n_at[step[o]])) for o in frame.search_ids}
        ans = self._ask({"cmd": "match", "path": str(path), "obj_ids": list(frame.search_ids), "top": 5,
                         "rel_scene_distance": rsd, "rel_scene_sample": rss})
        poses = []
        for oid in frame.search_ids:
            r = ans["results"][str(oid)]
            if r["pose"] is not None:
                poses.append((oid, _pose(r["pose"]), float(r["votes"]), False))
        return Outcome(poses, time.perf_counter() - t0, {"scene_points": len(pts)})

    def close(self) -> None:
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)


# ---------------------------------------------------------------------------------------------------- frames
def real_frame(lmo: Path) -> Frame:
    from partpose.data.bop import BopDataset
    from partpose.estimators.base import Observation

    ds = BopDataset(lmo)
    obs = Observation(ds.rgb(2, 3), ds.camera(2, 3), ds.depth(2, 3))
    gts = [(g.obj_id, g.cam_from_obj, float(g.info["visib_fract"])) for g in ds.gt(2, 3)]
    return Frame("LM-O 2/3", "real", obs, gts, sorted({g[0] for g in gts}))


def synth_frames(cache: Path, lmo: Path, n: int, seed: int, search: str, all_ids: list[int]) -> tuple[Path, list]:
    from rgbd_scenes import SceneSetConfig, load_frames, make_scene_set

    from partpose.estimators.base import Observation

    cfg = SceneSetConfig(n_scenes=max(n, 1), seed=seed)
    root = make_scene_set(cache, lmo / "models", cfg)
    out = []
    for f in load_frames(root, cfg)[:n]:
        ids = sorted({g[0] for g in f.gts}) if search == "scene" else list(all_ids)
        out.append(Frame(f.name, f.variant, Observation(f.rgb, f.camera, f.depth), f.gts, ids))
    return root, out


# ------------------------------------------------------------------------------------------------------ report
def summarise(rows: list[dict]) -> dict:
    """Per (method, seed): frames, time, recall; per method: mean over seeds and the spread (max - min)."""
    out: dict = {}
    for m in sorted({r["method"] for r in rows}):
        per_seed = {}
        for s in sorted({r["seed"] for r in rows if r["method"] == m}):
            sel = [r for r in rows if r["method"] == m and r["seed"] == s]
            d = {}
            for part, keep in (("real", lambda r: r["variant"] == "real"), ("synth", lambda r: r["variant"] != "real"),
                               ("kinect", lambda r: r["variant"] == "kinect"),
                               ("realsense", lambda r: r["variant"] == "realsense")):
                q = [r for r in sel if keep(r)]
                if not q:
                    continue
                nt, nr = sum(r["n_targets"] for r in q), sum(r["n_right"] for r in q)
                d[part] = dict(frames=len(q), targets=nt, right=nr, recall=nr / max(nt, 1),
                               t_mean=float(np.mean([r["t"] for r in q])), t_median=float(np.median([r["t"] for r in q])),
                               confident=sum(r["n_confident"] for r in q),
                               confident_wrong=sum(r["confident_wrong"] for r in q))
            per_seed[s] = d
        agg = {}
        for part in ("real", "synth", "kinect", "realsense"):
            vals = [d[part] for d in per_seed.values() if part in d]
            if not vals:
                continue
            rec = [v["recall"] for v in vals]
            tm = [v["t_median"] for v in vals]
            agg[part] = dict(recall=float(np.mean(rec)), recall_spread=float(max(rec) - min(rec)),
                             t_median=float(np.mean(tm)), t_spread=float(max(tm) - min(tm)),
                             t_mean=float(np.mean([v["t_mean"] for v in vals])),
                             confident_wrong=float(np.mean([v["confident_wrong"] for v in vals])),
                             confident_wrong_max=int(max(v["confident_wrong"] for v in vals)),
                             confident=float(np.mean([v["confident"] for v in vals])),
                             right=[v["right"] for v in vals], targets=vals[0]["targets"], seeds=len(vals))
        out[m] = dict(per_seed=per_seed, all=agg)
    return out


CONFIDENCE = {"partpose-pipeline": "extras['confident']", "partpose-registration": "score >= 0.5",
              "open3d-fpfh-ransac-icp": "none (no confidence)", "opencv-ppf": "none (no confidence)"}


def print_table(summary: dict) -> None:
    print("\n| method | seeds | real: s/frame, right/8, conf. wrong | synth: s/frame (median), recall (kinect / "
          "realsense / all), conf. wrong (mean, max) | spread over seeds: recall, s/frame | confident = |")
    print("|---|---|---|---|---|---|")
    for m, s in summary.items():
        a = s["all"]
        r, y = a.get("real"), a.get("synth")
        real = (f"{r['t_median']:.2f}, {'/'.join(str(x) for x in r['right'])} of {r['targets']}, "
                f"{r['confident_wrong']:.1f}") if r else "-"
        syn = "-"
        if y:
            k, rs = a.get("kinect"), a.get("realsense")
            syn = (f"{y['t_median']:.2f}, {k['recall'] if k else float('nan'):.3f} / "
                   f"{rs['recall'] if rs else float('nan'):.3f} / {y['recall']:.3f} ({y['targets']} targets), "
                   f"{y['confident_wrong']:.1f}, {y['confident_wrong_max']}")
        spread = f"{y['recall_spread']:.3f}, {y['t_spread']:.2f} s" if y else "-"
        print(f"| {m} | {(y or r)['seeds']} | {real} | {syn} | {spread} | {CONFIDENCE.get(m, '?')} |")


def per_object(rows: list[dict]) -> None:
    """Synthetic recall per object id and method (all seeds pooled)."""
    methods = sorted({r["method"] for r in rows})
    objs = sorted({t["obj"] for r in rows if r["variant"] != "real" for t in r["targets"]})
    print("\nsynthetic recall per object (seeds pooled): obj " + " ".join(f"{o:>5d}" for o in objs))
    for m in methods:
        cells = []
        for o in objs:
            ts = [t for r in rows if r["method"] == m and r["variant"] != "real" for t in r["targets"] if t["obj"] == o]
            cells.append(f"{np.mean([t['right'] for t in ts]):5.2f}" if ts else "    -")
        print(f"  {m:24s} " + " ".join(cells))
    cw: dict = {}
    for r in rows:
        if r["variant"] != "real":
            for o in r["confident_wrong_ids"]:
                cw.setdefault(r["method"], {}).setdefault(o, 0)
                cw[r["method"]][o] += 1
    for m, d in cw.items():
        print(f"  confident-wrong poses by object, {m} (seeds pooled; absent parts included): "
              + ", ".join(f"{o}: {n}" for o, n in sorted(d.items())))


# ------------------------------------------------------------------------------------------------------- driver
@dataclass(frozen=True)
class CompareConfig:
    """What ``compare`` runs: ``scenes`` synthetic frames (+ the real one unless ``real`` is False), ``seeds``
    seeds, the methods in ``methods``; ``search``: "all" (every catalog part searched in every synthetic frame)
    or "scene" (the frame's GT parts only); the sweeps unless ``sweeps`` is False."""

    scenes: int = 20
    seeds: int = 3
    scene_seed: int = 0
    real: bool = True
    search: str = "all"
    methods: tuple[str, ...] = ("partpose", "open3d", "opencv")
    o3d_iterations: int = 20000
    min_visib: float = 0.1
    sweeps: bool = True
    sweep_parts: tuple[int, ...] = (1, 4, 8, 16)
    sweep_keep: tuple[float, ...] = (0.25, 0.5, 1.0)
    cache: Path = Path("/tmp/partpose-bench")
    out_json: Path = Path("/tmp/partpose-bench/compare.json")
    plot: Path | None = None  # PNG of the sweeps (its numbers beside it, .json)
    maskfree: tuple[str, ...] = ()  # "field=value" overrides of partpose's MaskFreeConfig (``maskfree_config``)


def _log_row(r: dict) -> None:
    bad = [t["obj"] for t in r["targets"] if not t["right"]]
    print(f"  {r['method']:24s} seed {r['seed']} {r['frame']:9s} ({r['variant']:9s}) {r['t']:6.2f} s  right "
          f"{r['n_right']}/{r['n_targets']}  confident {r['n_confident']} (wrong {r['confident_wrong']}"
          f"{' ' + str(r['confident_wrong_ids']) if r['confident_wrong_ids'] else ''})  missed {bad}  [{load_str()}]",
          flush=True)


def run_compare(cfg: CompareConfig, lmo: Path) -> dict:
    from partpose.data.catalog import Catalog

    t_start = time.perf_counter()
    print(f"compare: {cfg.scenes} synthetic scenes (scene seed {cfg.scene_seed}, search {cfg.search}), "
          f"{'the real LM-O frame, ' if cfg.real else ''}{cfg.seeds} seed(s), methods {', '.join(cfg.methods)}; "
          f"{load_str()}; partpose from {Path(sys.modules['partpose'].__file__).parent}")
    cache = Path(cfg.cache)
    from rgbd_scenes import mixed_models

    models = mixed_models(cache / "models", lmo / "models")
    catalog = Catalog.from_dir(models)
    frames = [real_frame(lmo)] if cfg.real else []
    if cfg.scenes > 0:
        _, syn = synth_frames(cache, lmo, cfg.scenes, cfg.scene_seed, cfg.search, catalog.obj_ids)
        frames += syn
    errors = Errors(catalog)
    rows: list[dict] = []
    scenes = {}

    partial = Path(cfg.out_json).with_suffix(".partial.json")
    partial.parent.mkdir(parents=True, exist_ok=True)

    def add(method, seed, frame, out):
        r = {"method": method, "seed": seed, **score_outcome(frame, out, errors, cfg.min_visib)}
        rows.append(r)
        _log_row(r)
        partial.write_text(json.dumps({"rows": rows}, default=_jsonable))  # survives a killed run

    notes: dict = {}
    if "partpose" in cfg.methods:
        for s in range(cfg.seeds):
            pp = Partpose(catalog, s, maskfree=cfg.maskfree)
            for f in frames:
                reg, pipe = pp.run(f)
                add("partpose-registration", s, f, reg)
                add("partpose-pipeline", s, f, pipe)
            if s == 0 and cfg.real:  # the real frame again, warm (every model cache built)
                reg, pipe = pp.run(frames[0])
                notes["partpose_real_warm_s"] = {"registration": reg.t_s, "pipeline": pipe.t_s,
                                                 "timings": pipe.extra}
                print(f"  partpose real frame again, warm: registration {reg.t_s:.2f} s, pipeline {pipe.t_s:.2f} s "
                      f"{pipe.extra} [{load_str()}]")
    if "open3d" in cfg.methods:
        base = Open3dBaseline(catalog, cfg.o3d_iterations)
        for s in range(cfg.seeds):
            for f in frames:
                t0 = time.perf_counter()
                sc = scene_cloud(f.obs, s)
                t_scene = time.perf_counter() - t0
                scenes.setdefault(f.name, sc)
                out = base.run(f, s, sc)
                out.t_s += t_scene
                add("open3d-fpfh-ransac-icp", s, f, out)
        notes["open3d_model_prep_s"] = base.prep_s
    if "opencv" in cfg.methods:
        cv = OpenCvPpf(catalog)
        if cv.why_not:
            print(f"  opencv-ppf: not run: {cv.why_not}")
            notes["opencv"] = cv.why_not
        else:
            notes["opencv"] = f"cv2 {cv.version} from {CV_PYTHON} (separate venv)"
            for f in frames:
                t0 = time.perf_counter()
                sc = scene_cloud(f.obs, 0)
                t_scene = time.perf_counter() - t0
                out = cv.run(f, sc)
                out.t_s += t_scene
                add("opencv-ppf", 0, f, out)
            notes["opencv_train_s"] = cv.prep_s
            cv.close()
    summary = summarise(rows)
    print_table(summary)
    per_object(rows)
    print(f"notes: {json.dumps(notes, default=str)}")
    sweeps = None
    if cfg.sweeps:
        sweeps = run_sweeps(cfg, catalog, frames, lmo)
    res = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()},
           "load_end": os.getloadavg(), "wall_s": time.perf_counter() - t_start, "summary": summary, "notes": notes,
           "rows": rows, "sweeps": sweeps}
    Path(cfg.out_json).parent.mkdir(parents=True, exist_ok=True)
    Path(cfg.out_json).write_text(json.dumps(res, default=_jsonable, indent=1))
    print(f"wrote {cfg.out_json}; {time.perf_counter() - t_start:.0f} s in all, {load_str()}")
    return res


def _jsonable(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def run_sweeps(cfg: CompareConfig, catalog, frames, lmo: Path) -> dict:
    """Time against the number of catalog parts searched (a synthetic frame, 16-part catalog: the 12 + 4 shape
    variants) and against the number of scene points (the real frame with a random ``keep`` fraction of its depth
    pixels, 4 parts); seed 0; partpose registration (warm: its model caches built by a first pass over all 16),
    the Open3D baseline and OpenCV PPF (model-side work outside the timings for all three)."""
    from rgbd_scenes import shapes_module

    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation
    from partpose.estimators.coarse.registration import MaskFreeConfig, RegistrationConfig, RegistrationEstimator

    EXTRA_SHAPES, write_models = shapes_module().EXTRA_SHAPES, shapes_module().write_models

    m16 = Path(cfg.cache) / "models16"
    if not (m16 / "models_info.json").exists():
        write_models(m16, [f() for f in EXTRA_SHAPES.values()], link_from=Path(cfg.cache) / "models")
    cat16 = Catalog.from_dir(m16)
    syn = [f for f in frames if f.variant != "real"]
    real = [f for f in frames if f.variant == "real"]
    base = Open3dBaseline(cat16, cfg.o3d_iterations) if "open3d" in cfg.methods else None
    cv = OpenCvPpf(cat16) if "opencv" in cfg.methods else None
    if cv is not None and cv.why_not:
        cv = None
    est = RegistrationEstimator(cat16, RegistrationConfig(maskfree=replace(MaskFreeConfig(), seed=0)))
    out: dict = {"parts": [], "points": [], "load_start": os.getloadavg()}

    def timed(frame):
        row = {}
        if "partpose" in cfg.methods:
            t0 = time.perf_counter()
            est.estimate(frame.obs, catalog=cat16.subset(frame.search_ids))
            row["partpose-registration"] = time.perf_counter() - t0
        sc = None
        if base is not None or cv is not None:
            t0 = time.perf_counter()
            sc = scene_cloud(frame.obs, 0)
            t_scene = time.perf_counter() - t0
            row["scene_points"] = len(sc[0].points)
        if base is not None:
            row["open3d-fpfh-ransac-icp"] = base.run(frame, 0, sc).t_s + t_scene
        if cv is not None:
            row["opencv-ppf"] = cv.run(frame, sc).t_s + t_scene
        return row

    if syn:
        f0 = syn[0]
        order = sorted({g[0] for g in f0.gts}) + [o for o in cat16.obj_ids if o not in {g[0] for g in f0.gts}]
        if "partpose" in cfg.methods:
            t0 = time.perf_counter()
            est.estimate(f0.obs, catalog=cat16)  # builds every model cache once
            out["partpose_cold_16_s"] = time.perf_counter() - t0
        for k in cfg.sweep_parts:
            fk = replace(f0, search_ids=order[:k])
            row = {"n_parts": k, **timed(fk), "load": os.getloadavg()[0]}
            out["parts"].append(row)
            print(f"  sweep parts {k:2d}: " + ", ".join(f"{a} {b:.2f}" for a, b in row.items()
                                                        if a not in ("n_parts", "scene_points", "load"))
                  + f" [{load_str()}]", flush=True)
    if real:
        r0 = real[0]
        ids = [5, 6, 9, 12]
        for keep in cfg.sweep_keep:
            rng = np.random.default_rng(0)
            d = np.where(rng.random(r0.obs.depth.shape) < keep, r0.obs.depth, 0.0).astype(np.float32)
            fk = replace(r0, obs=Observation(r0.obs.image, r0.obs.camera, d), search_ids=ids)
            row = {"keep": keep, "valid_px": int((d > 0).sum()), **timed(fk), "load": os.getloadavg()[0]}
            out["points"].append(row)
            print(f"  sweep points keep {keep:.2f} ({row['valid_px']} px): " + ", ".join(
                f"{a} {b:.2f}" for a, b in row.items() if a not in ("keep", "valid_px", "scene_points", "load"))
                + f" (scene points after plane removal {row.get('scene_points', '-')}) [{load_str()}]", flush=True)
    if cv is not None:
        cv.close()
    if cfg.plot is not None:
        plot_sweeps(out, Path(cfg.plot))
    return out


def plot_sweeps(sw: dict, png: Path) -> None:
    """Two panels: s/frame against parts searched and against valid depth pixels; numbers to ``png``.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = ("partpose-registration", "open3d-fpfh-ransac-icp", "opencv-ppf")
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for m in methods:
        p = [r for r in sw["parts"] if m in r]
        if p:
            ax[0].plot([r["n_parts"] for r in p], [r[m] for r in p], "o-", label=m)
        q = [r for r in sw["points"] if m in r]
        if q:
            ax[1].plot([r["valid_px"] for r in q], [r[m] for r in q], "o-", label=m)
    ax[0].set_xlabel("catalog parts searched (synthetic frame 0)")
    ax[1].set_xlabel("valid depth pixels (real LM-O frame, 4 parts)")
    for a in ax:
        a.set_ylabel("s / frame")
        a.set_yscale("log")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"mask-free registration time (load {sw.get('load_start', [0])[0]:.1f} at start, 2 shared cores)",
                 fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    png.with_suffix(".json").write_text(json.dumps(sw, default=_jsonable, indent=1))
    print(f"wrote {png} and {png.with_suffix('.json')}")


def summarise_file(path) -> dict:
    """The table and per-object recall again from a compare JSON (or its ``.partial.json`` of a killed run)."""
    rows = json.loads(Path(path).read_text())["rows"]
    summary = summarise(rows)
    print_table(summary)
    per_object(rows)
    return summary
