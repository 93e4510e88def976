"""Fit the image check inside the RGB-D confidence on the pipeline's own hypotheses in cluttered synthetic scenes,
and add it to ``src/partpose/assets/verifier.json`` (``rgbd_image_models``, threshold ``kind_thresholds.rgbd_image``).

Why: the RGB-D confidence is the smaller of the RGB-D model and an image-only check, and that check reused the
RGB-only model fitted on perturbed GT poses (``calibrate_verifier.py``). Those negatives are mostly the right part
slightly off, where the region separation says most; the mask-free pipeline's wrong poses are parts put on another
part, a distractor or the table, where the image's colour and edges disagree with the model and the separation
does not (the real LM-O frame's ape, 2.2 d off: colour 0.12, edge 0.10, separation 0.85 -> 0.85 confident).

Data: ``rgbd_scenes.py`` table scenes (LM-O parts + code-made shapes, distractors, Kinect- and RealSense-like depth;
renders only, never real images) with a scene seed the benchmarks do not use (``compare`` uses 0), the RGB degraded
as ``calibrate_verifier.degrade`` does. Every part of the 12-part catalog is searched in every frame; each
hypothesis the verifier scored (kept or dropped as "a better hypothesis") is a sample: 1 when ADD(-S) < 0.1 d of a
GT instance, 0 when > 0.3 d or the part is absent. One logistic model per image-term set (with and without colour
and shading); the threshold is the lowest probability at which ``--precision`` of the accepted samples are right.

    .venv/bin/python benchmarks/calibrate_rgbd_check.py [--scenes 40 --scene-seed 1] [--rows-cache /tmp/rgbd_rows.json]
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
if str(REPO / "src") not in sys.path:
    sys.path.insert(0, str(REPO / "src"))


def collect(frames, catalog, rng) -> list[tuple[dict, int, str]]:
    """(image terms, label, frame name) of every hypothesis the RGB-D pipeline's verifier scored on ``frames``."""
    from calibrate_verifier import degrade
    from compare_methods import Errors

    from partpose.estimators.base import Observation
    from partpose.estimators.presets import make_pipeline
    from partpose.estimators.verify.verifier import DEPTH_TERMS

    pipe = make_pipeline("rgbd-registration+refine", catalog)
    errors = Errors(catalog)
    rows = []
    t0 = time.perf_counter()
    for k, f in enumerate(frames):
        obs = Observation(degrade(f.obs.image, rng), f.obs.camera, f.obs.depth)
        res = pipe.estimate(obs, catalog.subset(f.search_ids))
        hyps = [(o, p, e) for o, p, _, e in res] + [(h.obj_id, h.cam_from_obj, h.extras) for h in res.dropped]
        for oid, pose, ex in hyps:
            terms = ex.get("verify")
            if not terms:
                continue
            err = errors.nearest(f, int(oid), pose)[0]
            if 0.1 <= err <= 0.3:  # between right and wrong: no label
                continue
            rows.append(({t: float(v) for t, v in terms.items() if t not in DEPTH_TERMS and t != "visible"},
                         int(err < 0.1), f.name))
        print(f"\r{k + 1}/{len(frames)} frames, {len(rows)} samples ({sum(r[1] for r in rows)} right), "
              f"{time.perf_counter() - t0:.0f} s", end="", file=sys.stderr)
    print(file=sys.stderr)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--scene-seed", type=int, default=1, help="not 0: the benchmarks' scenes stay unseen")
    ap.add_argument("--lmo", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/partpose-bench"))
    ap.add_argument("--precision", type=float, default=0.9, help="precision target of the accepted samples")
    ap.add_argument("--seed", type=int, default=0, help="the RGB degradation's seed")
    ap.add_argument("--rows-cache", type=Path, default=None, help="JSON of the samples: read if it exists, else written")
    ap.add_argument("--out", type=Path, default=REPO / "src" / "partpose" / "assets" / "verifier.json")
    a = ap.parse_args(argv)

    from calibrate_verifier import fit_logistic
    from compare_methods import synth_frames
    from rgbd_scenes import mixed_models

    from partpose.data.catalog import Catalog
    from partpose.data.io import write_json_atomic
    from partpose.errors import InputError
    from partpose.estimators.verify.verifier import term_names

    if a.scene_seed == 0:
        raise InputError("--scene-seed 0 is the benchmarks' scene set: calibrate on another one")
    if a.rows_cache is not None and a.rows_cache.exists():
        rows = [tuple(r) for r in json.loads(a.rows_cache.read_text())]
        print(f"{len(rows)} samples from {a.rows_cache}", file=sys.stderr)
    else:
        catalog = Catalog.from_dir(mixed_models(a.cache / "models", a.lmo / "models"))
        _, frames = synth_frames(a.cache, a.lmo, a.scenes, a.scene_seed, "all", catalog.obj_ids)
        rows = collect(frames, catalog, np.random.default_rng(a.seed))
        if a.rows_cache is not None:
            write_json_atomic(a.rows_cache, [list(r) for r in rows])
    if not rows or not any(r[1] for r in rows):
        raise InputError("no labelled right hypothesis was collected: more --scenes")
    y = np.array([r[1] for r in rows], float)
    cal = json.loads(a.out.read_text())
    old = {"models": cal["models"], "threshold": cal["threshold"], "kind_thresholds": cal["kind_thresholds"]}
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig

    before = PoseVerifier(VerifyConfig(), calibration=old)
    models = {}
    keys = sorted({term_names(r[0]) for r in rows})
    optional = ({"colour"}, {"shading"}, {"colour", "shading"})
    variants = set(keys) | {tuple(k for k in n if k not in o) for n in keys for o in optional}
    for names in sorted(variants, key=lambda n: (len(n), n)):
        sel = [i for i, r in enumerate(rows) if set(names) <= set(r[0])]
        if not sel or y[sel].sum() < 10 or (1 - y[sel]).sum() < 10:
            continue
        X = np.array([[rows[i][0][k] for k in names] for i in sel])
        w, b = fit_logistic(X, y[sel])
        models["+".join(names)] = {"terms": list(names), "w": w.tolist(), "b": b, "n": len(sel),
                                   "n_right": int(y[sel].sum())}
        print(f"{'+'.join(names)}: n={len(sel)} right={int(y[sel].sum())} w={np.round(w, 2).tolist()} b={b:.2f}")
    if not models:
        raise InputError("too few right or wrong samples for any term set: more --scenes")

    # the verifier's own lookup (the term set's model, else the largest calibrated subset), on the new models
    p = np.array([before._probability(r[0], term_names(r[0]), models) for r in rows])
    thr = 0.99
    for t in np.linspace(0.05, 0.99, 95):
        acc = p >= t
        if acc.any() and y[acc].mean() >= a.precision:
            thr = round(float(t), 3)
            break
    # the check it replaces, on the same samples: the RGB-only model at its rgb_in_rgbd threshold
    p_old = np.array([before._probability(r[0], term_names(r[0])) for r in rows])
    t_old = old["kind_thresholds"].get("rgb_in_rgbd", 0.5)
    for name, pp, t in (("before (RGB-only model)", p_old, t_old), ("now (fitted here)", p, thr)):
        acc = pp >= t
        print(f"  {name}: threshold {t:.2f}, accepted {int(acc.sum())}, precision "
              f"{y[acc].mean() if acc.any() else float('nan'):.3f}, recall {acc[y > 0.5].mean():.3f} "
              f"(n={len(rows)}, {int(y.sum())} right; calibration samples)")
    cal["rgbd_image_models"] = models
    cal["kind_thresholds"] = {**cal["kind_thresholds"], "rgbd_image": thr}
    cal["rgbd_image_data"] = (f"calibrate_rgbd_check.py --scenes {a.scenes} --scene-seed {a.scene_seed} "
                              f"--precision {a.precision}: the rgbd-registration+refine pipeline's hypotheses on "
                              f"rgbd_scenes.py renders (degraded RGB), {len(rows)} samples, {int(y.sum())} right")
    write_json_atomic(a.out, cal)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
