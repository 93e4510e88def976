"""Fit the verifier's confidence (a logistic model of its terms) on synthetic renders and write
``src/partpose/assets/verifier.json``.

Per GT instance of a synthetic BOP dataset (``partpose synth``; never real images): poses near the GT (small
perturbations, refined) and far from it (large perturbations, refined or not), and the part placed where another part or nothing is (refined).
Label 1 when ADD(-S) < 0.1 d, 0 when > 0.3 d (in between: no label). One model per term set (RGB, RGB-D, depth only); the threshold is the lowest
RGB confidence at which ``--precision`` of the accepted calibration poses are right. The confidence is thus
P(right | terms) for a pose that is either right (< 0.1 d) or wrong (> 0.3 d), on renders.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/calibrate_verifier.py --data /tmp/synth_cal --split train_synth
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def degrade(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A render made to look like a real camera's frame: Gaussian blur (sigma 0.6-1.6 px), per-channel gain
    (+-12 %), sensor noise (sigma 2-6), JPEG quality 60-90."""
    import cv2

    img = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), rng.uniform(0.6, 1.6))
    img = img * rng.uniform(0.88, 1.12, 3) + rng.normal(0, rng.uniform(2, 6), img.shape)
    img = np.clip(img, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 91))])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy() if ok else img


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 50) -> tuple[np.ndarray, float]:
    """L2-regularised logistic regression by Newton's method; -> weights, bias."""
    A = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    w = np.zeros(A.shape[1])
    R = np.eye(A.shape[1]) * l2
    R[-1, -1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-A @ w))
        g = A.T @ (p - y) + R @ w
        H = (A * (p * (1 - p))[:, None]).T @ A + R
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w[:-1], float(w[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="train_synth")
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--precision", type=float, default=0.9, help="precision target on the renders (RGB-D, depth)")
    ap.add_argument("--precision-rgb", type=float, default=0.97,
                    help="precision target for RGB-only poses: stricter, real images score lower than renders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--degrade", action=argparse.BooleanOptionalAction, default=True,
                    help="blur, noise, colour balance and JPEG on the renders (a real camera's images are not clean)")
    ap.add_argument("--drop-terms", default="", help="comma-separated terms left out of every model (ablation), "
                    "e.g. shading")
    ap.add_argument("--rows-cache", type=Path, default=None,
                    help="JSON of the labelled samples: read if it exists (no rendering, no refinement), else written")
    ap.add_argument("--out", type=Path, default=REPO / "src" / "partpose" / "assets" / "verifier.json")
    a = ap.parse_args(argv)

    from refine_basin import model_data, perturb, pose_metrics

    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.data.io import write_json_atomic
    from partpose.estimators.base import Observation, PoseEstimates
    from partpose.estimators.refine.region import RefineConfig, RegionRefiner
    from partpose.estimators.verify.shading import blurred_grey
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig, observation_kind, term_names
    from partpose.geometry.pose import Pose

    ds = BopDataset(a.data, a.split)
    cat = Catalog.from_dir(ds.models_dir)
    refiner = RegionRefiner(RefineConfig(keep_start=False))
    # terms only: an empty calibration, so that this runs before one exists
    ver = PoseVerifier(VerifyConfig(), calibration={"models": {}, "threshold": 0.5})
    import cv2

    rng = np.random.default_rng(a.seed)
    levels = ((1, 1, 0.003, False), (3, 3, 0.01, True), (10, 10, 0.03, True), (20, 30, 0.05, True),
              (8, 0, 0.0, True), (16, 0, 0.0, True), (0, 8, 0.0, True), (0, 0, 0.02, True),
              (40, 60, 0.1, False), (90, 40, 0.05, False))
    rows = []
    t0 = time.perf_counter()
    ims = [(s, i) for s in ds.scene_ids() for i in ds.image_ids(s)][: a.images]
    if a.rows_cache is not None and a.rows_cache.exists():
        rows = [tuple(r) for r in json.loads(a.rows_cache.read_text())]
        ims = []
        print(f"{len(rows)} samples from {a.rows_cache}", file=sys.stderr)
    mds = {}
    for n_im, (sid, im) in enumerate(ims):
        cam = ds.camera(sid, im)
        rgb = ds.rgb(sid, im)
        if a.degrade:
            rgb = degrade(rgb, rng)
        depth = ds.depth(sid, im) if ds.has_depth(sid, im) else None
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        grad = (cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0)
        grey = blurred_grey(rgb, VerifyConfig().shading_blur_px)
        obs_rgb = Observation(rgb, cam)
        obs_more = [Observation(rgb, cam, depth), Observation(None, cam, depth)] if depth is not None else []
        gts = ds.gt(sid, im)
        for g in gts:
            if g.info is None or g.info.get("visib_fract", 0) < 0.1:
                continue
            if g.obj_id not in mds:
                mds[g.obj_id] = model_data(cat, cat, g.obj_id)
            vm = ver.views.get(cat[g.obj_id])
            cols = ver.surface_colours(cat[g.obj_id], vm)
            starts = [(perturb(g.cam_from_obj, vm.centre.astype(np.float64), deg, mm, frac, rng), refine)
                      for deg, mm, frac, refine in levels]
            # the detector's failure mode: the part placed where another part (or nothing) is, then refined
            others = [o for o in gts if o.obj_id != g.obj_id]
            for o in others[:2]:
                starts.append((Pose(g.cam_from_obj.R, o.cam_from_obj.t), True))
            u, v = rng.uniform(0.1, 0.9) * cam.width, rng.uniform(0.1, 0.9) * cam.height
            z = g.cam_from_obj.t[2]
            starts.append((Pose(g.cam_from_obj.R, [(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z]), True))
            for p0, refine in starts:
                for obs in [obs_rgb, *obs_more]:  # refined with what the deployed pipeline would have
                    p = p0
                    if refine:
                        e = PoseEstimates()
                        e.append(g.obj_id, p0, 1.0)
                        r = refiner.refine(obs, cat, e)
                        p = r.poses[0] if len(r) else p0
                    add = pose_metrics(p, g.cam_from_obj, mds[g.obj_id], cam.K)[0]
                    if 0.1 <= add <= 0.3:  # between right and wrong: no label
                        continue
                    terms, reason = ver.terms(obs, vm, p, grad, cols, grey if obs.has_rgb else None)
                    if reason is None:
                        rows.append((terms, int(add < 0.1), g.info.get("visib_fract", 1.0)))
        print(f"\r{n_im + 1}/{len(ims)} images, {len(rows)} samples, {time.perf_counter() - t0:.0f} s", end="",
              file=sys.stderr)
    print(file=sys.stderr)
    if a.rows_cache is not None and not a.rows_cache.exists():
        write_json_atomic(a.rows_cache, [list(r) for r in rows])
    drop = {t for t in a.drop_terms.split(",") if t}
    rows = [({k: v for k, v in r[0].items() if k not in drop}, *r[1:]) for r in rows]
    y = np.array([r[1] for r in rows], float)
    models = {}
    keys = sorted({term_names(r[0]) for r in rows})
    # also each term set without the colour term (CAD models without vertex colours: most industrial parts) and
    # without the shading term (callers that score terms without the image's grey)
    optional = ({"colour"}, {"shading"}, {"colour", "shading"})
    variants = set(keys) | {tuple(k for k in n if k not in o) for n in keys for o in optional}
    for names in sorted(variants, key=lambda n: (len(n), n)):
        sel = [i for i, r in enumerate(rows) if set(names) <= set(r[0]) and set(r[0]) - set(names) <= {"colour", "shading"}]
        if not sel:
            continue
        X = np.array([[rows[i][0][k] for k in names] for i in sel])
        w, b = fit_logistic(X, y[sel])
        p = 1.0 / (1.0 + np.exp(-(X @ w + b)))
        models["+".join(names)] = {"terms": list(names), "w": w.tolist(), "b": b, "n": len(sel),
                                   "n_right": int(y[sel].sum()),
                                   "accuracy_at_0.5": float(np.mean((p >= 0.5) == (y[sel] > 0.5)))}
        print(f"{'+'.join(names)}: n={len(sel)} right={int(y[sel].sum())} w={np.round(w, 2).tolist()} b={b:.2f} "
              f"acc@0.5={models['+'.join(names)]['accuracy_at_0.5']:.3f}")
    # per observation kind, the lowest confidence at which --precision of the accepted calibration poses are right;
    # PoseVerifier maps each kind's threshold to the common threshold 0.5
    # the RGB-D image check (calibrate_rgbd_check.py) is fitted on other samples: kept as it is, and used when the
    # rgbd threshold below is chosen, so the file stays one consistent calibration
    prev = json.loads(a.out.read_text()) if a.out.is_file() else {}
    kept = {k: v for k, v in prev.items() if k.startswith("rgbd_image")}
    kept_thr = {k: v for k, v in prev.get("kind_thresholds", {}).items() if k == "rgbd_image"}
    scorer = PoseVerifier(VerifyConfig(), calibration={"models": models, "threshold": 0.5, **kept})
    kinds = np.array([observation_kind(r[0]) for r in rows])
    kind_thr = {}
    # rgb first (strict, for RGB-only poses), then the same model at the RGB-D precision target (the image check
    # inside an RGB-D confidence), then rgbd and depth
    for kind in ["rgb", "rgb_in_rgbd"] + sorted(set(kinds) - {"rgb"}):
        scorer.calibration["kind_thresholds"] = {**kept_thr, **kind_thr, kind: 0.5}
        src = "rgb" if kind == "rgb_in_rgbd" else kind
        if kind == "rgb_in_rgbd":  # the raw image-only probability (its threshold is applied before mapping)
            p = np.array([scorer._probability(r[0], term_names(r[0])) if k == src else 0.0 for r, k in zip(rows, kinds)])
        else:
            p = np.array([scorer.confidence(r[0]) if k == src else 0.0 for r, k in zip(rows, kinds)])
        sel = kinds == src
        kind_thr[kind] = 0.99
        for t in np.linspace(0.05, 0.99, 95):
            acc = sel & (p >= t)
            if acc.any() and y[acc].mean() >= (a.precision_rgb if kind == "rgb" else a.precision):
                kind_thr[kind] = round(float(t), 3)
                break
        # that t in the kind's own probability (p above is already mapped by T=0.5 and t=0.5, i.e. unchanged)
        acc = sel & (p >= kind_thr[kind])
        print(f"  {kind}: threshold {kind_thr[kind]:.2f}, precision {y[acc].mean() if acc.any() else float('nan'):.3f}, "
              f"recall {acc[sel & (y > 0.5)].mean():.3f} (n={int(sel.sum())}, calibration set)")
    thr = 0.5
    if kept:
        print("kept the RGB-D image check (rgbd_image_models) from the old file; rerun calibrate_rgbd_check.py "
              "if the verifier's terms changed")
    write_json_atomic(a.out, {"models": models, "threshold": thr, "kind_thresholds": {**kind_thr, **kept_thr}, **kept,
                              "precision_target": {"rgb": a.precision_rgb, "rgbd": a.precision, "depth": a.precision},
                              "command": "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/calibrate_verifier.py "
                                         + " ".join(argv if argv is not None else sys.argv[1:]),
                              "data": "partpose synth --models LM-O models --scene table --depth-noise --seed 7 "
                                      "--images 60 (renders only, no real image)"
                                      + (", degraded (blur, noise, gain, JPEG)" if a.degrade else ""),
                              "samples": len(rows)})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
