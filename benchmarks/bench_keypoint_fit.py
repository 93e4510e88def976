"""Has the keypoint network learned its vector field? Fit on its own training renders vs the real dev images.

For a keypoint-voting network (whole-image ``lite0`` or zoom-in ``lite0_zoom`` weights), prints
- on training crops of a synthetic BOP split (the zoom-in training set, augmentation off and on): the median
  cosine between predicted and target unit vectors on the crop part's foreground cells (PVNet's voting needs
  ~0.99), beside the same cosine for vectors that all point at the object centre (the last keypoint: a field
  that has learned where the part is but not its orientation), and the class accuracy there;
- with GT visible boxes, on the synthetic split and on the real dev set: median keypoint error (px, full
  resolution) of the voted keypoints against the GT projections, the fraction within 2 / 5 px, and ADD(-S)
  0.1 d / 0.3 d recall of the PnP poses.

A network that is limited by the renders-to-real gap fits its renders; one limited by training compute does not.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_keypoint_fit.py --weights W.pt [--whole] \\
        --synth /work/data/det_union --images 8
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LMO = REPO.parent / "shared" / "data" / "lmo"


def vector_fit(model, keypoints, synth: Path, n_crops: int, augment: bool) -> dict:
    """Median over crops of the median cosine (all keypoints, foreground cells) and the class accuracy."""
    import torch

    from partpose.data.catalog import Catalog
    from partpose.models.pvnet import get_preset
    from partpose.train.data import AugmentConfig
    from partpose.train.zoom_data import ZoomKeypointTrainSet

    cat = Catalog.from_dir(synth / "models")
    cfg = model.config if model.config.zoom else get_preset("lite0_zoom")  # whole-image nets: the zoom crops too
    ds = ZoomKeypointTrainSet(synth, cat.obj_ids, keypoints, cfg, augment=AugmentConfig(enabled=augment), seed=1)
    cos, centre, acc = [], [], []
    for i in list(range(0, len(ds), max(1, len(ds) // n_crops)))[:n_crops]:
        s = ds[i]
        m = s["labels"] > 0
        if not m.any():
            continue
        with torch.no_grad():
            out = model(torch.from_numpy(s["image"][None]).float())
        pv = out["vec"][0, int(s["obj_idx"])].numpy()  # (K, 2, h, w)
        pv = pv / (np.linalg.norm(pv, axis=1, keepdims=True) + 1e-9)
        tv = s["vectors"]
        cos.append(float(np.median((pv * tv).sum(1)[:, m])))
        centre.append(float(np.median((tv[-1:] * tv).sum(1)[:-1, m])))  # keypoint K is the centre
        acc.append(float(np.mean(out["seg"][0].argmax(0).numpy()[m] == s["labels"][m])))
    if not cos:
        raise SystemExit(f"{synth}: no training crop with a visible part")
    return {"crops": len(cos), "cosine_median": float(np.median(cos)), "cosine_p25": float(np.percentile(cos, 25)),
            "cosine_all_at_centre": float(np.median(centre)),
            "class_acc": float(np.median(acc))}


def gt_box_fit(est, root: Path, split: str, n_images: int) -> dict:
    """Voted keypoints and PnP poses of ``est`` on the GT visible boxes of ``n_images`` spread over the split."""
    from partpose.data.bop import BopDataset
    from partpose.data.catalog import Catalog
    from partpose.estimators.base import Observation
    from partpose.geometry.camera import project_points
    from partpose.train.deveval import gt_detections, pose_error

    ds = BopDataset(root, split)
    cat = Catalog.from_dir(ds.models_dir)
    if (ds.root / "test_targets_bop19.json").exists():
        images = sorted({(t.scene_id, t.im_id) for t in ds.targets()})
    else:
        images = [(s, i) for s in ds.scene_ids() if (ds.scene_dir(s) / "scene_gt.json").exists()
                  for i in ds.image_ids(s)]
    images = images[:: max(1, len(images) // n_images)][:n_images]
    kerr, add = [], []
    for sid, im in images:
        cam = ds.camera(sid, im)
        gts = {g.obj_id: g for g in ds.gt(sid, im)}
        res = est.estimate(Observation(ds.rgb(sid, im), cam, None), cat, detections=gt_detections(ds, sid, im))
        for oid, pose, _, ex in res:
            g = gts.get(oid)
            if g is None or "keypoints_2d" not in ex:
                continue
            uv = project_points(est.keypoints[oid], g.cam_from_obj, cam)
            kerr.append(float(np.median(np.linalg.norm(ex["keypoints_2d"] - uv, axis=1))))
            m = cat[oid]
            add.append(pose_error(pose, g.cam_from_obj, m.sample_surface(1000)[0], m.symmetric) / m.diameter)
    if not kerr:
        raise SystemExit(f"{root}/{split}: no pose on the GT boxes of {len(images)} images")
    k, a = np.array(kerr), np.array(add)
    return {"images": len(images), "poses": len(k), "kp_err_median_px": float(np.median(k)),
            "kp_within_2px": float(np.mean(k < 2)), "kp_within_5px": float(np.mean(k < 5)),
            "add_0.1d": float(np.mean(a < 0.1)), "add_0.3d": float(np.mean(a < 0.3))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True)
    ap.add_argument("--whole", action="store_true", help="whole-image weights (lite0), not zoom-in (lite0_zoom)")
    ap.add_argument("--synth", type=Path, required=True, help="synthetic BOP dataset with a train_synth split")
    ap.add_argument("--dev", type=Path, default=LMO)
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--crops", type=int, default=24)
    a = ap.parse_args(argv)

    import torch

    from partpose.models.pvnet import load_weights

    torch.set_num_threads(1)
    model, payload = load_weights(a.weights)
    keypoints = {int(k): np.asarray(v, np.float64) for k, v in payload["keypoints"].items()}
    if a.whole:
        from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

        est = KeypointPoseEstimator.from_weights(a.weights)
    else:
        from partpose.estimators.coarse.keypoint_zoom import ZoomKeypointEstimator

        est = ZoomKeypointEstimator.from_weights(a.weights)
    print(f"weights {a.weights} ({'whole image' if a.whole else 'zoom-in'})")
    if not a.whole:
        for aug in (False, True):
            print(f"  training crops, augmentation {'on ' if aug else 'off'}: {vector_fit(model, keypoints, a.synth, a.crops, aug)}")
    print(f"  GT boxes, renders ({a.synth.name}/train_synth): {gt_box_fit(est, a.synth, 'train_synth', a.images)}")
    print(f"  GT boxes, real dev ({a.dev.name}/test):          {gt_box_fit(est, a.dev, 'test', a.images)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
