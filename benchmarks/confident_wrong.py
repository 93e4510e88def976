"""Why the RGB-D pipeline's confident-wrong poses are confident: the compare run's frames (the real LM-O frame and
the synthetic scenes of ``rgbd_scenes.py``), the coarse stage run once per frame and kept (``--work``, pickles), then
refine + verify with the preset's configs, and per confident pose: error / d against the nearest GT instance, the
hypothesis it came from, the rival and unrivalled confidences, the verifier's terms, and what the GT pose itself
scores (its terms, confidence) -- to tell flips from poses on another surface or the wrong instance.

    PYTHONPATH=src .venv/bin/python benchmarks/confident_wrong.py [--scenes 20] [--work /tmp/flip-work]

A coarse pickle is reused while it exists (delete ``--work`` after changing the registration).
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def frames_and_catalog(n: int, cache: Path):
    from compare_methods import real_frame, synth_frames
    from rgbd_scenes import mixed_models

    from partpose.data.catalog import Catalog

    lmo = HERE.parent.parent / "shared" / "data" / "lmo"
    catalog = Catalog.from_dir(mixed_models(cache / "models", lmo / "models"))
    root, syn = synth_frames(cache, lmo, n, 0, "all", catalog.obj_ids)
    return [real_frame(lmo)] + syn, catalog, root


def visible_masks(root: Path, i: int) -> list:
    """[(obj_id, (H, W) bool visible mask)] of synthetic frame ``i`` (the order of ``rgbd_scenes.load_frames``)."""
    import cv2

    from partpose.data.bop import BopDataset

    ds = BopDataset(root, "train_synth")
    ims = [(s, m) for s in ds.scene_ids() for m in ds.image_ids(s)]
    s, m = ims[i]
    return [(g.obj_id, cv2.imread(str(ds.mask_path(s, m, k)), cv2.IMREAD_GRAYSCALE) > 0) for k, g in enumerate(ds.gt(s, m))]


def lies_on(pipe, frame, model, pose, masks) -> str:
    """Where the pose's depth-agreeing visible points fall: the fraction on each GT part's visible mask, the rest
    (table, distractors)."""
    from partpose.estimators.verify.explained import footprint

    vm = pipe.verifier.views.get(model)
    fp = footprint(frame.obs.depth, frame.obs.camera.K, vm.surface_pts[vm.closest_view(pose)], pose,
                   0.05 * vm.diameter_mm)
    u, v = fp.u[fp.agree], fp.v[fp.agree]
    if not len(u):
        return "no depth-agreeing points"
    parts = [(o, float(mk[v, u].mean())) for o, mk in masks]
    rest = 1.0 - sum(f for _, f in parts)
    return " ".join(f"obj {o} {f:.2f}" for o, f in parts if f > 0.02) + f" other {rest:.2f} ({len(u)} pts)"


def image_terms(obs):
    """(gradients, blurred grey) of the image, as ``PoseVerifier.verify`` makes them."""
    import cv2

    from partpose.estimators.verify.shading import blurred_grey

    gray = cv2.cvtColor(obs.image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grad = (cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0)
    return grad, blurred_grey(obs.image, 1.0)


def coarse(pipe, frame, sub, work: Path, i: int):
    """The coarse stage's estimates of ``frame`` (seed 0), from ``work`` when kept there."""
    p = work / f"coarse_{i:02d}.pkl"
    if p.exists():
        return pickle.loads(p.read_bytes())
    est = pipe.coarse.estimate(frame.obs, sub)
    p.write_bytes(pickle.dumps(est))
    return est


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--work", type=Path, default=Path("/tmp/flip-work"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/partpose-bench"))
    ap.add_argument("--frames", default=None, help="comma-separated frame indices (0: the real frame)")
    ap.add_argument("--flips", action="store_true", help="the refiner's half-turn hypotheses (RefineConfig.flips)")
    ap.add_argument("--hypotheses", type=int, default=1, help="MaskFreeConfig.hypotheses (runners-up per part)")
    ap.add_argument("--quiet", action="store_true", help="only the totals")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    from compare_methods import Errors, load_str

    from partpose.estimators.presets import make_pipeline

    frames, catalog, root = frames_and_catalog(a.scenes, a.cache)
    over = {}
    if a.hypotheses > 1:
        from dataclasses import replace

        from partpose.estimators.coarse.registration import MaskFreeConfig, RegistrationConfig

        over["registration"] = RegistrationConfig(maskfree=replace(MaskFreeConfig(), hypotheses=a.hypotheses))
    if a.flips:
        from partpose.estimators.refine.region import RefineConfig

        over["refine"] = RefineConfig(flips=True)
    pipe = make_pipeline("rgbd-registration+refine", catalog, **over)
    errors = Errors(catalog)
    tot = dict(targets=0, right=0, confident=0, wrong=0, t_rv=0.0)
    real = dict(right=0, confident=0, wrong=0)
    for i, f in enumerate(frames):
        if a.frames and str(i) not in a.frames.split(","):
            continue
        sub = catalog.subset(f.search_ids)
        est = coarse(pipe, f, sub, a.work, i)
        t0 = time.perf_counter()
        for r in pipe.refiners:
            est = r.refine(f.obs, sub, est)
        res = pipe.verifier.verify(f.obs, sub, est)
        tot["t_rv"] += time.perf_counter() - t0
        best: dict = {}
        for oid, pose, s, ex in res:
            if oid not in best or s > best[oid][1]:
                best[oid] = (pose, s, ex)
        targets = sorted({o for o, _, v in f.gts if v >= 0.3})
        n_right = sum(1 for o in targets if o in best and errors.nearest(f, o, best[o][0])[0] < 0.1)
        conf = [(o, p, ex) for o, p, s, ex in res if ex.get("confident")]
        wrong = [(o, p, ex) for o, p, ex in conf if errors.nearest(f, o, p)[0] >= 0.1]
        acc = real if f.variant == "real" else tot
        acc["right"] += n_right
        acc["confident"] += len(conf)
        acc["wrong"] += len(wrong)
        if f.variant != "real":
            tot["targets"] += len(targets)
        if a.quiet:
            continue
        print(f"[{i:02d}] {f.name} ({f.variant}): right {n_right}/{len(targets)} confident {len(conf)} wrong "
              f"{[o for o, _, _ in wrong]}", flush=True)
        for o, p, ex in wrong:
            e, vis = errors.nearest(f, o, p)
            v = ex.get("verify", {})
            terms = " ".join(f"{k}={v[k]:.2f}" for k in v)
            gt = [g for oo, g, _ in f.gts if oo == o]
            line = (f"    WRONG obj {o}: err {e:.2f} d (vis {vis:.2f}) hyp {ex.get('hypothesis')} conf "
                    f"{ex.get('unrivalled_confidence', float('nan')):.2f} rival {ex.get('rival_confidence', 0):.2f} "
                    f"explained {ex.get('explained', 0):.2f} coarse {ex.get('coarse_score', 0):.2f}\n      {terms}")
            if gt:  # the nearest GT instance scored by the same verifier; its relation to the wrong pose
                g = min(gt, key=lambda g: errors.frac_d(o, p, g))
                vm = pipe.verifier.views.get(sub[o])
                grad, grey = image_terms(f.obs)
                gterms, why = pipe.verifier.terms(f.obs, vm, g, grad, pipe.verifier.view_colours(sub[o], vm), grey)
                gterms["conf"] = pipe.verifier.confidence(gterms) if why is None else 0.0
                rel = g.inverse() @ p if hasattr(g, "inverse") else None
                ang = float(np.degrees(np.arccos(np.clip((np.trace(rel.R) - 1) / 2, -1, 1)))) if rel else float("nan")
                dt = float(np.linalg.norm(p.t - g.t))
                line += (f"\n      vs GT: rot {ang:.0f} deg, centre offset {dt:.0f} mm; GT terms "
                         f"{' '.join(f'{k}={gterms[k]:.2f}' for k in gterms)} {why or ''}")
            else:
                line += "\n      (part not in the frame)"
            if f.variant != "real":
                line += f"\n      lies on: {lies_on(pipe, f, sub[o], p, visible_masks(root, i - 1))}"
            print(line)
    print(f"synthetic: recall {tot['right'] / max(tot['targets'], 1):.3f} ({tot['right']}/{tot['targets']}) "
          f"confident {tot['confident']} wrong {tot['wrong']}; real: right {real['right']}/8 confident "
          f"{real['confident']} wrong {real['wrong']}; refine+verify {tot['t_rv']:.1f} s; {load_str()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
